"""The ``ssg`` command line pins numpy's OpenBLAS to one thread unless the environment chooses."""

from __future__ import annotations

import os
import subprocess
import sys

CODE = (
    "import service.cli, numpy; from threadpoolctl import threadpool_info; "
    "print([i['num_threads'] for i in threadpool_info() if i['internal_api'] == 'openblas'])"
)


def _threads(env_value: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if env_value is not None:
        env["OPENBLAS_NUM_THREADS"] = env_value
    return subprocess.run(
        [sys.executable, "-c", CODE], env=env, capture_output=True, text=True, check=True
    ).stdout


def test_openblas_defaults_to_one_thread_and_respects_the_environment() -> None:
    assert _threads(None).strip() == "[1]"
    assert _threads("2").strip() == "[2]"
