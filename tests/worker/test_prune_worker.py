"""The worker with pruning on (and eviction): a stopped and resumed run stores the map that one mapper, fed every
frame without a stop and holding everything in memory, makes; the pruned objects are retired with their reason."""

from __future__ import annotations

from typing import Any

import pytest

from service.mapping.compare import state_diffs
from service.mapping.config import EvictionConfig, MappingConfig, PruneConfig
from service.mapping.mapper import Mapper
from service.mapping.synthetic import SyntheticPipeline, synthetic_frames
from service.records import MapSpec
from service.store.writer import MapStore
from service.worker import RetryPolicy, Worker, WorkerOptions

pytestmark = pytest.mark.neo4j

N = 24
PRUNING = MappingConfig(prune=PruneConfig(enabled=True, min_observations=2, min_cells=150, grace_frames=4))


def _worker(store: MapStore, map_id: str, frames: int, cfg: MappingConfig) -> Worker:
    options = WorkerOptions(retry=RetryPolicy(first_s=0.05, max_s=0.5, give_up_s=60.0), frames=frames)
    pipe = SyntheticPipeline(seed=4, n_objects=60, per_frame=8)
    return Worker(store, map_id, pipe, cfg, options)


def test_a_resumed_worker_with_pruning_and_eviction_stores_the_uninterrupted_map(
    driver: Any, map_id: str
) -> None:
    store = MapStore(driver)
    cfg = PRUNING.model_copy(update={"eviction": EvictionConfig(after_frames=2)})
    _worker(store, map_id, 10, cfg).run(synthetic_frames(N))
    rep = _worker(store, map_id, N, cfg).run(synthetic_frames(N))
    assert (rep.frames_skipped, rep.frames_committed) == (10, N - 10)
    pipe = SyntheticPipeline(seed=4, n_objects=60, per_frame=8)
    spec = MapSpec(map_id, "synthetic", pipe.semantic_dim, pipe.dense_dim, pipe.voxel_size, map_id)
    plain = Mapper(spec, PRUNING)
    pruned = set()
    for f in synthetic_frames(N):
        d = plain.integrate(pipe.process(f))
        pruned |= {o.id for o in d.objects if o.retired_reason == "pruned"}
    assert len(pruned) >= 3
    assert state_diffs(store.load_state(map_id), plain.state()) == []
    with driver.session() as s:
        stored = {
            r["id"]
            for r in s.run(
                "MATCH (o:Object {map_id: $m}) WHERE o.retired_reason = 'pruned' RETURN o.id AS id", m=map_id
            )
        }
    assert stored == pruned
