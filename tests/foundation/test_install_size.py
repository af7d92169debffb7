"""The API installs without the worker's heavy libraries: its import graph does not reach them, and the core
dependencies of ``pyproject.toml`` do not name them (they live in the ``api`` and ``worker`` extras)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HEAVY = (
    "torch",
    "torchvision",
    "open3d",
    "pybullet",
    "transformers",
    "sentence_transformers",
    "timm",
    "scipy",
)
"""Worker-side modules; blocked (``sys.modules[name] = None``) so that importing one raises ImportError."""

PROBE = f"""
import sys
for name in {HEAVY!r}:
    sys.modules[name] = None
from service.api.app import create_app
from service.config import Settings
import service.cli, service.mcp_server
app = create_app(Settings())
print(sorted(path for path in app.openapi()["paths"] if path.startswith("/maps/{{map_id}}/export")))
from service.errors import ModelUnavailable
from service.pipeline.encoders import CONSE_NAME
from service.runtime import TextEncoders
try:
    TextEncoders().get(CONSE_NAME)
except ModelUnavailable as exc:
    print(str(exc).endswith("install the api extra: pip install 'ssg-mapping[api]'"))
"""


def test_the_api_app_is_built_with_torch_open3d_and_pybullet_blocked() -> None:
    out = subprocess.run(
        [sys.executable, "-c", PROBE], capture_output=True, text=True, cwd=ROOT, timeout=120, check=False
    )
    assert out.returncode == 0, out.stderr[-3000:]
    # The app is whole, and a text query says what to install instead of failing with an ImportError.
    assert out.stdout.splitlines() == ["['/maps/{map_id}/export.json', '/maps/{map_id}/export.ply']", "True"]


def test_core_dependencies_leave_the_heavy_ones_to_extras() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {
        d.split(">")[0].split("=")[0].split("[")[0].split("<")[0].strip() for d in project["dependencies"]
    }
    assert not names & {"torch", "torchvision", "open3d", "pybullet", "scipy", "transformers"}
    extras = project["optional-dependencies"]
    assert any(d.startswith("torch>=") for d in extras["api"])
    assert not any(d.startswith(("open3d", "pybullet")) for d in extras["api"])
    assert "ssg-mapping[api]" in extras["worker"] and any(d.startswith("open3d") for d in extras["worker"])
    assert extras["all"] == ["ssg-mapping[api,worker]"]
