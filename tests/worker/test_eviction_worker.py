"""The worker with eviction on: objects leave its memory and come back from Neo4j, and the stored map is the one
a mapper holding everything makes, also across a stop and resume."""

from __future__ import annotations

from typing import Any

import pytest

from service.mapping.compare import state_diffs
from service.mapping.config import EvictionConfig, MappingConfig
from service.mapping.mapper import Mapper
from service.mapping.synthetic import SyntheticPipeline, synthetic_frames
from service.records import MapSpec
from service.store.writer import MapStore
from service.worker import RetryPolicy, Worker, WorkerOptions

pytestmark = pytest.mark.neo4j

N = 24


def _worker(store: MapStore, map_id: str, frames: int, read_ahead: bool) -> Worker:
    options = WorkerOptions(retry=RetryPolicy(first_s=0.05, max_s=0.5, give_up_s=60.0), frames=frames)
    pipe = SyntheticPipeline(seed=4, n_objects=60, per_frame=8)
    evicting = MappingConfig(eviction=EvictionConfig(after_frames=2, read_ahead=read_ahead))
    return Worker(store, map_id, pipe, evicting, options)


@pytest.mark.parametrize("read_ahead", [False, True])
def test_worker_with_eviction_stores_the_in_memory_map_across_a_resume(
    driver: Any, map_id: str, read_ahead: bool
) -> None:
    store = MapStore(driver)
    w = _worker(store, map_id, 10, read_ahead)
    w.run(synthetic_frames(N))
    assert w.mapper is not None and w.mapper.eviction is not None
    assert w.mapper.eviction.evictions > 0
    again = _worker(store, map_id, N, read_ahead)
    rep = again.run(synthetic_frames(N))
    assert (rep.frames_skipped, rep.frames_committed) == (10, N - 10)
    ev = again.mapper.eviction if again.mapper is not None else None
    assert ev is not None and ev.read_back > 0 and again.mapper.n_in_memory < again.mapper.n_objects
    # Perception runs ahead of the synthetic backend: with read_ahead, frames start beside the commit before.
    assert (again.mapper.read_ahead.taken > 0) == read_ahead
    pipe = SyntheticPipeline(seed=4, n_objects=60, per_frame=8)
    spec = MapSpec(map_id, "synthetic", pipe.semantic_dim, pipe.dense_dim, pipe.voxel_size, map_id)
    plain = Mapper(spec, MappingConfig())
    for f in synthetic_frames(N):
        plain.integrate(pipe.process(f))
    assert state_diffs(store.load_state(map_id), plain.state()) == []
    assert rep.objects == plain.n_objects
