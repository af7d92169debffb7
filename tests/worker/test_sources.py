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
    driver: Any, map_id: str, neo4j_server: tuple[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--stride``, ``--start``, ``--end`` (and the rest of inspect's options) select the frames mapped.

    The perception is the synthetic stand-in (what is mapped is the point, not how it is perceived).
    """
    from typer.testing import CliRunner

    import service.worker
    from service.cli import app
    from service.config import get_settings

    monkeypatch.setattr(service.worker, "build_pipeline", lambda *a, **k: SyntheticPipeline(seed=1))
    uri, auth = neo4j_server
    monkeypatch.setenv("NEO4J_URI", uri)
    if auth is not None:
        monkeypatch.setenv("NEO4J_USER", auth[0])
        monkeypatch.setenv("NEO4J_PASSWORD", auth[1])
    get_settings.cache_clear()
    sample = Path(__file__).resolve().parents[1] / "data" / "sample"
    args = ["--source", f"sim:{sample}", "--map-id", map_id, "--preset", "oracle", "--no-progress"]
    try:
        out = CliRunner().invoke(app, ["map", *args, "--start", "1", "--end", "8", "--stride", "3"])
    finally:
        get_settings.cache_clear()
    assert out.exit_code == 0, out.output
    assert f"map {map_id}: 3 frames committed" in out.stdout
    import cypher

    with driver.session() as s:
        rows = s.run(cypher.load("examples/frames_of_map"), map_id=map_id)
        assert [r["frame"] for r in rows] == [1, 4, 7]
