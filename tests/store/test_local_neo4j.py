"""The project's local Neo4j launcher: its own instance on a free port in a temporary directory."""

from __future__ import annotations

import os
import socket
import subprocess
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from service.cli import app
from service.store import local_neo4j
from service.store.local_neo4j import LocalNeo4jError


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_port_in_use_is_a_clear_error(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(LocalNeo4jError, match=f"port {port} on 127.0.0.1 is already in use"):
            local_neo4j.start(tmp_path / "db", bolt_port=port, heap="256m", pagecache="64m", timeout_s=5)
    assert not (tmp_path / "db" / "neo4j.pid").exists()


@pytest.mark.parametrize("pid_kind", ["dead", "not-ours", "garbage"])
def test_stale_pid_file_is_not_an_instance(tmp_path: Path, pid_kind: str) -> None:
    pid_text = {"dead": str(_dead_pid()), "not-ours": str(os.getpid()), "garbage": "12ab"}[pid_kind]
    (tmp_path / "neo4j.pid").write_text(pid_text)
    inst = local_neo4j.status(tmp_path)
    assert inst.running is False
    assert local_neo4j.stop(tmp_path) is False
    assert not (tmp_path / "neo4j.pid").exists()
    if pid_kind == "not-ours":
        os.kill(os.getpid(), 0)  # stop() must never signal a process that is not our launcher


def test_cli_status_of_a_directory_without_instance(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["neo4j", "status", "--data", str(tmp_path)])
    assert result.exit_code == 1
    assert "not running" in result.output


def test_start_status_stop_with_a_stale_pid_file(tmp_path: Path) -> None:
    data = tmp_path / "db"
    data.mkdir()
    (data / "neo4j.pid").write_text(str(_dead_pid()))
    port = _free_port()
    t0 = time.monotonic()
    inst = local_neo4j.start(data, bolt_port=port, heap="512m", pagecache="128m", timeout_s=180)
    try:
        assert inst.running and inst.uri == f"bolt://127.0.0.1:{port}"
        status = local_neo4j.status(data)
        assert (status.running, status.pid, status.bolt_port) == (True, inst.pid, port)
        from neo4j import GraphDatabase

        with GraphDatabase.driver(inst.uri) as drv, drv.session() as s:
            assert s.run("RETURN 40 + 2 AS x").single()["x"] == 42
        assert (
            local_neo4j.start(data, bolt_port=port, timeout_s=30).pid == inst.pid
        )  # already running: same one
        with pytest.raises(LocalNeo4jError, match=f"already runs on port {port}"):
            local_neo4j.start(data, bolt_port=port + 1, timeout_s=5)
        result = CliRunner().invoke(app, ["neo4j", "status", "--data", str(data)])
        assert result.exit_code == 0 and f"uri=bolt://127.0.0.1:{port}" in result.output
    finally:
        stopped = local_neo4j.stop(data)
    assert stopped is True
    assert local_neo4j.status(data).running is False
    assert not (data / "neo4j.pid").exists()
    assert local_neo4j.stop(data) is False
    print(f"local Neo4j start+stop took {time.monotonic() - t0:.1f} s")
