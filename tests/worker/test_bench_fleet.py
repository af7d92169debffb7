"""``ssg bench fleet``'s parts: the precomputed local graphs, one writer's run and the lost/duplicated check."""

from __future__ import annotations

import os
import queue
import threading
from typing import Any

import numpy as np
import pytest

from service.bench.fleet import SEGMENTS, _check, _writer, local_graphs


def test_local_graphs_are_reproducible_frames_of_a_growing_scene() -> None:
    a, b = local_graphs(5, 4), local_graphs(5, 4)
    assert [g.frame_idx for g in a] == [0, 1, 2, 3]
    assert all(len(g.segments) >= SEGMENTS for g in a)  # 20 seen again + 10 new, some split in two
    for ga, gb in zip(a, b, strict=True):
        np.testing.assert_array_equal([s.centroid for s in ga.segments], [s.centroid for s in gb.segments])


@pytest.mark.neo4j
def test_a_writer_maps_its_frames_once_each(neo4j_server: tuple[str, Any], runtime: Any, map_id: str) -> None:
    from service.config import Settings

    base = Settings()
    settings = base.model_copy(update={"neo4j": base.neo4j.model_copy(update={"uri": neo4j_server[0]})})
    go, ready, out = threading.Event(), threading.Semaphore(0), queue.Queue()
    t = threading.Thread(target=_writer, args=(settings, map_id, 7, 4, 0, go, ready, out))
    t.start()
    assert ready.acquire(timeout=120)  # opened, waiting for the common start
    go.set()
    result = out.get(timeout=120)
    t.join(30)
    try:
        assert result["error"] is None and result["frames_committed"] == 4 and len(result["commit_at"]) == 4
        assert result["niceness"] == os.nice(0)  # nice 0: the priority it was started with
        assert _check(runtime, [result], 4) == {
            "frames_lost": 0,
            "frames_duplicated": 0,
            "segments_missing": 0,
            "segments_extra": 0,
        }
        assert _check(runtime, [result], 5)["frames_lost"] == 1  # a frame it was asked for and never stored
    finally:
        runtime.store().delete_map(map_id)
