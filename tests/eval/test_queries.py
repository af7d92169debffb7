"""Labelled real objects and text-query ranking (``service.eval.queries``), and the kitchen label fixture."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.errors import InvalidInput
from service.eval.queries import (
    LabelledObject,
    centroid_under_box,
    colour_camera,
    label_source_options,
    load_labels,
    rank_queries,
)
from service.records import Frame

FIXTURE = Path(__file__).resolve().parents[1] / "data" / "redkitchen_labels.json"


def _frame() -> Frame:
    depth = np.zeros((40, 60), np.float32)
    depth[10:20, 20:30] = 2.0
    depth[15, 25] = 0.0  # a hole: ignored
    K = np.array([[50.0, 0, 30.0], [0, 50.0, 20.0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = (1.0, 2.0, 3.0)
    return Frame(
        frame_idx=0, timestamp=0.0, rgb=np.zeros((40, 60, 3), np.uint8), depth=depth, K=K, T_world_cam=T
    )


def test_centroid_under_box_is_the_median_world_point() -> None:
    c = centroid_under_box(_frame(), (18, 8, 32, 22))  # the box holds the patch and empty pixels
    # 99 pixels u = 20..29, v = 10..19 at z = 2 (x = (u - 30) * 0.04, y = (v - 20) * 0.04), lifted by
    # (1, 2, 3): the 50th x is in column 24 and the 50th y in row 14 (the hole is in column and row 15).
    np.testing.assert_allclose(c, [1.0 - 0.24, 2.0 - 0.24, 5.0], atol=1e-9)
    with pytest.raises(InvalidInput, match="holds no depth"):
        centroid_under_box(_frame(), (0, 0, 10, 10))
    with pytest.raises(InvalidInput, match="outside"):
        centroid_under_box(_frame(), (50, 0, 70, 10))


def test_a_box_drawn_on_unregistered_colour_finds_its_depth_through_the_colour_camera() -> None:
    f = _frame()
    # A colour camera of focal 50 at cx 30 - 5, no baseline: the patch (u 20..29) is at u_c 15..24 there.
    cam = colour_camera({"color_intrinsics": (50.0, 50.0, 25.0, 20.0), "color_baseline": 0.0})
    assert cam is not None and cam[1] == 0.0
    np.testing.assert_allclose(
        centroid_under_box(f, (13, 8, 27, 22), cam), centroid_under_box(f, (18, 8, 32, 22))
    )
    with pytest.raises(InvalidInput, match="holds no depth"):
        centroid_under_box(f, (18, 8, 32, 22), (cam[0], 1.0))  # a 1 m baseline moves it 25 px away
    assert colour_camera({}) is None


def _label(name: str, centroid: tuple[float, float, float], radius: float = 0.2) -> LabelledObject:
    return LabelledObject(name, f"a {name}", 0, (0, 0, 1, 1), radius, centroid)


def test_rank_queries_finds_the_first_object_within_the_radius() -> None:
    ids = ["a", "b", "c"]
    cents = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]])
    emb = np.array([[1.0, 0], [0.6, 0.8], [0.0, 1.0]])
    text = np.array([[1.0, 0.0], [0.0, 2.0]])  # not normalised: ranking is by cosine
    labels = [_label("mug", (1.05, 0, 0)), _label("box", (9.0, 0, 0))]
    res = rank_queries(ids, cents, emb, text, labels, k=2)
    assert res[0].rank == 2 and res[0].top_ids == ("a", "b")
    np.testing.assert_allclose(res[0].top_scores, [1.0, 0.6])
    assert res[1].rank is None and res[1].top_ids == ("c", "b") and res[1].nearest_m == pytest.approx(4.0)
    with pytest.raises(InvalidInput, match="labels but"):
        rank_queries(ids, cents, emb, text[:1], labels)


def test_load_labels_refuses_bad_files(tmp_path: Path) -> None:
    p = tmp_path / "labels.json"
    with pytest.raises(InvalidInput, match="does not exist"):
        load_labels(p)
    p.write_text(json.dumps({"version": 2, "objects": []}))
    with pytest.raises(InvalidInput, match="version 1"):
        load_labels(p)
    row = {
        "name": "mug",
        "query": "a mug",
        "frame": 0,
        "box": [0, 0, 2, 2],
        "radius": 0.1,
        "centroid": [0, 0, 0],
    }
    p.write_text(json.dumps({"version": 1, "objects": [row, row]}))
    with pytest.raises(InvalidInput, match="unique"):
        load_labels(p)
    p.write_text(json.dumps({"version": 1, "objects": [{**row, "box": [0, 0]}]}))
    with pytest.raises(InvalidInput, match="box needs 4 values"):
        load_labels(p)
    p.write_text(json.dumps({"version": 1, "objects": [{k: v for k, v in row.items() if k != "radius"}]}))
    with pytest.raises(InvalidInput, match="needs name, query"):
        load_labels(p)


def test_the_kitchen_fixture_labels_nine_objects_on_two_frames() -> None:
    source, labels = load_labels(FIXTURE)
    assert source.startswith("tum:../shared/data/redkitchen-b")
    assert len(labels) == 9 and {lab.frame for lab in labels} == {5, 36}
    assert {lab.query for lab in labels} == {
        "a table", "a mug", "a chair", "a keyboard", "a magazine", "a monitor", "a storage box"
    }  # fmt: skip
    for lab in labels:
        u0, v0, u1, v1 = lab.box
        assert 0 <= u0 < u1 <= 640 and 0 <= v0 < v1 <= 480 and 0 < lab.radius <= 0.6
    # World up is about -y: the mugs stand above (more negative y than) the table top they stand on.
    by = {lab.name: lab.centroid for lab in labels}
    assert by["mug-white"][1] < by["table"][1] and by["mug-patterned"][1] < by["table"][1] + 0.05


def test_the_kitchen_fixture_carries_its_colour_camera() -> None:
    opts = label_source_options(FIXTURE)
    assert set(opts) == {"color_intrinsics", "color_baseline"}
    assert len(opts["color_intrinsics"]) == 4 and -0.05 < float(opts["color_baseline"]) < 0  # type: ignore[arg-type]
