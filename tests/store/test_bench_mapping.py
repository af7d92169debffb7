"""``ssg bench mapping``'s latency run on a tiny size, against the real store (figures are not asserted)."""

from __future__ import annotations

import pytest

from service.bench.mapping import VIEWS, latency
from service.bench.report import speed_probe_s
from service.mapping.config import EvictionConfig, MappingConfig, PruneConfig


def test_latency_run_commits_every_frame_and_writes_the_queued_index_copies(
    store, index_state, map_id
) -> None:
    try:
        points, rss_per_k = latency([120], segments=12, timed_frames=6, store=store, map_id=map_id)
        (p,) = points
        assert p.frames == 6 and p.objects >= 80  # grown to about 120 minus spurious and merged ones
        assert p.commit_p50_ms is not None and p.total_p95_ms >= p.mapping_p95_ms
        assert set(p.commit_stage_p50_ms) == {"plan", "statements", "commit"}
        assert set(p.stage_p50_ms) == {"stage1", "stage2", "predicates", "describe"}
        assert p.full_merge_ms is not None and rss_per_k >= 0 and p.read_ahead_frames == 0
        assert store.last_frame(map_id) is not None
        row = index_state(map_id)
        # The bench's indexer ran as the worker's does and drained the queue when the run ended.
        assert row["queued"] == 0 and row["copies"] == row["n"] > 0
    finally:
        store.delete_map(map_id)


def test_latency_run_with_eviction_read_ahead_starts_each_frame_beside_the_commit_before(
    store, map_id
) -> None:
    cfg = MappingConfig(eviction=EvictionConfig(after_frames=2, read_ahead=True))
    try:
        (p,), _ = latency([150], segments=12, timed_frames=6, store=store, map_id=map_id, config=cfg)
        assert p.read_ahead_frames == 5 and p.eviction_after == 2  # every timed frame but the first
        assert p.read_back_per_frame > 0 and p.in_memory < p.objects
        assert set(p.stage_p50_ms) == {"read_ahead_wait", "stage1", "stage2", "predicates", "describe"}
        assert p.backend_cpu_p50_ms >= p.mapping_cpu_p50_ms > 0
        assert p.full_merge_ms is None
    finally:
        store.delete_map(map_id)


def test_speed_probe_times_a_loop_and_a_sort() -> None:
    small, large = speed_probe_s(1000, 1000), speed_probe_s(10**6, 10**6)
    assert set(small) == {"python_loop_s", "numpy_sort_s"}
    assert 0.0 < small["python_loop_s"] < large["python_loop_s"] < 60.0
    assert 0.0 < small["numpy_sort_s"] < large["numpy_sort_s"] < 60.0


def test_walking_views_read_back_fewer_objects_than_random_ones() -> None:
    """``--views walk``: the timed frames follow a camera path, so each reads back only what comes into view;
    random views read back a neighbourhood each (no store: the evicted objects come from the deltas)."""
    cfg = MappingConfig(eviction=EvictionConfig(after_frames=4), prune=PruneConfig(enabled=False))
    read = {}
    for views in VIEWS:
        (p,), _ = latency([700], segments=12, timed_frames=12, config=cfg, views=views, full_merge=False)
        assert p.frames == 12 and p.in_memory < p.objects
        read[views] = p.read_back_per_frame
    assert 0 < read["walk"] < read["random"] / 2
    with pytest.raises(ValueError, match="views must be one of"):
        latency([10], views="orbit")
