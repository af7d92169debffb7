"""The PLY export read back with plyfile: instance = object number, now (capped), as of a frame, uncapped; the
JSON export now, uncapped and as of a frame."""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pytest
from plyfile import PlyData

from tests.api.conftest import VOXEL, E, _info, _obj, about, concept_vectors, segment_of

pytestmark = pytest.mark.neo4j


def _seed(driver: Any, map_id: str) -> None:
    """Frame 0: O0 (a 10-cell observation stored as 4 cells, as the mapper thins large objects) and O1;
    frame 1: O0 seen again one cell higher (10 more cells, stored 4) and O2; frame 2: O1 merged into O0.
    Predicates: O1 STANDING_ON O0 from frame 0, O2 CLOSE_BY O0 from frame 1."""
    from service.records import FrameDelta, MapSpec, Merge, Predicate
    from service.store.writer import MapStore

    store = MapStore(driver)
    store.apply_schema(E)
    store.ensure_map(MapSpec(map_id, "test-encoder", E, 16, VOXEL, name="export"))
    v = concept_vectors()
    seen0 = _obj(f"{map_id}:O0", 0, (1.0, 0.0, 0.8), v["table"], 10)
    stored0 = _obj(f"{map_id}:O0", 0, (1.0, 0.0, 0.8), v["table"], 4)
    o1 = _obj(f"{map_id}:O1", 0, (1.0, 0.5, 0.8), v["mug"], 3)
    store.commit_frame(
        map_id,
        FrameDelta(
            frame=_info(0),
            segments=(segment_of(map_id, 0, 0, seen0), segment_of(map_id, 0, 1, o1)),
            created=(seen0.id, o1.id),
            objects=(stored0, o1),
            predicates=(Predicate(o1.id, "STANDING_ON", stored0.id, 0.9),),
            descriptions=(about(stored0, "table"), about(o1, "mug")),
        ),
    )
    seen1 = _obj(f"{map_id}:O0", 1, (1.0, 0.0, 0.85), v["table"], 10, first=0, n_obs=2)
    stored1 = _obj(f"{map_id}:O0", 1, (1.0, 0.0, 0.85), v["table"], 4, first=0, n_obs=2)
    o2 = _obj(f"{map_id}:O2", 1, (3.0, 1.0, 0.5), v["chair"], 2)
    store.commit_frame(
        map_id,
        FrameDelta(
            frame=_info(1),
            segments=(segment_of(map_id, 1, 0, seen1), segment_of(map_id, 1, 1, o2)),
            created=(o2.id,),
            objects=(stored1, o2),
            predicates=(Predicate(o2.id, "CLOSE_BY", stored1.id, 0.7),),
            descriptions=(about(stored1, "table"),),
        ),
    )
    o1_retired = _obj(f"{map_id}:O1", 0, (1.0, 0.5, 0.8), v["mug"], 3, retired=2)
    o2_again = _obj(f"{map_id}:O2", 2, (3.0, 1.0, 0.5), v["chair"], 2, first=1, n_obs=2)
    store.commit_frame(
        map_id,
        FrameDelta(
            frame=_info(2),
            segments=(segment_of(map_id, 2, 0, o2_again),),
            created=(),
            objects=(o1_retired, stored1, o2_again),
            merges=(Merge(absorbed=o1.id, into=stored1.id),),
        ),
    )


def _ply(client: Any, map_id: str, **params: Any) -> PlyData:
    r = client.get(f"/maps/{map_id}/export.ply", params=params)
    assert r.status_code == 200, r.text
    return PlyData.read(io.BytesIO(r.content))


def _cells(ply: PlyData) -> dict[int, set[tuple[int, int, int]]]:
    v = ply["vertex"]
    cells = np.floor(np.stack([v["x"], v["y"], v["z"]], 1) / VOXEL).astype(int)
    out: dict[int, set[tuple[int, int, int]]] = {}
    for inst, c in zip(v["instance"].tolist(), map(tuple, cells.tolist()), strict=True):
        out.setdefault(inst, set()).add(c)
    return out


def test_ply_instance_is_the_object_number_now_as_of_and_uncapped(
    client: Any, driver: Any, map_id: str
) -> None:
    _seed(driver, map_id)
    now = _ply(client, map_id)
    props = [p.name for p in now["vertex"].properties]
    assert props == ["x", "y", "z", "red", "green", "blue", "instance", "label"]
    assert f"map_id {map_id}" in now.comments and "as_of now" in now.comments
    assert {k: len(c) for k, c in _cells(now).items()} == {0: 4, 2: 2}
    # O0 is a table; O2 has no description yet (-1). The names are the header's "label K NAME" lines.
    assert [c for c in now.comments if c.startswith("label ")] == ["label 0 table"]
    v = now["vertex"]
    assert set(v["label"][v["instance"] == 0].tolist()) == {0}
    assert set(v["label"][v["instance"] == 2].tolist()) == {-1}
    # As of frame 1 O1 is not merged yet, and O0 is the union of what frames 0 and 1 saw (uncapped).
    then = _ply(client, map_id, as_of=1)
    assert "as_of 1" in then.comments
    base = np.floor(np.array([1.0, 0.0, 0.8]) / VOXEL).astype(int)
    up = np.floor(np.array([1.0, 0.0, 0.85]) / VOXEL).astype(int)
    seen = {(base[0] + i, base[1], base[2]) for i in range(10)} | {
        (up[0] + i, up[1], up[2]) for i in range(10)
    }
    assert _cells(then)[0] == seen and {k: len(c) for k, c in _cells(then).items()} == {0: 20, 1: 3, 2: 2}
    # Labels are today's: O1 (merged since) keeps the "mug" it was last given.
    assert [c for c in then.comments if c.startswith("label ")] == ["label 0 mug", "label 1 table"]
    tv = then["vertex"]
    assert set(tv["label"][tv["instance"] == 1].tolist()) == {0}
    as_of_0 = _ply(client, map_id, as_of=0)
    assert {k: len(c) for k, c in _cells(as_of_0).items()} == {0: 10, 1: 3}
    # Uncapped now: every observation, O1's included in O0 since the merge.
    full = _ply(client, map_id, uncapped="true")
    assert "as_of now" in full.comments
    assert {k: len(c) for k, c in _cells(full).items()} == {0: 23, 2: 2}
    v = full["vertex"]
    colours = {tuple(c) for c in np.stack([v["red"], v["green"], v["blue"]], 1)[v["instance"] == 2].tolist()}
    assert len(colours) == 1
    assert client.get(f"/maps/{map_id}/export.ply", params={"as_of": 3}).status_code == 422
    assert client.get("/maps/no-such-map/export.ply").status_code == 404


def test_json_export_now_uncapped_and_as_of_a_frame(client: Any, driver: Any, map_id: str) -> None:
    _seed(driver, map_id)

    def export(**params: Any) -> dict[str, Any]:
        r = client.get(f"/maps/{map_id}/export.json", params=params)
        assert r.status_code == 200, r.text
        return r.json()

    def cells(e: dict[str, Any]) -> dict[str, int]:
        return {o["id"].split(":")[1]: len(o["voxels"]) for o in e["objects"]}

    def triples(e: dict[str, Any]) -> list[tuple[str, str, str]]:
        return [
            (p["subject"].split(":")[1], p["predicate"], p["object"].split(":")[1]) for p in e["predicates"]
        ]

    now = export()
    assert (now["as_of"], now["voxels"], cells(now)) == (None, "stored", {"O0": 4, "O2": 2})
    assert triples(now) == [("O2", "CLOSE_BY", "O0")] and all(
        len(o["descriptor"]) == 11 for o in now["objects"]
    )
    full = export(uncapped="true")
    assert (full["as_of"], full["voxels"], cells(full)) == (None, "observed", {"O0": 23, "O2": 2})
    # As of frame 1: O1 is not merged yet, O0 is what frames 0 and 1 saw, its state the mapper's after frame 1.
    then = export(as_of=1)
    assert (then["as_of"], then["voxels"], cells(then)) == (1, "observed", {"O0": 20, "O1": 3, "O2": 2})
    o0 = then["objects"][0]
    assert o0["n_obs"] == 2 and o0["centroid"] == pytest.approx([1.0, 0.0, 0.85]) and o0["descriptor"] == []
    assert triples(then) == [("O1", "STANDING_ON", "O0"), ("O2", "CLOSE_BY", "O0")]
    first = export(as_of=0)
    assert cells(first) == {"O0": 10, "O1": 3} and triples(first) == [("O1", "STANDING_ON", "O0")]
    assert first["objects"][0]["n_obs"] == 1 and first["objects"][0]["centroid"] == pytest.approx(
        [1.0, 0.0, 0.8]
    )
    # As of the last frame: the map now, with every observed voxel.
    last = export(as_of=2)
    assert cells(last) == cells(full) and triples(last) == triples(now)
    for a, b in zip(last["objects"], now["objects"], strict=True):
        assert (a["n_obs"], a["first_frame"], a["last_frame"]) == (
            b["n_obs"],
            b["first_frame"],
            b["last_frame"],
        )
        assert a["centroid"] == pytest.approx(b["centroid"]) and a["embedding"] == pytest.approx(
            b["embedding"]
        )
    assert client.get(f"/maps/{map_id}/export.json", params={"as_of": 3}).status_code == 422
    assert client.get("/maps/no-such-map/export.json", params={"as_of": 0}).status_code == 404
