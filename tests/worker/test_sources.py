"""Where the worker's frames come from: the API's ingest spool, and bad presets or sources."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from service.errors import InvalidInput
from service.mapping.config import MappingConfig
from service.mapping.synthetic import SyntheticPipeline, synthetic_frames
from service.worker import RetryPolicy, Worker, WorkerOptions, build_pipeline, open_frames


def test_unknown_preset_is_refused() -> None:
    with pytest.raises(InvalidInput, match="unknown preset 'fast'"):
        build_pipeline("fast")


def test_unknown_source_format_is_refused(tmp_path: Path) -> None:
    with pytest.raises(InvalidInput):
        open_frames(f"nosuchformat:{tmp_path}")


@pytest.mark.neo4j
def test_worker_drains_the_ingest_spool_and_acknowledges_committed_frames(
    driver: Any, map_id: str, tmp_path: Path
) -> None:
    from service.spool import Spool
    from service.store.writer import MapStore

    spool = Spool(tmp_path / "spool")
    for f in synthetic_frames(6):
        spool.put(map_id, f)
    assert spool.status().total == 6
    store = MapStore(driver)
    options = WorkerOptions(retry=RetryPolicy(first_s=0.05))

    def run(map_id: str, frames: Any) -> Any:
        return Worker(store, map_id, SyntheticPipeline(seed=4), MappingConfig(), options).run(frames)

    rep = run(map_id, open_frames(f"spool:{map_id}", spool_dir=tmp_path / "spool"))
    assert rep.frames_committed == 6 and spool.status().total == 0
    ref = map_id + "-ref"
    run(ref, synthetic_frames(6))
    a, b = store.load_state(map_id), store.load_state(ref)
    assert len(a.objects) == len(b.objects) > 0
    assert [o.n_obs for o in a.objects] == [o.n_obs for o in b.objects]
    # Same frames through the spool or straight from a source: the same objects, seq by seq.
    assert [(o.first_frame, o.last_frame, o.voxels.shape) for o in a.objects] == [
        (o.first_frame, o.last_frame, o.voxels.shape) for o in b.objects
    ]
