"""Object descriptions: labels ranked from a vocabulary by the embedding, structural kind, gravity-aligned size."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from service.errors import InvalidInput
from service.mapping import synthetic as syn
from service.mapping.config import LabelsConfig
from service.mapping.labels import Vocabulary, label_set, scannet200, vocabulary_from_config
from service.mapping.mapper import Mapper
from service.records import MapSpec

VS = 0.05
E = 8
WORDS = ("mug", "table", "floor", "wall")


def _basis() -> dict[str, np.ndarray]:
    return {w: np.eye(E, dtype=np.float32)[i] for i, w in enumerate(WORDS)}


def _encode(texts: list[str]) -> np.ndarray:
    b = _basis()
    return np.stack([b[t] if t in b else np.eye(E, dtype=np.float32)[-1] for t in texts])


def _vocab(top_k: int = 3) -> Vocabulary:
    return Vocabulary.embed("custom", WORDS, _encode, top_k=top_k)


def test_default_vocabulary_is_scannet200() -> None:
    names = scannet200()
    assert len(names) == 200 == len(set(names))
    assert names[:4] == ("wall", "chair", "floor", "table") and "cup" in names and names[-1] == "mattress"
    assert LabelsConfig().vocabulary == "scannet200" and label_set("nyu40")[0] == "wall"
    with pytest.raises(InvalidInput, match="unknown label set"):
        label_set("coco")


def test_rank_orders_labels_by_cosine_and_refuses_other_dimensions() -> None:
    v = _vocab()
    b = _basis()
    (labels, scores), (labels2, scores2) = v.rank(np.stack([b["table"], 2.0 * b["mug"] + b["wall"]]))
    assert labels == ("table", "mug", "floor") and scores == (
        1.0,
        0.0,
        0.0,
    )  # ties keep the vocabulary's order
    assert labels2 == ("mug", "wall", "table")
    assert scores2 == pytest.approx((2 / np.sqrt(5), 1 / np.sqrt(5), 0.0), abs=1e-6)
    with pytest.raises(InvalidInput, match="4-d"):
        v.rank(np.ones((1, 4), np.float32))
    with pytest.raises(InvalidInput, match="distinct"):
        Vocabulary.embed("custom", ["mug", "mug"], _encode)
    cfg = LabelsConfig(vocabulary=["table", "mug"], top_k=1)
    custom = vocabulary_from_config(cfg, _encode)
    assert custom is not None and custom.name == "custom" and custom.labels == ("table", "mug")
    assert vocabulary_from_config(LabelsConfig(enabled=False), _encode) is None


def _mapper() -> Mapper:
    spec = MapSpec(map_id="m", encoder="test", semantic_dim=E, dense_dim=16, voxel_size=VS)
    return Mapper(spec, vocabulary=_vocab())


def _frame(index: int, segments: list) -> object:
    local = syn.local_graph(index, segments)
    T = np.eye(4)
    T[:3, 3] = (0.0, 0.0, 1.5)  # the camera 1.5 m above the floor: a plane above it is the ceiling
    return dataclasses.replace(local, T_world_cam=T)


def test_kind_size_and_labels_of_structure_and_objects() -> None:
    b = _basis()
    dense = [syn.unit(16, s) for s in range(4)]
    segs = [
        syn.box_segment([0, 0, -0.05], [3.0, 3.0, 0.0], dense[0], b["floor"], VS),  # floor
        syn.box_segment([0, 3.0, 0], [3.0, 3.1, 2.5], dense[1], b["wall"], VS),  # wall
        syn.box_segment([0, 0, 2.5], [3.0, 3.0, 2.55], dense[2], b["floor"], VS),  # ceiling
        syn.box_segment([1.0, 1.0, 0.0], [2.0, 1.6, 0.75], dense[3], b["table"], VS),  # table
    ]
    delta = _mapper().integrate(_frame(0, segs))
    about = {d.object_id: d for d in delta.descriptions}
    assert [about[f"m:O{i}"].kind for i in range(4)] == ["floor", "wall", "ceiling", "object"]
    table = about["m:O3"]
    assert table.labels == ("table", "mug", "floor") and table.label_scores[0] == pytest.approx(1.0)
    assert table.vocabulary == "custom"
    # Gravity-aligned sides (longest horizontal first) and height, trimmed at the 2nd and 98th percentiles.
    assert table.size == pytest.approx((1.0, 0.6, 0.75), rel=0.08)
    assert table.bottom == pytest.approx(0.0, abs=0.03) and table.top == pytest.approx(0.75, abs=0.03)
    assert about["m:O0"].size[2] == pytest.approx(VS, abs=1e-6) and about["m:O0"].size[0] > 2.8


def test_labels_follow_the_embedding_as_it_changes() -> None:
    b = _basis()
    f = syn.unit(16, 1)
    m = _mapper()
    box = ([0, 0, 0.4], [0.1, 0.1, 0.52])
    first = m.integrate(_frame(0, [syn.box_segment(*box, f, b["mug"], VS)]))
    assert first.descriptions[0].labels[0] == "mug"
    for k in range(1, 4):  # three views that look like a table: the running mean turns towards it
        delta = m.integrate(_frame(k, [syn.box_segment(*box, f, b["table"], VS)]))
    (d,) = delta.descriptions
    assert d.object_id == "m:O0" and d.labels[:2] == ("table", "mug")
    (state,) = m.state().objects
    assert d.label_scores == pytest.approx([float(state.semantic @ b[w]) for w in d.labels], abs=1e-6)
