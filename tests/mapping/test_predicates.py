"""Geometric predicate rules and the heterogeneous GNN (tiny random model through the real loading code)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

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
        frame_idx=0,
        local=syn.local_graph(0, []),
        segment_objects=(),
        pairs=((a.id, b.id),),
        objects=(a, b),
        live=(),
        voxel_size=VS,
    )
    return {(p.subject, p.predicate, p.object) for p in RulesPredicateModel().predict(ctx)}


# ---------------------------------------------------------------------- hand-made scenes at 2 cm voxels

V2 = 0.02


def _cells_box(lo, hi, shell: bool = True) -> np.ndarray:
    """Cells of the box [lo, hi) at 2 cm (its surface only when ``shell``: what a depth camera maps)."""
    a = np.floor(np.asarray(lo) / V2 + 1e-9).astype(int)
    b = np.ceil(np.asarray(hi) / V2 - 1e-9).astype(int) - 1
    g = np.stack(np.meshgrid(*[np.arange(a[i], b[i] + 1) for i in range(3)], indexing="ij"), -1).reshape(
        -1, 3
    )
    if shell:
        g = g[np.any((g == a) | (g == b), axis=1)]
    return g


def _cells_ball(centre, r: float) -> np.ndarray:
    c = np.asarray(centre)
    g = _cells_box(c - r, c + r, shell=False)
    d = np.linalg.norm((g + 0.5) * V2 - c, axis=1)
    return g[(d <= r) & (d > r - 1.5 * V2)]


def _state(seq: int, cells: np.ndarray) -> ObjectState:
    return syn.cell_object(seq, np.unique(np.asarray(cells, np.int64), axis=0), V2, D, E)


def _scene() -> list[ObjectState]:
    """A floor, a wall, a table; on the table a mug, two books side by side, two touching cubes and a tray
    with a ball in it; a picture on the wall."""
    floor = _cells_box([-1.5, -1.5, -0.02], [1.5, 1.5, 0.0])
    wall = _cells_box([-1.5, 1.5, 0.0], [1.5, 1.6, 2.4])
    table = np.concatenate(
        [_cells_box([0.0, 0.0, 0.70], [1.0, 0.6, 0.74])]
        + [_cells_box([x, y, 0.0], [x + 0.04, y + 0.04, 0.70]) for x in (0.0, 0.96) for y in (0.0, 0.56)]
    )
    mug = _cells_box([0.1, 0.4, 0.74], [0.2, 0.5, 0.86])
    book_a = _cells_box([0.1, 0.05, 0.74], [0.3, 0.2, 0.78])
    book_b = _cells_box([0.36, 0.05, 0.74], [0.56, 0.2, 0.78])
    cube_a = _cells_box([0.3, 0.4, 0.74], [0.38, 0.48, 0.82])
    cube_b = _cells_box([0.38, 0.4, 0.74], [0.46, 0.48, 0.82])
    tray = np.concatenate(
        [_cells_box([0.6, 0.2, 0.74], [0.94, 0.54, 0.76])]
        + [
            _cells_box(lo, hi)
            for lo, hi in (
                ([0.6, 0.2, 0.76], [0.62, 0.54, 0.82]),
                ([0.92, 0.2, 0.76], [0.94, 0.54, 0.82]),
                ([0.6, 0.2, 0.76], [0.94, 0.22, 0.82]),
                ([0.6, 0.52, 0.76], [0.94, 0.54, 0.82]),
            )
        ]
    )
    ball = _cells_ball([0.77, 0.37, 0.82], 0.06)
    picture = _cells_box([-0.3, 1.46, 1.2], [0.3, 1.5, 1.6])
    parts = [floor, wall, table, mug, book_a, book_b, cube_a, cube_b, tray, ball, picture]
    return [_state(i, c) for i, c in enumerate(parts)]


FLOOR, WALL, TABLE, MUG, BOOK_A, BOOK_B, CUBE_A, CUBE_B, TRAY, BALL, PICTURE = (f"m:O{i}" for i in range(11))


def _predict(objs: list[ObjectState], up=(0.0, 0.0, 1.0), voxel: float = V2) -> set[tuple[str, str, str]]:
    pad = 0.1
    pairs = tuple(
        (a.id, b.id)
        for i, a in enumerate(objs)
        for b in objs[i + 1 :]
        if np.all(a.bbox_min - pad <= b.bbox_max + pad) and np.all(b.bbox_min - pad <= a.bbox_max + pad)
    )
    ctx = PredicateContext(
        frame_idx=0,
        local=syn.local_graph(0, []),
        segment_objects=(),
        pairs=pairs,
        objects=tuple(objs),
        live=(),
        voxel_size=voxel,
        up=up,
    )
    got = RulesPredicateModel().predict(ctx)
    assert all(0.0 < p.score <= 1.0 and p.source == "rules" for p in got)
    # One predicate per pair: A on B excludes B on A, STANDING_ON excludes LYING_ON.
    assert len({frozenset((p.subject, p.object)) for p in got}) == len(got)
    return {(p.subject, p.predicate, p.object) for p in got}


def test_hand_made_scene_gets_the_generators_relations() -> None:
    got = _predict(_scene())
    assert (MUG, "STANDING_ON", TABLE) in got  # a mug on a table stands on it
    assert (BOOK_A, "LYING_ON", TABLE) in got and (BOOK_B, "LYING_ON", TABLE) in got
    # Two books side by side, 6 cm apart: close by, not on each other.
    assert (BOOK_A, "CLOSE_BY", BOOK_B) in got
    assert (CUBE_A, "TOUCHING", CUBE_B) in got  # side by side in contact
    assert (PICTURE, "ATTACHED_TO", WALL) in got  # a picture on a wall is attached to it
    assert (BALL, "INSIDE", TRAY) in got  # a ball in a tray is inside it
    assert (TRAY, "LYING_ON", TABLE) in got
    assert (TABLE, "STANDING_ON", FLOOR) in got  # furniture stands on the floor (never lies)
    # Structures do not relate to each other; nothing is CLOSE_BY a floor or a wall.
    assert not any({s, o} == {FLOOR, WALL} for s, _, o in got)
    assert not any(p == "CLOSE_BY" and {s, o} & {FLOOR, WALL} for s, p, o in got)


def _rotated(objs: list[ObjectState], R: np.ndarray) -> list[ObjectState]:
    out = []
    for o in objs:
        pts = (np.asarray(o.voxels, np.float64) + 0.5) * V2 @ R.T
        out.append(_state(int(o.id.rpartition("O")[2]), np.floor(pts / V2)))
    return out


def test_rules_measure_heights_along_the_up_axis() -> None:
    """The scene in a KinectFusion-like world frame (up = -y) gives the same predicates as with up = +z."""
    objs = _scene()
    expected = _predict(objs)
    R = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)  # world +z -> -y: the grid maps onto itself
    rotated = _rotated(objs, R)
    assert _predict(rotated, up=(0.0, -1.0, 0.0)) == expected
    # Read with the wrong up axis, the same voxels give other relations.
    assert _predict(rotated) != expected


def test_rules_with_a_tilted_up_axis_keep_the_supports() -> None:
    """A 7 degree tilt re-voxelizes every surface into steps; the supports and attachments stay."""
    t = np.radians(7.0)
    R = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    got = _predict(_rotated(_scene(), R), up=tuple((R @ np.array([0.0, 0.0, 1.0])).tolist()))
    for rel in (
        (MUG, "STANDING_ON", TABLE),
        (BOOK_A, "LYING_ON", TABLE),
        (BALL, "INSIDE", TRAY),
        (PICTURE, "ATTACHED_TO", WALL),
        (TABLE, "STANDING_ON", FLOOR),
    ):
        assert rel in got


def test_rules_output_does_not_depend_on_pair_or_object_order() -> None:
    objs = _scene()
    pairs = tuple((a.id, b.id) for i, a in enumerate(objs) for b in objs[i + 1 :])

    def run(ps, os_):
        ctx = PredicateContext(0, syn.local_graph(0, []), (), ps, tuple(os_), (), V2)
        return RulesPredicateModel().predict(ctx)

    one = run(pairs, objs)
    assert one == run(tuple((b, a) for a, b in reversed(pairs)), list(reversed(objs)))
    assert [p.predicate for p in one] and one == tuple(
        sorted(one, key=lambda p: (p.subject, p.predicate, p.object))
    )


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
    # Threshold 0: every candidate pair gets exactly one predicate (the best direction and label), scored
    # with a probability in (0, 1).
    d = deltas[-1]
    pairs = [frozenset((p.subject, p.object)) for p in d.predicates]
    assert pairs and len(pairs) == len(set(pairs))
    assert all(0.0 < p.score < 1.0 and p.source == "gnn" for p in d.predicates)
    # Later frames carry the earlier predictions as labelled global edges, so scores move.
    first = {frozenset((p.subject, p.object)): p.score for p in deltas[0].predicates}
    later = {frozenset((p.subject, p.object)): p.score for p in deltas[1].predicates}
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
            frame_idx=0,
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
    assert one.keys() == two.keys() and len(one) == 1
    assert all(abs(one[k] - two[k]) < 1e-5 for k in one)


def test_gnn_node_statistics_and_sample_are_numpys_bit_for_bit() -> None:
    from service.mapping.predicates.gnn import _column_stats, _lexicographic, sample_points

    rng = np.random.default_rng(3)
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    for cells in (rng.integers(-300, 300, (m, 3)) for m in (1, 2, 7, 256, 3001)):
        for pts in ((cells + 0.5) * 0.02, ((cells + 0.5) * 0.02) @ rot.T):
            lo, hi, std = _column_stats(pts)
            assert np.array_equal(lo, pts.min(axis=0)) and np.array_equal(hi, pts.max(axis=0))
            assert np.array_equal(std, pts.std(axis=0))
    # Sorted distinct cells are drawn from as they are: the same sample as after sorting them.
    cells = np.unique(rng.integers(-40, 40, (900, 3)), axis=0)
    assert _lexicographic(cells) and not _lexicographic(cells[::-1]) and not _lexicographic(cells[[0, 0, 1]])
    pts = (cells + 0.5) * 0.02
    shuffled = pts[rng.permutation(len(pts))]
    fast = sample_points(pts, np.zeros(3), 1.0, "m:O1", 0, centres=True, ordered=True)
    assert np.array_equal(fast, sample_points(shuffled, np.zeros(3), 1.0, "m:O1", 0, centres=True))


def test_gnn_predicts_on_its_own_thread_count_and_gives_the_callers_back() -> None:
    from service.mapping.predicates.gnn import intra_op_threads

    seen: list[int] = []
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with intra_op_threads(1):
            seen.append(torch.get_num_threads())
        seen.append(torch.get_num_threads())
        with intra_op_threads(None):
            seen.append(torch.get_num_threads())
    finally:
        torch.set_num_threads(before)
    assert seen == [1, 2, 2]
    with pytest.raises(ValidationError):
        GnnPredicateConfig(threads=0)


def test_missing_or_foreign_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ModelUnavailable, match="does not exist"):
        build_predicate_model(GnnPredicateConfig(checkpoint=tmp_path / "none.safetensors"))
    from safetensors.torch import save_file

    other = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(2)}, str(other), metadata={"format": "something-else"})
    with pytest.raises(ModelUnavailable, match="is not a ssg-ipp-gnn"):
        build_predicate_model(GnnPredicateConfig(checkpoint=other))


# ------------------------------------------------------------------------------------------------ up axis


def test_up_axis_is_the_dominant_horizontal_plane_of_a_rotated_scene() -> None:
    from service.mapping.up_axis import camera_up, estimate_up

    R = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)  # world +z -> -y (KinectFusion-like)
    t = np.radians(5.0)
    R = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]]) @ R
    clouds = [(np.asarray(o.voxels) + 0.5) * V2 @ R.T for o in _scene()]
    true_up = R @ np.array([0.0, 0.0, 1.0])
    # A camera looking along the rotated horizontal, held with a 20 degree roll: its up is only roughly up.
    roll = np.radians(20.0)
    cam_y_world = -(np.cos(roll) * true_up + np.sin(roll) * (R @ np.array([1.0, 0.0, 0.0])))
    T = np.eye(4)
    T[:3, 1] = cam_y_world
    est = estimate_up(clouds, camera_up(T))
    assert est is not None and float(est @ true_up) > np.cos(np.radians(1.0))
    # The wall is the larger plane here, but its normal is horizontal: it is not taken.
    assert estimate_up(clouds[1:2], camera_up(T)) is None


def test_mapper_with_auto_up_estimates_the_axis_from_the_map() -> None:
    R = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)
    objs = _rotated(_scene(), R)
    segs = [
        syn.box_segment([0, 0, 0], [0.02, 0.02, 0.02], o.dense, o.semantic, V2) for o in objs
    ]  # placeholders replaced below by the objects' own voxels
    segs = [
        dataclasses.replace(
            s,
            voxels=o.voxels,
            points=((o.voxels + 0.5) * V2).astype(np.float32),
            centroid=o.centroid,
            bbox_min=o.bbox_min,
            bbox_max=o.bbox_max,
        )
        for s, o in zip(segs, objs, strict=True)
    ]
    T = np.eye(4)
    T[:3, :3] = R @ np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], np.float64)  # camera upright in the scene
    g = dataclasses.replace(syn.local_graph(0, segs), T_world_cam=T)
    m = Mapper(MapSpec("m", "test", E, D, V2), MappingConfig(up="auto", spurious={"enabled": False}))
    m.integrate(g)
    assert m.up is not None and np.allclose(m.up, (0.0, -1.0, 0.0), atol=1e-6)
    live = {(p.subject, p.predicate, p.object) for p in m.state().predicates}
    assert ("m:O3", "STANDING_ON", "m:O2") in live  # the mug on the table, measured along -y


# ------------------------------------------------------------------------------------- GNN training


def _scene_frame(objs: list[ObjectState], live: tuple[Predicate, ...] = ()):
    """A frame whose segments are the objects themselves, every near pair a candidate (labels: the rules')."""
    from service.mapping.predicates.gnn import encode_frame

    segs = [
        dataclasses.replace(
            syn.box_segment([0, 0, 0], [0.02, 0.02, 0.02], o.dense, o.semantic, V2),
            voxels=o.voxels,
            points=((o.voxels + 0.5) * V2).astype(np.float32),
            centroid=o.centroid,
            bbox_min=o.bbox_min,
            bbox_max=o.bbox_max,
        )
        for o in objs
    ]
    g = syn.local_graph(0, segs)
    pad = 0.1
    touching = np.array(
        [
            (i, j)
            for i, a in enumerate(objs)
            for j, b in enumerate(objs)
            if i < j
            and np.all(a.bbox_min - pad <= b.bbox_max + pad)
            and np.all(b.bbox_min - pad <= a.bbox_max + pad)
        ],
        np.int64,
    )
    g = dataclasses.replace(g, touching=touching)
    ids = tuple(o.id for o in objs)
    ctx = PredicateContext(0, g, ids, tuple((ids[i], ids[j]) for i, j in touching), tuple(objs), live, V2)
    frame, directed = encode_frame(ctx, D, {p: torch.zeros(50) for p in PREDICATES} | _glove(), seed=0)
    truth = {(p.subject, p.predicate, p.object) for p in RulesPredicateModel().predict(ctx)}
    truth |= {(o, p, s) for s, p, o in truth if p in ("TOUCHING", "CLOSE_BY")}
    y = np.zeros((len(directed), len(PREDICATES)), np.float32)
    for k, (i, j) in enumerate(directed):
        for c, label in enumerate(PREDICATES):
            y[k, c] = float((ids[i], label, ids[j]) in truth)
    return dataclasses.replace(frame, labels=torch.from_numpy(y)), directed, ctx


def _glove() -> dict[str, torch.Tensor]:
    v = label_embeddings(PREDICATES)
    return {p: torch.from_numpy(v[i]) for i, p in enumerate(PREDICATES)}


def test_heterogeneous_batching_offsets_indices_and_keeps_each_frame_alone() -> None:
    from service.mapping.predicates.gnn import GnnArch, PredicateGNN, collate, forward_frame

    objs = _scene()
    f1, _, _ = _scene_frame(objs[:6])
    f2, _, _ = _scene_frame(objs, live=(Predicate(MUG, "STANDING_ON", TABLE, 0.9, "rules"),))
    b = collate([f1, f2])
    nl1, ng1 = f1.local[0].shape[0], f1.glob[0].shape[0]
    assert b.local[0].shape == (nl1 + f2.local[0].shape[0], 256, 3)
    assert b.glob[1].shape == (ng1 + f2.glob[0].shape[0], 11)
    assert b.edges.shape == (2, f1.n_edges + f2.n_edges) and b.labels.shape == (b.n_edges, len(PREDICATES))
    assert b.gg.shape == (2, 1) and b.gg_label.shape == (1, 50)
    # The second frame's indices are shifted by the first frame's node counts; no edge crosses frames.
    assert torch.equal(b.edges[:, f1.n_edges :], f2.edges + nl1)
    assert torch.equal(b.lg[:, f1.lg.shape[1] :], f2.lg + torch.tensor([[nl1], [ng1]]))
    assert int(b.ll[:, : f1.ll.shape[1]].max()) < nl1 <= int(b.ll[:, f1.ll.shape[1] :].min())
    torch.manual_seed(0)
    model = PredicateGNN(GnnArch(dense_dim=D, hidden=16, point_dim=8)).eval()
    with torch.no_grad():
        both = forward_frame(model, b)
        alone = torch.cat([forward_frame(model, f1), forward_frame(model, f2)])
    assert torch.allclose(both, alone, atol=1e-5)


def test_training_loop_overfits_a_tiny_dataset() -> None:
    from service.mapping.predicates.gnn import GnnArch
    from service.mapping.predicates.training import evaluate, train

    frame, _, _ = _scene_frame(_scene())
    assert frame.labels is not None and frame.labels.sum() >= 8
    arch = GnnArch(dense_dim=D, hidden=32, point_dim=16)
    model, rows, _ = train([frame], [], arch, epochs=60, lr=1e-2, batch_frames=1, seed=3)
    _, mean_recall, pair_acc, per = evaluate(model, [frame])
    assert mean_recall >= 0.95 and pair_acc >= 0.9, (mean_recall, pair_acc, per)
    assert rows[-1].train_loss < rows[0].train_loss
    # The same seed gives the same weights.
    again, _, _ = train([frame], [], arch, epochs=3, lr=5e-3, batch_frames=1, seed=3)
    first, _, _ = train([frame], [], arch, epochs=3, lr=5e-3, batch_frames=1, seed=3)
    assert all(
        torch.equal(a, b)
        for a, b in zip(again.state_dict().values(), first.state_dict().values(), strict=True)
    )


def test_gnn_config_defaults_to_the_packaged_checkpoint() -> None:
    from service.mapping.predicates.gnn import PACKAGED_CHECKPOINT, default_checkpoint

    cfg = MappingConfig.model_validate({"predicates": {"type": "gnn"}})
    assert cfg.predicates.checkpoint is None  # the packaged one, so a written config names no machine's path
    assert default_checkpoint().name == PACKAGED_CHECKPOINT and default_checkpoint().parent.name == "weights"
    assert build_predicate_model(cfg.predicates).model.arch.predicates == PREDICATES


def test_packaged_checkpoint_loads_with_its_training_record() -> None:
    from service.mapping.predicates.gnn import checkpoint_metadata, default_checkpoint, load_checkpoint

    path = default_checkpoint()
    assert path.stat().st_size <= 5 * 2**20
    model = load_checkpoint(path)
    assert model.arch.predicates == PREDICATES
    meta = checkpoint_metadata(path)
    assert meta["training"]["seed"] == 0 and meta["training"]["scenes"] == 16
    assert 0.0 < meta["validation"]["mean_recall"] <= 1.0
