"""What the worker says: a wrong NEO4J_URI fails fast naming it, retries and lease waits are logged, a start
line and progress lines, a summary on SIGTERM, and a read error that names the frame and says rerun resumes."""

from __future__ import annotations

import logging
import os
import re
import signal
import socket
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from service.cli import app
from service.config import get_settings
from service.errors import InvalidInput, StoreUnavailable
from service.mapping.synthetic import SyntheticPipeline

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def env(monkeypatch: pytest.MonkeyPatch) -> Any:
    """Set environment variables for one ``ssg`` invocation, with the settings cache cleared around it."""

    def set_env(**values: str) -> None:
        for k, v in values.items():
            monkeypatch.setenv(k, v)
        get_settings.cache_clear()

    yield set_env
    get_settings.cache_clear()


def _map(*args: str) -> Any:
    return CliRunner().invoke(app, ["map", "--source", f"sim:{SAMPLE}", "--preset", "oracle", *args])


def test_unreachable_neo4j_uri_fails_fast_naming_it(env: Any, caplog: pytest.LogCaptureFixture) -> None:
    uri = f"bolt://127.0.0.1:{_free_port()}"
    env(NEO4J_URI=uri, NEO4J_PASSWORD="not-to-be-shown-9")
    with caplog.at_level(logging.WARNING, logger="service"):
        out = _map("--map-id", "m", "--connect-timeout", "1.5")
    assert isinstance(out.exception, StoreUnavailable)
    msg = str(out.exception)
    assert msg.startswith(f"Neo4j at {uri} does not answer") and "gave up after 1.5 s: check NEO4J_URI" in msg
    retries = [m for m in caplog.messages if m.startswith("connect: Neo4j unavailable")]
    assert 2 <= len(retries) <= 4 and all(uri in m for m in retries)
    assert "not-to-be-shown-9" not in msg + out.output + caplog.text


@pytest.mark.parametrize(
    ("uri", "shown"),
    [
        ("http://127.0.0.1:7474", "http://127.0.0.1:7474"),
        ("bolt://bob:hunter2@127.0.0.1:7687", "bolt://127.0.0.1:7687"),
    ],
)
def test_malformed_neo4j_uri_is_refused_at_once(env: Any, uri: str, shown: str) -> None:
    env(NEO4J_URI=uri)
    out = _map("--map-id", "m", "--connect-timeout", "60")
    assert isinstance(out.exception, InvalidInput)
    assert str(out.exception).startswith(f"NEO4J_URI {shown!r} is not a Neo4j URI")
    assert "hunter2" not in str(out.exception)


class _TermAt(SyntheticPipeline):
    """The synthetic stand-in that sends this process SIGTERM while perceiving frame ``at``."""

    def __init__(self, at: int) -> None:
        super().__init__(seed=5)
        self.at = at

    def process(self, frame: Any) -> Any:
        if frame.frame_idx == self.at:
            os.kill(os.getpid(), signal.SIGTERM)
        return super().process(frame)


@pytest.mark.neo4j
def test_start_progress_lease_wait_and_summary_on_sigterm(
    env: Any, neo4j_server: tuple[str, Any], driver: Any, map_id: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    import service.worker
    from service.store.writer import MapStore

    uri, auth = neo4j_server
    env(NEO4J_URI=uri, **({"NEO4J_USER": auth[0], "NEO4J_PASSWORD": auth[1]} if auth else {}))
    monkeypatch.setattr(service.worker, "build_pipeline", lambda *a, **k: _TermAt(4))
    first = _map("--map-id", map_id, "--end", "2", "--log-level", "warning")
    assert first.exit_code == 0, first.output
    assert first.stderr == ""
    store = MapStore(driver)
    store.acquire_lease(map_id, "other-writer", 4.0)  # outlives the worker's start on a loaded machine
    # SIGTERM lands while frame 4 is perceived: a frame boundary only for the serial worker (pipelined, frame 4
    # is perceived while frame 2 or 3 commits; tests/worker/test_pipelined.py stops that one mid-run).
    out = _map(
        "--map-id", map_id, "--log-every", "1", "--lease-ttl", "2", "--no-progress", "--pipeline-depth", "0"
    )
    assert out.exit_code == 128 + signal.SIGTERM, out.output
    lines = out.stderr.splitlines()
    assert lines[0].endswith(
        f"INFO service.worker: mapping source sim:{SAMPLE} into map {map_id} with preset oracle; "
        f"Neo4j {uri}, database neo4j"
    )
    assert re.search(
        rf"WARNING service.worker: map {map_id}: waiting for the writer lease held by other-writer until "
        r"\d\d:\d\d:\d\d UTC \(at most \d s more\)$",
        lines[1],
    ), lines[1]
    assert lines[2].endswith(
        f"map {map_id}: writer {_owner(lines[2])} holds the lease; resuming after frame 1, "
        f"{_objects(lines[2])} objects"
    )
    progress = [ln for ln in lines if " committed (" in ln]
    assert [re.search(r"frame (\d+) committed", ln).group(1) for ln in progress] == ["2", "3"]
    assert re.search(
        rf"WARNING service.worker: stopped by SIGTERM: map {map_id}: 2 frames committed, 2 already in the map, "
        r".*; rerunning the same command resumes after the last committed frame$",
        lines[-1],
    ), lines[-1]
    # The stopped worker gave its lease back and left frames 0-3 in the map.
    assert store.acquire_lease(map_id, "next-writer", 5.0).taken_over_from is None
    assert store.last_frame(map_id) == 3


def _owner(line: str) -> str:
    return re.search(r"writer (\S+) holds", line).group(1)


def _objects(line: str) -> str:
    return re.search(r"(\d+) objects$", line).group(1)


@pytest.mark.neo4j
def test_a_frame_that_cannot_be_read_is_named_and_rerun_resumes(
    driver: Any, map_id: str, tmp_path: Path
) -> None:
    from service.mapping.config import MappingConfig
    from service.sources import open_source
    from service.store.writer import MapStore
    from service.worker import Worker, WorkerOptions
    from tests.sources.test_inspect import _tum_millimetres

    _tum_millimetres(tmp_path, n=4)
    bad = tmp_path / "depth" / "2.png"
    bad.write_bytes(b"not a png")
    store = MapStore(driver)
    worker = Worker(store, map_id, SyntheticPipeline(seed=3), MappingConfig(), WorkerOptions(lease_ttl_s=2))
    with pytest.raises(InvalidInput) as err:
        worker.run(open_source(f"tum:{tmp_path}"))
    assert str(err.value) == (
        f"reading the source failed: frame 2: {bad}: cannot decode image (expected PNG, JPEG or PGM). "
        f"Map {map_id} holds every frame up to 1; rerunning the same command resumes from there "
        "(fix the frame's files, or pass --start past it)"
    )
    assert store.last_frame(map_id) == 1
    cv2.imwrite(str(bad), np.full((24, 32), 3000, np.uint16))
    again = Worker(store, map_id, SyntheticPipeline(seed=3), MappingConfig(), WorkerOptions(lease_ttl_s=2))
    report = again.run(open_source(f"tum:{tmp_path}"))
    assert (report.frames_skipped, report.frames_committed, store.last_frame(map_id)) == (2, 2, 3)
