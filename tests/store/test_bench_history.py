"""``ssg bench history`` runs end to end on a tiny map, counts what each read returns, and leaves no map behind."""

from __future__ import annotations

import json

import pytest


@pytest.mark.neo4j
def test_bench_history_runs_and_cleans_up(neo4j_server, reader, tmp_path, monkeypatch, capsys) -> None:
    from service.bench.history import MAP_ID, main
    from service.config import get_settings

    monkeypatch.setenv("NEO4J_URI", neo4j_server[0])
    get_settings.cache_clear()
    try:
        figures = main(frames=6, repeats=2, seed=5, json_path=tmp_path / "history.json")
    finally:
        get_settings.cache_clear()
    keys = {"now", "as_of_0", "as_of_1", "as_of_3", "as_of_5", "cells_as_of_3"}
    assert keys <= set(figures)
    # As of the last frame: the objects now; the observed cells as of a frame: the objects alive then.
    assert figures["as_of_5"]["objects"] == figures["now"]["objects"] > 0
    assert figures["cells_as_of_3"]["objects"] == figures["as_of_3"]["objects"]
    assert "objects as of frame 5" in capsys.readouterr().out
    assert json.loads((tmp_path / "history.json").read_text())["figures"]["now"]["objects"] > 0
    assert MAP_ID not in {m.map_id for m in reader.list_maps()}
