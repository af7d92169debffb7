"""``ssg bench worker``'s measures: sustained frames/s between completions, and one whole-worker run."""

from __future__ import annotations

import math
from typing import Any

import pytest

from service.bench.worker import _whole_worker, sustained_fps
from service.mapping.config import MappingConfig
from service.mapping.synthetic import SyntheticPipeline, synthetic_frames


def test_sustained_fps_counts_frames_between_the_first_and_last_completion() -> None:
    assert sustained_fps([10.0, 10.5, 11.0, 12.0]) == pytest.approx(1.5)  # 3 frames in 2 s after the first
    assert math.isnan(sustained_fps([3.0])) and math.isnan(sustained_fps([]))


@pytest.mark.neo4j
def test_a_whole_worker_run_commits_every_frame_and_leaves_no_map(driver: Any) -> None:
    from service.store.writer import MapStore

    store = MapStore(driver)
    before = {m for (m,) in driver.execute_query("MATCH (m:Map) RETURN m.id").records}
    got = _whole_worker(store, SyntheticPipeline(seed=3), MappingConfig(), synthetic_frames(6), depth=2)
    assert got["frames_committed"] == 6 and got["pipeline_depth"] == 2 and got["frames_per_s"] > 0
    assert got["freshness_p95_ms"] >= got["freshness_p50_ms"] >= got["backend_p50_ms"] > 0
    after = {m for (m,) in driver.execute_query("MATCH (m:Map) RETURN m.id").records}
    assert not {m for m in after - before if m.startswith("bench-worker-")}  # the bench map is deleted
