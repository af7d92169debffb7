"""``ssg drain``: workers sharing the ingest spool's maps, one writer lease per map."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import pytest

from service.dispatch import DrainOptions, DrainReport, drain, waiting_maps
from service.errors import InvalidInput
from service.mapping.config import MappingConfig
from service.mapping.synthetic import SyntheticPipeline, synthetic_frames
from service.worker import RetryPolicy, Worker, WorkerOptions

OPTIONS = WorkerOptions(retry=RetryPolicy(first_s=0.05), pipeline_depth=0)


def test_drain_options_refuse_impossible_values() -> None:
    with pytest.raises(InvalidInput, match="turn_frames must be at least 1"):
        DrainOptions(turn_frames=0)
    with pytest.raises(InvalidInput, match="poll_s > 0"):
        DrainOptions(poll_s=0)


def test_waiting_maps_most_frames_first(tmp_path: Path) -> None:
    from service.spool import Spool

    spool = Spool(tmp_path / "spool")
    frames = synthetic_frames(3)
    for m, n in (("b", 1), ("a", 1), ("c", 3)):
        for f in frames[:n]:
            spool.put(m, f)
    assert waiting_maps(tmp_path / "spool") == ["c", "a", "b"]
    assert waiting_maps(tmp_path / "nothing") == []


@pytest.mark.neo4j
def test_two_draining_workers_share_the_maps_and_pass_over_a_held_one(
    driver: Any, map_id: str, tmp_path: Path
) -> None:
    """Two workers, three maps with frames waiting, one of them held by a third writer: each free map is
    mapped exactly once, frame by frame, into the map one worker alone makes; the held map keeps its frames."""
    from service.mapping.compare import state_diffs
    from service.mapping.mapper import Mapper
    from service.records import MapSpec
    from service.spool import Spool, SpoolSource
    from service.store.writer import MapStore

    store = MapStore(driver)
    spool_dir = tmp_path / "spool"
    spool = Spool(spool_dir)
    a, b, held = f"{map_id}-a", f"{map_id}-b", f"{map_id}-held"
    frames = synthetic_frames(7)
    for m in (a, b, held):
        for f in frames:
            spool.put(m, f)
    # The held map exists (its first frame mapped) and another writer holds its lease.
    Worker(store, held, SyntheticPipeline(seed=4), MappingConfig(), WorkerOptions(frames=1)).run(
        SpoolSource(spool_dir, held)
    )
    store.acquire_lease(held, "somebody-else", 120.0)
    try:
        reports = [DrainReport(), DrainReport()]
        opts = DrainOptions(turn_frames=3, idle_s=0.0)
        workers = [
            threading.Thread(
                target=drain,
                args=(store, spool_dir, SyntheticPipeline(seed=4), MappingConfig(), OPTIONS, opts),
                kwargs={"report": r},
            )
            for r in reports
        ]
        for w in workers:
            w.start()
        for w in workers:
            w.join(timeout=120)
        assert not any(w.is_alive() for w in workers)
        committed: dict[str, int] = {}
        for r in reports:
            for t in r.turns:
                committed[t.map_id] = committed.get(t.map_id, 0) + t.frames_committed
                assert t.frames_committed <= 3
        assert committed == {a: 7, b: 7}
        assert all(r.held_elsewhere >= 1 for r in reports)  # each passed over the held map
        assert dict(spool.status().pending) == {a: 0, b: 0, held: 6}
        # Turn after turn, whoever took them: the map of the seven frames mapped in one run.
        pipe = SyntheticPipeline(seed=4)
        for m in (a, b):
            spec = MapSpec(m, pipe.encoder_name, pipe.semantic_dim, pipe.dense_dim, pipe.voxel_size, m)
            mapper = Mapper(spec)
            for f in frames:
                mapper.integrate(pipe.process(f))
            assert state_diffs(store.load_state(m), mapper.state()) == []
        assert "frames per map" in reports[0].summary()
    finally:
        store.release_lease(held, "somebody-else")
        for m in (a, b, held):
            store.delete_map(m)


@pytest.mark.neo4j
def test_ssg_drain_maps_every_waiting_map_and_says_what_it_did(
    driver: Any, map_id: str, cli_env: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    import service.worker
    from service.cli import app
    from service.config import get_settings
    from service.spool import Spool

    monkeypatch.setattr(service.worker, "build_pipeline", lambda *a, **k: SyntheticPipeline(seed=1))
    monkeypatch.setenv("SSG_HOME", str(tmp_path))
    spool = Spool(tmp_path / "spool")
    one, two = f"{map_id}-1", f"{map_id}-2"
    for m, n in ((one, 5), (two, 2)):
        for f in synthetic_frames(n):
            spool.put(m, f)
    get_settings.cache_clear()  # SSG_HOME set after cli_env cleared it
    out = CliRunner().invoke(app, ["drain", "--preset", "oracle", "--turn-frames", "2", "--idle", "0"])
    try:
        assert out.exit_code == 0, out.output
        assert f"drained 7 frames in 4 turns (frames per map: {one} 5, {two} 2)" in out.stdout
        assert spool.status().total == 0
    finally:
        from service.store.writer import MapStore

        for m in (one, two):
            MapStore(driver).delete_map(m)
