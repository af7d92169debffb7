"""The README's main job, end to end at a tiny size: generate, map, evaluate, serve, query."""

from __future__ import annotations

import re
import socket

import pytest
from typer.testing import CliRunner

from service.cli import app
from service.config import get_settings


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_demo_maps_a_generated_sequence_and_answers_queries(
    neo4j_server, map_id, tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    uri, auth = neo4j_server
    monkeypatch.setenv("NEO4J_URI", uri)
    if auth:
        monkeypatch.setenv("NEO4J_USER", auth[0])
        monkeypatch.setenv("NEO4J_PASSWORD", auth[1])
    monkeypatch.setenv("SSG_HOME", str(tmp_path))
    monkeypatch.setenv("SSG_API__SPOOL_DIR", str(tmp_path / "spool"))
    get_settings.cache_clear()
    try:
        args = ["demo", "--frames", "4", "--width", "160", "--height", "120", "--noise", "0"]
        args += ["--map-id", map_id, "--port", str(_free_port()), "--preset", "oracle"]
        first = CliRunner().invoke(app, args, catch_exceptions=False)
        assert first.exit_code == 0, first.output
        out = first.output
        assert re.search(r"map .*: 4 frames committed", out), out
        assert "f1@0.5" in out and "mAcc" in out
        assert out.count("# open-vocabulary text query") == 3
        assert re.search(rf"{re.escape(map_id)}:O\d+ +cosine -?\d\.\d{{3}}", out)
        assert "object | support | score" in out
        assert re.search(r"history: what frame 1 changed\n.*\n  created \d+ objects", out), out
        # A second run resumes: nothing is committed twice.
        second = CliRunner().invoke(app, args, catch_exceptions=False)
        assert second.exit_code == 0, second.output
        assert re.search(r"0 frames committed, 4 already in the map", second.output), second.output
    finally:
        get_settings.cache_clear()
