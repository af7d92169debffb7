"""Geometric predicate rules and the heterogeneous GNN (tiny random model through the real loading code)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from service.errors import ModelUnavailable
from service.mapping import synthetic as syn
from service.mapping.config import GnnPredicateConfig, MappingConfig, RulesPredicateConfig
from service.mapping.mapper import Mapper
from service.mapping.predicates import build_predicate_model
from service.mapping.predicates.base import PredicateContext
from service.mapping.predicates.glove import label_embeddings
from service.mapping.predicates.rules import RulesPredicateModel
from service.records import PREDICATES, MapSpec, ObjectState, Predicate

VS = 0.05
D, E = 32, 16


def _obj(seq: int, bmin, bmax) -> ObjectState:
    seg = syn.box_segment(bmin, bmax, syn.unit(D, seq), syn.unit(E, seq), VS)
    return ObjectState(
        id=f"m:O{seq}",
        first_frame=0,
        last_frame=0,
        n_obs=1,
        weight=1.0,
        centroid=seg.centroid,
        bbox_min=seg.bbox_min,
        bbox_max=seg.bbox_max,
        descriptor=seg.descriptor,
        dense=seg.dense,
        semantic=seg.semantic,
        voxels=seg.voxels,
    )


def _rules(a: ObjectState, b: ObjectState) -> set[tuple[str, str, str]]:
    ctx = PredicateContext(
        frame_index=0,
        local=syn.local_graph(0, []),
        segment_objects=(),
        pairs=((a.id, b.id),),
        objects=(a, b),
        live=(),
        voxel_size=VS,
    )
    return {(p.subject, p.predicate, p.object) for p in RulesPredicateModel().predict(ctx)}


def test_upright_object_on_a_table_stands_on_it() -> None:
    table = _obj(0, [0, 0, 0], [1.0, 0.6, 0.7])
    bottle = _obj(1, [0.4, 0.2, 0.7], [0.5, 0.3, 0.95])
    got = _rules(table, bottle)
    assert ("m:O1", "STANDING_ON", "m:O0") in got
    assert ("m:O1", "SUPPORTED_BY", "m:O0") in got
    assert not any(s == "m:O0" and p in ("STANDING_ON", "LYING_ON", "SUPPORTED_BY") for s, p, _ in got)


def test_flat_object_lies_on_a_table() -> None:
    table = _obj(0, [0, 0, 0], [1.0, 0.6, 0.7])
    book = _obj(1, [0.2, 0.1, 0.7], [0.5, 0.35, 0.75])
    got = _rules(table, book)
    assert ("m:O1", "LYING_ON", "m:O0") in got and ("m:O1", "STANDING_ON", "m:O0") not in got


def test_small_box_inside_a_large_one() -> None:
    shelf = _obj(0, [0, 0, 0], [1.0, 0.5, 1.0])
    item = _obj(1, [0.3, 0.1, 0.3], [0.5, 0.3, 0.5])
    assert ("m:O1", "INSIDE", "m:O0") in _rules(shelf, item)


def test_picture_on_a_wall_is_attached_to_it() -> None:
    wall = _obj(0, [0, 0, 0], [2.0, 0.1, 2.5])
    picture = _obj(1, [0.5, 0.1, 1.2], [1.0, 0.15, 1.6])
    got = _rules(wall, picture)
    assert ("m:O1", "ATTACHED_TO", "m:O0") in got
    assert ("m:O0", "ATTACHED_TO", "m:O1") not in got


def test_side_by_side_boxes_touch_and_near_boxes_are_close_by() -> None:
    a = _obj(0, [0, 0, 0], [0.4, 0.4, 0.4])
    b = _obj(1, [0.4, 0, 0], [0.8, 0.4, 0.4])
    c = _obj(2, [0.5, 0, 0], [0.9, 0.4, 0.4])
    assert _rules(a, b) == {("m:O0", "TOUCHING", "m:O1")}
    assert _rules(a, c) == {("m:O0", "CLOSE_BY", "m:O2")}
    # Symmetric relations name the older object as subject whatever the pair order.
    assert _rules(b, a) == {("m:O0", "TOUCHING", "m:O1")}


def test_unknown_predicate_model_type_is_a_validation_error() -> None:
    with pytest.raises(ValueError, match="rules"):
        MappingConfig.model_validate({"predicates": {"type": "llm"}})
    assert isinstance(MappingConfig().predicates, RulesPredicateConfig)


def test_glove_label_embeddings_load_offline() -> None:
    vec = label_embeddings(PREDICATES)
    assert vec.shape == (len(PREDICATES), 50) and vec.dtype == np.float32
    assert np.all(np.linalg.norm(vec, axis=1) > 1.0)
    # STANDING_ON and LYING_ON share "on": closer to each other than to INSIDE.
    n = vec / np.linalg.norm(vec, axis=1, keepdims=True)
    i = {p: k for k, p in enumerate(PREDICATES)}
    assert n[i["STANDING_ON"]] @ n[i["LYING_ON"]] > n[i["STANDING_ON"]] @ n[i["INSIDE"]]


# ------------------------------------------------------------------------------------------------ GNN


def _tiny_checkpoint(tmp_path: Path) -> Path:
    from service.mapping.predicates.gnn import GnnArch, PredicateGNN, save_checkpoint

    torch.manual_seed(0)
    model = PredicateGNN(GnnArch(dense_dim=D, hidden=16, point_dim=8))
    path = tmp_path / "ipp.safetensors"
    save_checkpoint(model, path)
    return path


def test_edge_descriptor_is_antisymmetric_and_pointnet_is_order_invariant() -> None:
    from service.mapping.predicates.gnn import PointNet, edge_descriptor

    di = torch.tensor([[0.0, 0, 0, 0.1, 0.1, 0.1, 1.0, 0.5, 0.2, 1.0, 0.1]])
    dj = torch.tensor([[1.0, 2, 0, 0.2, 0.1, 0.3, 0.5, 0.5, 0.4, 0.5, 0.1]])
    e = edge_descriptor(di, dj)
    assert e.shape == (1, 11)
    assert torch.allclose(e, -edge_descriptor(dj, di))
    assert torch.allclose(e[0, 6:], torch.log(dj[0, 6:] / di[0, 6:]))
    net = PointNet(8)
    pts = torch.randn(2, 256, 3)
    assert torch.allclose(net(pts), net(pts[:, torch.randperm(256)]), atol=1e-6)


def test_gnn_checkpoint_round_trip_and_prediction_shapes(tmp_path: Path) -> None:
    from service.mapping.predicates.gnn import load_checkpoint

    path = _tiny_checkpoint(tmp_path)
    model = load_checkpoint(path)
    assert model.arch.dense_dim == D and model.arch.hidden == 16 and model.arch.predicates == PREDICATES
    cfg = MappingConfig(predicates=GnnPredicateConfig(checkpoint=path, threshold=0.0))
    gnn = build_predicate_model(cfg.predicates)
    assert gnn.source == "gnn"
    spec = MapSpec("m", "test", E, D, VS)
    scene = syn.SyntheticScene(dense_dim=D, semantic_dim=E, voxel_size=VS, seed=1, row=3)
    scene.add_objects(6, stack_prob=1.0)
    mapper = Mapper(spec, cfg, predicate_model=gnn)
    deltas = [mapper.integrate(scene.observe(k, list(range(6)))) for k in range(3)]
    # Threshold 0: every label on every directed touching pair, each with a probability in (0, 1).
    d = deltas[-1]
    pairs = {(p.subject, p.object) for p in d.predicates}
    assert pairs and all(0.0 < p.score < 1.0 and p.source == "gnn" for p in d.predicates)
    assert len(d.predicates) == len(pairs) * len(PREDICATES)
    assert all((o, s) in pairs for s, o in pairs)
    # Later frames carry the earlier predictions as labelled global edges, so scores move.
    first = {(p.subject, p.predicate, p.object): p.score for p in deltas[0].predicates}
    later = {(p.subject, p.predicate, p.object): p.score for p in deltas[1].predicates}
    assert any(abs(first[k] - later[k]) > 0 for k in first.keys() & later.keys())


def test_gnn_prediction_does_not_depend_on_segment_order(tmp_path: Path) -> None:
    path = _tiny_checkpoint(tmp_path)
    gnn = build_predicate_model(GnnPredicateConfig(checkpoint=path, threshold=0.0))
    a = _obj(0, [0, 0, 0], [1.0, 0.6, 0.7])
    b = _obj(1, [0.4, 0.2, 0.7], [0.5, 0.3, 0.95])
    sa = syn.box_segment([0, 0, 0], [1.0, 0.6, 0.7], a.dense, a.semantic, VS)
    sb = syn.box_segment([0.4, 0.2, 0.7], [0.5, 0.3, 0.95], b.dense, b.semantic, VS)

    def run(segs, objs) -> dict:
        ctx = PredicateContext(
            frame_index=0,
            local=syn.local_graph(0, segs),
            segment_objects=objs,
            pairs=(("m:O0", "m:O1"),),
            objects=(a, b),
            live=(Predicate("m:O1", "STANDING_ON", "m:O0", 0.9, "rules"),),
            voxel_size=VS,
        )
        return {(p.subject, p.predicate, p.object): p.score for p in gnn.predict(ctx)}

    one = run([sa, sb], ("m:O0", "m:O1"))
    two = run([sb, sa], ("m:O1", "m:O0"))
    assert one.keys() == two.keys() and len(one) == 2 * len(PREDICATES)
    assert all(abs(one[k] - two[k]) < 1e-5 for k in one)


def test_missing_or_foreign_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ModelUnavailable, match="does not exist"):
        build_predicate_model(GnnPredicateConfig(checkpoint=tmp_path / "none.safetensors"))
    from safetensors.torch import save_file

    other = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(2)}, str(other), metadata={"format": "something-else"})
    with pytest.raises(ModelUnavailable, match="is not a ssg-ipp-gnn"):
        build_predicate_model(GnnPredicateConfig(checkpoint=other))


# ------------------------------------------------------------------------------------ pinned rules output


def _seeded_layout() -> list[ObjectState]:
    """Fourteen boxes, most placed on, beside or into an earlier one (seeded): every rule fires somewhere."""
    rng = np.random.default_rng(7)
    objs: list[ObjectState] = []
    for i in range(14):
        size = rng.uniform(0.1, 0.6, 3)
        if objs and rng.random() < 0.7:
            r = objs[int(rng.integers(len(objs)))]
            lo = r.bbox_min + rng.uniform(-0.2, 0.5, 3)
            axis = int(rng.integers(3))
            lo[axis] = r.bbox_max[axis] + rng.choice([-0.05, 0.0, 0.05, 0.1, 0.12])
        else:
            lo = rng.uniform(0, 2, 3)
        objs.append(_obj(i, np.round(lo, 3), np.round(lo + size, 3)))
    return objs


# Computed with the k-d tree implementation of RulesPredicateModel (before the occupancy-grid search): the
# map must stay deterministic, so a faster implementation gives these exact scores and distances.
_PINNED_PREDICATES = [
    ("m:O0", "CLOSE_BY", "m:O1", 1.0),
    ("m:O0", "CLOSE_BY", "m:O3", 1.0),
    ("m:O0", "TOUCHING", "m:O8", 1.0),
    ("m:O1", "STANDING_ON", "m:O0", 0.916667),
    ("m:O1", "SUPPORTED_BY", "m:O0", 1.0),
    ("m:O10", "ATTACHED_TO", "m:O0", 0.615385),
    ("m:O2", "CLOSE_BY", "m:O7", 0.5547),
    ("m:O2", "TOUCHING", "m:O4", 1.0),
    ("m:O3", "ATTACHED_TO", "m:O0", 0.999999),
    ("m:O3", "TOUCHING", "m:O8", 1.0),
    ("m:O6", "TOUCHING", "m:O13", 1.0),
    ("m:O7", "CLOSE_BY", "m:O12", 0.666667),
    ("m:O7", "SUPPORTED_BY", "m:O4", 0.666666),
    ("m:O8", "CLOSE_BY", "m:O10", 0.707107),
]
_PINNED_DISTANCES = {
    ("m:O0", "m:O1"): 0.10000000000000009,  # just over the contact distance (0.1): CLOSE_BY, not TOUCHING
    ("m:O0", "m:O3"): 0.10000000000000009,
    ("m:O0", "m:O8"): 0.0,
    ("m:O0", "m:O10"): 0.0,
    ("m:O2", "m:O4"): 0.0,
    ("m:O2", "m:O7"): 0.1802775637731997,
    ("m:O3", "m:O8"): 0.0,
    ("m:O4", "m:O7"): 0.04999999999999993,
    ("m:O6", "m:O13"): 0.0,
    ("m:O7", "m:O12"): 0.1499999999999999,
    ("m:O8", "m:O10"): 0.1414213562373094,
}


def test_rules_output_is_pinned_bit_for_bit_on_a_seeded_layout() -> None:
    objs = _seeded_layout()
    pad = 0.05
    pairs = tuple(
        (a.id, b.id)
        for i, a in enumerate(objs)
        for b in objs[i + 1 :]
        if np.all(a.bbox_min - pad <= b.bbox_max + pad) and np.all(b.bbox_min - pad <= a.bbox_max + pad)
    )
    assert set(pairs) == set(_PINNED_DISTANCES)
    ctx = PredicateContext(
        frame_index=0,
        local=syn.local_graph(0, []),
        segment_objects=(),
        pairs=pairs,
        objects=tuple(objs),
        live=(),
        voxel_size=VS,
    )
    model = RulesPredicateModel()
    got = model.predict(ctx)
    assert [(p.subject, p.predicate, p.object, p.score) for p in got] == _PINNED_PREDICATES
    assert all(p.source == "rules" for p in got)
    # The order of the pair and of the objects in the context changes nothing.
    flipped = PredicateContext(
        frame_index=0,
        local=syn.local_graph(0, []),
        segment_objects=(),
        pairs=tuple((b, a) for a, b in reversed(pairs)),
        objects=tuple(reversed(objs)),
        live=(),
        voxel_size=VS,
    )
    assert model.predict(flipped) == got
    by_id = {o.id: o for o in objs}
    for (a, b), d in _PINNED_DISTANCES.items():
        assert model._min_distance(by_id[a], by_id[b], VS) == d
        assert model._min_distance(by_id[b], by_id[a], VS) == d


def test_grid_contact_distance_equals_a_kd_tree_query_exactly() -> None:
    from scipy.spatial import cKDTree

    from service.mapping.predicates.rules import _centres, _grid_min_distance

    rng = np.random.default_rng(11)
    used = 0
    for k in range(400):
        voxel = float(rng.choice([0.02, 0.05, 0.013, 0.0371]))
        base = rng.integers(-(2**30), 2**30, 3) if k % 5 == 0 else rng.integers(-3000, 3000, 3)
        a = base + rng.integers(0, 12, (int(rng.integers(1, 300)), 3))
        b = (
            base
            + rng.integers(0, 12, 3) * rng.integers(0, 2, 3)
            + rng.integers(0, 12, (int(rng.integers(1, 300)), 3))
        )
        cs = np.ascontiguousarray(a.astype(np.int32).T)
        co = np.ascontiguousarray(b.astype(np.int32).T)
        expected = float(np.min(cKDTree(_centres(co, voxel)).query(_centres(cs, voxel), k=1)[0]))
        got = _grid_min_distance(cs, co, voxel)
        if got is not None:
            used += 1
            assert got == expected
        else:  # the grid answers up to sqrt(3) cells; beyond that the caller queries the k-d tree
            assert expected > 1.7 * voxel
    assert used > 300
