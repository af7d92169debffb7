"""The worker's CPU priority knob: ``ssg map --nice``, ``SSG_WORKER__NICE`` and ``ssg bench fleet --writer-nice``
reach ``os.nice`` in the worker process, and a value outside 0..19 is refused with a message that says why."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from service import priority
from service.cli import app
from service.config import Settings, get_settings
from service.errors import InvalidInput

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"


class _Applied(Exception):
    """Raised by the stand-in for ``lower_priority`` so that the command stops before it maps anything."""


@pytest.fixture
def applied(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The increments ``ssg map`` hands to ``lower_priority`` (which then stops the command)."""
    calls: list[int] = []

    def record(nice: int) -> int:
        calls.append(nice)
        raise _Applied

    monkeypatch.setattr(priority, "lower_priority", record)
    get_settings.cache_clear()
    yield calls
    get_settings.cache_clear()


def _map(*args: str) -> Any:
    return CliRunner().invoke(app, ["map", "--source", f"sim:{SAMPLE}", "--map-id", "m", *args])


def test_nice_in_range_is_accepted_and_digits_from_the_environment_are_read() -> None:
    assert [priority.check_nice(n) for n in (0, 10, 19)] == [0, 10, 19]
    assert priority.check_nice(" 7 ") == 7


@pytest.mark.parametrize("bad", [-1, 20, 2.5, True, "x", "-3", None])
def test_nice_outside_0_to_19_is_refused_naming_the_setting(bad: object) -> None:
    with pytest.raises(InvalidInput) as err:
        priority.check_nice(bad, "--nice")
    assert str(err.value).startswith(
        f"--nice must be an integer in 0..19 (0: the priority it was started with, 19: the lowest), got {bad!r}"
    )


def test_lower_priority_calls_os_nice_with_the_increment(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    monkeypatch.setattr(os, "nice", lambda n: calls.append(n) or 5 + n)
    assert priority.lower_priority(3) == 8 and calls == [3]
    assert priority.lower_priority(0) == 5 and calls == [3, 0]  # 0 changes nothing, reads the niceness
    with pytest.raises(InvalidInput):
        priority.lower_priority(-5)
    assert calls == [3, 0]  # refused before os.nice


def test_lower_priority_raises_the_niceness_of_the_process() -> None:
    code = (
        "import os; from service.priority import lower_priority; b = os.nice(0); print(lower_priority(4) - b)"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == str(min(4, 19 - os.nice(0)))  # the kernel clamps at 19


def test_ssg_map_nice_reaches_lower_priority(applied: list[int]) -> None:
    out = _map("--nice", "7")
    assert isinstance(out.exception, _Applied) and applied == [7]


def test_ssg_drain_nice_reaches_lower_priority(applied: list[int]) -> None:
    out = CliRunner().invoke(app, ["drain", "--nice", "9"])
    assert isinstance(out.exception, _Applied) and applied == [9]


def test_ssg_map_takes_the_environment_s_nice_unless_the_option_is_given(
    applied: list[int], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SSG_WORKER__NICE", "12")
    assert isinstance(_map().exception, _Applied)
    get_settings.cache_clear()
    assert isinstance(_map("--nice", "3").exception, _Applied)
    monkeypatch.delenv("SSG_WORKER__NICE")
    get_settings.cache_clear()
    assert isinstance(_map().exception, _Applied)
    assert applied == [12, 3, 0]


def test_ssg_map_refuses_a_bad_nice_before_doing_anything(
    applied: list[int], monkeypatch: pytest.MonkeyPatch
) -> None:
    out = _map("--nice", "25")
    assert isinstance(out.exception, InvalidInput) and str(out.exception).startswith(
        "--nice must be an integer in 0..19"
    )
    monkeypatch.setenv("SSG_WORKER__NICE", "-2")
    get_settings.cache_clear()
    out = _map()
    assert isinstance(out.exception, InvalidInput)
    assert str(out.exception).startswith("SSG_WORKER__NICE must be an integer in 0..19")
    assert applied == []


def test_the_setting_defaults_to_0_and_reads_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SSG_WORKER__NICE", raising=False)
    assert Settings().worker.nice == 0
    monkeypatch.setenv("SSG_WORKER__NICE", "10")
    assert Settings().worker.nice == 10


def test_bench_fleet_refuses_a_bad_writer_nice_before_starting_anything() -> None:
    from service.bench.fleet import run

    with pytest.raises(InvalidInput, match=r"^writer_nice must be an integer in 0\.\.19"):
        run(Settings(), writer_nice=20)
