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


@pytest.mark.neo4j
def test_ssg_map_takes_the_source_options_of_inspect(
    driver: Any, map_id: str, cli_env: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--stride``, ``--start``, ``--end`` (and the rest of inspect's options) select the frames mapped.

    The perception is the synthetic stand-in (what is mapped is the point, not how it is perceived).
    """
    from typer.testing import CliRunner

    import service.worker
    from service.cli import app

    monkeypatch.setattr(service.worker, "build_pipeline", lambda *a, **k: SyntheticPipeline(seed=1))
    sample = Path(__file__).resolve().parents[1] / "data" / "sample"
    args = ["--source", f"sim:{sample}", "--map-id", map_id, "--preset", "oracle", "--no-progress"]
    out = CliRunner().invoke(app, ["map", *args, "--start", "1", "--end", "8", "--stride", "3"])
    assert out.exit_code == 0, out.output
    assert f"map {map_id}: 3 frames committed" in out.stdout
    import cypher

    with driver.session() as s:
        rows = s.run(cypher.load("examples/frames_of_map"), map_id=map_id)
        assert [r["frame"] for r in rows] == [1, 4, 7]


class _PoisonAt:
    """The synthetic pipeline, raising the way perception does on a poison frame for the given indices."""

    def __init__(self, inner: SyntheticPipeline, poison: set[int]) -> None:
        self.inner, self.poison = inner, poison
        self.semantic_dim, self.dense_dim = inner.semantic_dim, inner.dense_dim
        self.encoder_name, self.voxel_size = inner.encoder_name, inner.voxel_size

    def process(self, frame: Any) -> Any:
        if frame.frame_idx in self.poison:
            raise ValueError("cell_dbscan expects finite coordinates")
        return self.inner.process(frame)


@pytest.mark.neo4j
def test_a_poison_frame_goes_to_dead_letter_and_the_frames_after_it_are_mapped(
    driver: Any, map_id: str, tmp_path: Path
) -> None:
    from service.mapping.compare import state_diffs
    from service.mapping.mapper import Mapper
    from service.records import MapSpec
    from service.spool import Spool
    from service.store.writer import MapStore

    spool = Spool(tmp_path / "spool")
    for f in synthetic_frames(8):
        spool.put(map_id, f)
    store = MapStore(driver)
    pipe = SyntheticPipeline(seed=4)
    options = WorkerOptions(retry=RetryPolicy(first_s=0.05))
    rep = Worker(store, map_id, _PoisonAt(pipe, {3}), MappingConfig(), options).run(
        open_frames(f"spool:{map_id}", spool_dir=tmp_path / "spool")
    )
    assert (rep.frames_committed, rep.frames_dead_lettered, rep.last_frame) == (7, 1, 7)
    assert "1 frames to dead letter" in rep.summary()
    st = spool.status()
    assert st.total == 0 and st.dead_letter == ((map_id, 1),)
    [entry] = spool.dead_letters(map_id)
    assert entry.frame_idx == 3 and entry.reason == "ValueError: cell_dbscan expects finite coordinates"
    assert entry.path.exists()
    # The map is the map of the other seven frames, exactly.
    spec = MapSpec(map_id, pipe.encoder_name, pipe.semantic_dim, pipe.dense_dim, pipe.voxel_size, map_id)
    mapper = Mapper(spec)
    for f in synthetic_frames(8):
        if f.frame_idx != 3:
            mapper.integrate(pipe.process(f))
    assert state_diffs(store.load_state(map_id), mapper.state()) == []
    store.delete_map(map_id)


@pytest.mark.neo4j
def test_poison_from_a_file_source_stops_with_its_error_and_many_in_a_row_stop_a_spool_run(
    driver: Any, map_id: str, tmp_path: Path
) -> None:
    from service.errors import PoisonFrame
    from service.spool import Spool
    from service.store.writer import MapStore
    from service.worker import MAX_CONSECUTIVE_POISON

    store = MapStore(driver)
    options = WorkerOptions(retry=RetryPolicy(first_s=0.05))
    bad = _PoisonAt(SyntheticPipeline(seed=4), {2})
    with pytest.raises(ValueError, match="finite coordinates"):
        Worker(store, map_id, bad, MappingConfig(), options).run(synthetic_frames(4))
    assert store.last_frame(map_id) == 1
    spool = Spool(tmp_path / "spool")
    for f in synthetic_frames(12):
        spool.put(map_id, f)
    everything = _PoisonAt(SyntheticPipeline(seed=4), set(range(2, 12)))
    with pytest.raises(PoisonFrame, match="frame 6 cannot be mapped"):
        Worker(store, map_id, everything, MappingConfig(), options).run(
            open_frames(f"spool:{map_id}", spool_dir=tmp_path / "spool")
        )
    # Four went to dead letter, the fifth in a row stopped the run and stays queued with the rest.
    assert [e.frame_idx for e in spool.dead_letters(map_id)] == list(range(2, 2 + MAX_CONSECUTIVE_POISON - 1))
    assert spool.status().total == 12 - 2 - (MAX_CONSECUTIVE_POISON - 1)
    store.delete_map(map_id)
