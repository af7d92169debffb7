"""A map's source identity (another recording under its id is refused) and map deletion (store, CLI, API)."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest

from service.errors import Conflict, LeaseHeld
from service.mapping.config import MappingConfig
from service.mapping.synthetic import SyntheticPipeline, synthetic_frames
from service.sources import open_source
from service.sources.identity import identify
from service.store.writer import MapStore
from service.worker import RetryPolicy, Worker, WorkerOptions

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"


def _other_recording(tmp_path: Path) -> Path:
    """The sample with its first depth image changed: another recording of the same layout and intrinsics."""
    import cv2

    other = tmp_path / "other"
    shutil.copytree(SAMPLE, other)
    depth = cv2.imread(str(other / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(other / "depth" / "000000.png"), depth // 2)
    return other


def test_identity_is_the_recording_not_the_path(tmp_path: Path) -> None:
    here = identify(f"sim:{SAMPLE}", open_source(f"sim:{SAMPLE}"))
    assert here is not None and here.format == "sim" and here.size == (320, 240)
    moved = tmp_path / "moved"
    shutil.copytree(SAMPLE, moved)
    there = identify(str(moved), open_source(str(moved)))  # format detected
    assert there is not None and there.path != here.path and there.same_recording(here)
    other = _other_recording(tmp_path)
    changed = identify(f"sim:{other}", open_source(f"sim:{other}"))
    assert changed is not None and not changed.same_recording(here)
    assert identify("spool:m", []) is None


def _run(store: Any, map_id: str, spec: str, n: int = 3) -> Any:
    options = WorkerOptions(retry=RetryPolicy(first_s=0.05), source=identify(spec, open_source(spec)))
    return Worker(store, map_id, SyntheticPipeline(seed=3), MappingConfig(), options).run(synthetic_frames(n))


@pytest.mark.neo4j
def test_another_recording_under_an_existing_map_id_is_refused_naming_both(
    driver: Any, map_id: str, tmp_path: Path
) -> None:
    store = MapStore(driver)
    try:
        assert _run(store, map_id, f"sim:{SAMPLE}").frames_committed == 3
        # The same recording again (resume), also from a moved copy: accepted.
        moved = tmp_path / "moved"
        shutil.copytree(SAMPLE, moved)
        rep = _run(store, map_id, f"sim:{moved}", n=4)
        assert (rep.frames_skipped, rep.frames_committed) == (3, 1)
        other = _other_recording(tmp_path)
        with pytest.raises(Conflict) as info:
            _run(store, map_id, f"sim:{other}", n=5)
        message = str(info.value)
        assert f"map {map_id} was made from sim:{SAMPLE}" in message
        assert f"but this source is sim:{other}" in message and f"ssg maps delete {map_id}" in message
        assert store.last_frame(map_id) == 3  # nothing of the other recording went in
        assert store.acquire_lease(map_id, "someone-else", 5.0)  # and the refused worker let its lease go
    finally:
        store.release_lease(map_id, "someone-else")
        store.delete_map(map_id)


@pytest.mark.neo4j
def test_delete_map_reports_what_it_deleted_in_batches_and_refuses_a_live_writer(
    driver: Any, map_id: str
) -> None:
    from tests.api.conftest import seed_map

    store = MapStore(driver)
    seed_map(driver, map_id)
    store.acquire_lease(map_id, "worker@elsewhere", 30.0)
    with pytest.raises(LeaseHeld, match="worker@elsewhere"):
        store.delete_map(map_id)
    assert store.last_frame(map_id) == 2  # nothing deleted
    store.release_lease(map_id, "worker@elsewhere")
    deleted = store.delete_map(map_id, batch=2)
    counts = (deleted.existed, deleted.frames, deleted.segments, deleted.objects, deleted.object_versions)
    assert counts == (True, 3, 6, 5, 7)  # frames write 2, 2 and 3 object states
    assert deleted.summary() == f"map {map_id} deleted: 3 frames, 6 segments, 5 objects, 7 object versions"
    with driver.session() as s:
        left = s.run("MATCH (n) WHERE n.map_id = $m OR n.id = $m RETURN count(n) AS n", m=map_id).single()[
            "n"
        ]
    assert left == 0
    again = store.delete_map(map_id)
    assert (again.existed, again.frames) == (False, 0)
    assert again.summary() == f"map {map_id}: no such map, nothing deleted"


@pytest.mark.neo4j
def test_ssg_maps_delete(
    driver: Any, neo4j_server: Any, map_id: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    from service.cli import app
    from service.config import get_settings
    from tests.api.conftest import seed_map

    monkeypatch.setenv("NEO4J_URI", neo4j_server[0])
    get_settings.cache_clear()
    try:
        seed_map(driver, map_id)
        runner = CliRunner()
        listed = runner.invoke(app, ["maps", "list"])
        assert listed.exit_code == 0 and f"{map_id}\ttest-encoder\tlast frame 2\t4 objects" in listed.stdout
        done = runner.invoke(app, ["maps", "delete", map_id, "--yes"])
        assert done.exit_code == 0, done.output
        assert (
            done.stdout.strip() == f"map {map_id} deleted: 3 frames, 6 segments, 5 objects, 7 object versions"
        )
        missing = runner.invoke(app, ["maps", "delete", map_id, "--yes"])
        assert missing.exit_code == 1 and "no such map" in missing.stdout
        refused = runner.invoke(app, ["maps", "delete", map_id], input="n\n")
        assert refused.exit_code == 1 and "Aborted" in refused.output
    finally:
        get_settings.cache_clear()
