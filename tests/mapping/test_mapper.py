"""The mapper on hand-made local graphs: association, refinement, retirement, spurious rule, determinism, resume."""

from __future__ import annotations

import numpy as np
import pytest

from service.errors import Conflict, InvalidInput
from service.mapping import geometry as geo
from service.mapping import synthetic as syn
from service.mapping.compare import delta_diffs, state_diffs
from service.mapping.config import MappingConfig, SpuriousConfig, Stage2Config
from service.mapping.mapper import Mapper
from service.records import MapSpec, MapState, Merge, ObjectState, Predicate

VS = 0.05
D, E = 32, 16


def _spec(map_id: str = "m") -> MapSpec:
    return MapSpec(map_id=map_id, encoder="test", semantic_dim=E, dense_dim=D, voxel_size=VS)


def _other(f: np.ndarray, seed: int) -> np.ndarray:
    """A unit feature orthogonal to ``f``: another object, as different as features get."""
    g = syn.unit(D, seed)
    return geo.normalise(g - float(g @ f) * f)


def _seg(bmin, bmax, dense, sem=None, view=1.0):
    return syn.box_segment(bmin, bmax, dense, syn.unit(E, 99) if sem is None else sem, VS, view_score=view)


def test_two_views_of_one_box_merge() -> None:
    f = syn.unit(D, 1)
    m = Mapper(_spec())
    d0 = m.integrate(syn.local_graph(0, [_seg([0, 0, 0], [0.4, 0.4, 0.4], f)]))
    d1 = m.integrate(
        syn.local_graph(1, [_seg([0.05, 0, 0], [0.45, 0.35, 0.4], syn.jitter(f, 0.2, 7), view=0.5)])
    )
    assert d0.created == ("m:O0",)
    assert d1.created == ()
    assert d1.segments[0].object_id == "m:O0"
    assert d1.segments[0].id == "m:F1:S0"
    (o,) = m.state().objects
    assert (o.id, o.n_obs, o.first_frame, o.last_frame) == ("m:O0", 2, 0, 1)
    assert o.weight == pytest.approx(1.5)
    # The object's voxels are the union of both views: x from 0 to 0.45 m.
    assert o.bbox_min[0] == pytest.approx(0.0) and o.bbox_max[0] == pytest.approx(0.45)
    # The running mean leans towards the better view (weight 1.0 against 0.5).
    assert float(o.dense @ f) > float(o.dense @ d1.segments[0].dense)
    assert np.linalg.norm(o.dense) == pytest.approx(1.0, abs=1e-5)


def test_two_touching_boxes_with_different_features_stay_apart() -> None:
    f = syn.unit(D, 1)
    g = _other(f, 2)
    assert abs(float(f @ g)) < 1e-5
    m = Mapper(_spec())
    for frame in range(3):
        d = m.integrate(
            syn.local_graph(
                frame, [_seg([0, 0, 0], [0.2, 0.2, 0.2], f), _seg([0.2, 0, 0], [0.4, 0.2, 0.2], g)]
            )
        )
        assert d.merges == ()
    assert [o.id for o in m.state().objects] == ["m:O0", "m:O1"]
    assert [o.n_obs for o in m.state().objects] == [3, 3]
    # They touch: the rules give a symmetric TOUCHING (subject = the older object).
    assert [(p.subject, p.predicate, p.object) for p in m.state().predicates] == [
        ("m:O0", "TOUCHING", "m:O1")
    ]


def test_overlapping_boxes_with_different_features_are_not_merged_by_refinement() -> None:
    f = syn.unit(D, 1)
    g = _other(f, 2)
    m = Mapper(_spec())
    d = m.integrate(
        syn.local_graph(0, [_seg([0, 0, 0], [0.4, 0.4, 0.4], f), _seg([0.1, 0, 0], [0.5, 0.4, 0.4], g)])
    )
    assert d.merges == () and len(m.state().objects) == 2


def _chain(config: MappingConfig) -> tuple[Mapper, object]:
    f = syn.unit(D, 1)
    segs = [
        _seg([0.0, 0, 0], [0.3, 0.3, 0.3], syn.jitter(f, 0.1, 1)),
        _seg([0.1, 0, 0], [0.9, 0.3, 0.3], syn.jitter(f, 0.1, 2)),
        _seg([0.6, 0, 0], [0.9, 0.3, 0.3], syn.jitter(f, 0.1, 3)),
    ]
    # A and C share no voxel: only the chain through B can join them.
    a, c = geo.pack(segs[0].voxels), geo.pack(segs[2].voxels)
    assert geo.overlap(a, 0, c, 0) == 0.0
    m = Mapper(_spec(), config)
    return m, m.integrate(syn.local_graph(0, segs))


def test_chain_a_b_c_collapses_within_one_frame() -> None:
    m, d = _chain(MappingConfig())
    assert d.created == ("m:O0", "m:O1", "m:O2")
    assert {(x.absorbed, x.into) for x in d.merges} == {("m:O1", "m:O0"), ("m:O2", "m:O0")}
    (alive,) = m.state().objects
    assert alive.id == "m:O0" and alive.n_obs == 3
    assert alive.bbox_min[0] == pytest.approx(0.0) and alive.bbox_max[0] == pytest.approx(0.9)


def _bridge(config: MappingConfig) -> tuple[Mapper, object]:
    """A and C, seen three times each and never overlapping, then one segment B over 2/3 of A and all of C."""
    f = syn.unit(D, 1)
    m = Mapper(_spec(), config)
    for frame in range(3):
        m.integrate(
            syn.local_graph(
                frame,
                [
                    _seg([0.0, 0, 0], [0.3, 0.3, 0.3], syn.jitter(f, 0.1, 10 + frame)),
                    _seg([0.6, 0, 0], [0.9, 0.3, 0.3], syn.jitter(f, 0.1, 20 + frame)),
                ],
            )
        )
    b = _seg([0.1, 0, 0], [0.9, 0.6, 0.3], syn.jitter(f, 0.1, 30))
    a_keys, c_keys, b_keys = (geo.pack(o.voxels) for o in (*m.state().objects, b))
    assert geo.overlap(a_keys, 0, c_keys, 0) == 0.0
    assert geo.overlap(a_keys, 0, b_keys, 0) == pytest.approx(2 / 3)
    assert geo.overlap(c_keys, 0, b_keys, 0) == 1.0
    return m, m.integrate(syn.local_graph(3, [b]))


def test_a_fragment_over_two_established_objects_joins_one_of_them() -> None:
    m, d = _bridge(MappingConfig())
    # B is a new object (it fits neither well enough for stage 1), and stage 2 has edges A-B and B-C but
    # none A-C: both A and C are established (3 observations), so B joins C, which it overlaps most.
    assert d.created == ("m:O2",)
    assert d.merges == (Merge(absorbed="m:O2", into="m:O1"),)
    assert [(o.id, o.n_obs) for o in m.state().objects] == [("m:O0", 3), ("m:O1", 4)]


def test_without_the_guard_a_fragment_chains_established_objects() -> None:
    m, d = _bridge(MappingConfig(stage2=Stage2Config(bridge_min_obs=None)))
    assert {(x.absorbed, x.into) for x in d.merges} == {("m:O1", "m:O0"), ("m:O2", "m:O0")}
    assert [(o.id, o.n_obs) for o in m.state().objects] == [("m:O0", 7)]
    # Objects seen fewer times than bridge_min_obs are not established: the chain collapses as before.
    m, d = _bridge(MappingConfig(stage2=Stage2Config(bridge_min_obs=4)))
    assert [(o.id, o.n_obs) for o in m.state().objects] == [("m:O0", 7)]


def test_greedy_only_keeps_the_chain_fragments() -> None:
    m, d = _chain(MappingConfig(refinement="none"))
    assert d.merges == () and len(m.state().objects) == 3


def test_retired_object_stays_in_history() -> None:
    m, d = _chain(MappingConfig())
    states = {o.id: o for o in d.objects}
    assert set(states) == {"m:O0", "m:O1", "m:O2"}
    assert states["m:O0"].retired_frame is None
    assert states["m:O1"].retired_frame == 0 and states["m:O2"].retired_frame == 0
    # The absorbed objects keep their own observation: their segments stay assigned to them.
    assert [s.object_id for s in d.segments] == ["m:O0", "m:O1", "m:O2"]
    assert states["m:O1"].voxels.shape[0] > 0 and states["m:O1"].n_obs == 1
    # The working state has only the survivor; ids are never reused.
    assert m.state().next_object_seq == 3
    nxt = m.integrate(syn.local_graph(1, [_seg([5, 5, 0], [5.3, 5.3, 0.3], syn.unit(D, 50))]))
    assert nxt.created == ("m:O3",)


def test_merge_removes_the_absorbed_objects_predicates() -> None:
    f = syn.unit(D, 1)
    g = _other(f, 2)
    m = Mapper(_spec())
    # Frame 0: a table top (f) in two fragments far enough apart to stay two objects, a cup (g) on the right one.
    left = _seg([0.0, 0, 0], [0.3, 0.6, 0.3], f)
    right = _seg([0.5, 0, 0], [0.8, 0.6, 0.3], syn.jitter(f, 0.1, 4))
    cup = _seg([0.55, 0.1, 0.3], [0.65, 0.2, 0.45], g)
    d0 = m.integrate(syn.local_graph(0, [left, right, cup]))
    assert d0.merges == ()
    assert ("m:O2", "STANDING_ON", "m:O1") in {(p.subject, p.predicate, p.object) for p in d0.predicates}
    # Frame 1: a view of the whole top joins O0 (best IoU); stage 2 then absorbs O1 (voxel overlap, same feature).
    whole = _seg([0.0, 0, 0], [0.8, 0.6, 0.3], syn.jitter(f, 0.1, 5))
    d1 = m.integrate(syn.local_graph(1, [whole, _seg([0.55, 0.1, 0.3], [0.65, 0.2, 0.45], g)]))
    assert [(x.absorbed, x.into) for x in d1.merges] == [("m:O1", "m:O0")]
    assert ("m:O2", "STANDING_ON", "m:O1") in d1.predicates_removed
    assert ("m:O2", "STANDING_ON", "m:O0") in {(p.subject, p.predicate, p.object) for p in d1.predicates}
    live = {(p.subject, p.predicate, p.object) for p in m.state().predicates}
    assert all("m:O1" not in (s, o) for s, _, o in live)


def test_spurious_object_is_retired_after_the_grace_period_and_keeps_its_observation() -> None:
    cfg = MappingConfig(spurious=SpuriousConfig(min_voxels=8, grace_frames=2))
    m = Mapper(_spec(), cfg)
    big = _seg([0, 0, 0], [0.4, 0.4, 0.4], syn.unit(D, 1))
    speck = _seg([2, 2, 2], [2.05, 2.05, 2.05], syn.unit(D, 2))  # one voxel, seen once
    d0 = m.integrate(syn.local_graph(0, [big, speck]))
    assert d0.created == ("m:O0", "m:O1") and d0.segments[1].object_id == "m:O1"
    d1 = m.integrate(syn.local_graph(1, [big]))
    assert all(o.retired_frame is None for o in d1.objects)
    d2 = m.integrate(syn.local_graph(2, [big]))
    retired = [o for o in d2.objects if o.retired_frame is not None]
    assert [(o.id, o.retired_frame, o.n_obs) for o in retired] == [("m:O1", 2, 1)]
    assert d2.merges == ()
    assert [o.id for o in m.state().objects] == ["m:O0"]


def test_tiny_object_seen_again_is_not_spurious() -> None:
    cfg = MappingConfig(spurious=SpuriousConfig(min_voxels=8, grace_frames=2))
    m = Mapper(_spec(), cfg)
    g = syn.unit(D, 2)
    for frame in range(4):
        m.integrate(syn.local_graph(frame, [_seg([2, 2, 2], [2.05, 2.05, 2.05], g)]))
    (o,) = m.state().objects
    assert o.n_obs == 4 and o.retired_frame is None


def test_voxel_cap_is_deterministic_and_overlap_stays_unbiased() -> None:
    cfg = MappingConfig(max_voxels=400)
    f = syn.unit(D, 1)
    m = Mapper(_spec(), cfg)
    big = _seg([0, 0, 0], [1.0, 1.0, 0.5], f)  # 20 x 20 x 10 = 4000 cells
    assert big.voxels.shape[0] == 4000
    m.integrate(syn.local_graph(0, [big]))
    (o,) = m.state().objects
    assert 100 <= o.voxels.shape[0] <= 400
    # The box still spans the whole object even though most cells were dropped.
    assert o.bbox_max[0] - o.bbox_min[0] == pytest.approx(1.0, abs=2 * VS)
    m2 = Mapper(_spec(), cfg)
    m2.integrate(syn.local_graph(0, [big]))
    assert np.array_equal(m2.state().objects[0].voxels, o.voxels)
    # Consistent thinning: a half of the box overlaps the thinned whole by about 100 %.
    keys = geo.pack(o.voxels)
    lv = geo.level_of(keys, 400)
    half = geo.pack(_seg([0, 0, 0], [0.5, 1.0, 0.5], f).voxels)
    assert lv >= 3
    assert geo.overlap(keys, lv, half, 0) == pytest.approx(1.0)


def test_out_of_order_frame_and_wrong_dimensions_are_refused() -> None:
    m = Mapper(_spec())
    m.integrate(syn.local_graph(3, [_seg([0, 0, 0], [0.2, 0.2, 0.2], syn.unit(D, 1))]))
    with pytest.raises(Conflict, match="not after the last integrated frame 3"):
        m.integrate(syn.local_graph(3, []))
    bad = syn.box_segment([0, 0, 0], [0.2, 0.2, 0.2], syn.unit(D + 1, 1), syn.unit(E, 1), VS)
    with pytest.raises(InvalidInput, match=r"expected \(32,\)"):
        m.integrate(syn.local_graph(4, [bad]))


def test_full_refinement_runs_only_every_n_frames() -> None:
    cfg = MappingConfig(refinement="full", stage2=Stage2Config(full_every=4))
    f = syn.unit(D, 1)
    m = Mapper(_spec(), cfg)
    # Frame 1: two overlapping fragments of one object (stage 1 sees an empty map, so both are new).
    pair = [_seg([0, 0, 0], [0.3, 0.3, 0.3], f), _seg([0.1, 0, 0], [0.4, 0.3, 0.3], syn.jitter(f, 0.1, 2))]
    m.integrate(syn.local_graph(0, [_seg([5, 5, 0], [5.2, 5.2, 0.2], syn.unit(D, 9))]))
    d1 = m.integrate(syn.local_graph(1, pair))
    assert d1.merges == ()
    d2 = m.integrate(syn.local_graph(2, []))
    d4 = m.integrate(syn.local_graph(4, []))
    assert d2.merges == () and [(x.absorbed, x.into) for x in d4.merges] == [("m:O2", "m:O1")]


def _sequence(seed: int = 3, frames: int = 14) -> tuple[syn.SyntheticScene, list]:
    scene = syn.SyntheticScene(dense_dim=D, semantic_dim=E, voxel_size=VS, seed=seed, row=6)
    scene.add_objects(24)
    graphs = []
    for k in range(frames):
        if k == 7:
            scene.add_objects(6)
        graphs.append(scene.observe(k, scene.neighbourhood(8), split_prob=0.3))
    return scene, graphs


def test_same_input_gives_identical_deltas() -> None:
    _, graphs = _sequence()
    _, again = _sequence()
    a, b = Mapper(_spec()), Mapper(_spec())
    merges = preds = 0
    for g1, g2 in zip(graphs, again, strict=True):
        d1, d2 = a.integrate(g1), b.integrate(g2)
        assert delta_diffs(d1, d2) == []
        merges += len(d1.merges)
        preds += len(d1.predicates)
    # The sequence exercises refinement and predicates, so the comparison covers them.
    assert merges > 0 and preds > 0
    assert state_diffs(a.state(), b.state()) == []


def _round_trip(state: MapState, rng: np.random.Generator) -> MapState:
    """What a store gives back: arrays rebuilt from lists/bytes, voxel rows in another order, objects shuffled."""

    def obj(o: ObjectState) -> ObjectState:
        vox = o.voxels[rng.permutation(o.voxels.shape[0])]
        return ObjectState(
            id=str(o.id),
            first_frame=int(o.first_frame),
            last_frame=int(o.last_frame),
            n_obs=int(o.n_obs),
            weight=float(o.weight),
            centroid=np.array([float(x) for x in o.centroid], dtype=np.float32),
            bbox_min=np.array(o.bbox_min.tolist(), dtype=np.float32),
            bbox_max=np.array(o.bbox_max.tolist(), dtype=np.float32),
            descriptor=np.array(o.descriptor.tolist(), dtype=np.float32),
            dense=np.frombuffer(o.dense.astype("<f4").tobytes(), dtype="<f4").astype(np.float32),
            semantic=np.array(o.semantic.tolist(), dtype=np.float32),
            voxels=np.frombuffer(vox.astype("<i4").tobytes(), dtype="<i4").reshape(-1, 3).astype(np.int32),
        )

    objs = [obj(o) for o in state.objects]
    order = rng.permutation(len(objs))
    return MapState(
        spec=state.spec,
        last_frame=state.last_frame,
        objects=tuple(objs[i] for i in order),
        predicates=tuple(
            Predicate(p.subject, p.predicate, p.object, float(p.score), p.source)
            for p in state.predicates[::-1]
        ),
        next_object_seq=state.next_object_seq,
        up=state.up,
    )


@pytest.mark.parametrize("k", [0, 5, 9])
def test_resume_from_a_round_tripped_state_gives_the_same_map(k: int) -> None:
    _, graphs = _sequence()
    straight = Mapper(_spec())
    deltas = [straight.integrate(g) for g in graphs]
    first = Mapper(_spec())
    for g in graphs[: k + 1]:
        first.integrate(g)
    resumed = Mapper(_spec(), MappingConfig(), _round_trip(first.state(), np.random.default_rng(k)))
    for g, d in zip(graphs[k + 1 :], deltas[k + 1 :], strict=True):
        assert delta_diffs(resumed.integrate(g), d) == []
    assert state_diffs(resumed.state(), straight.state()) == []


def test_state_refuses_another_maps_state() -> None:
    other = Mapper(_spec("other")).state()
    with pytest.raises(InvalidInput, match="state of map 'other'"):
        Mapper(_spec("m"), MappingConfig(), other)


def test_two_segments_of_one_frame_never_join_the_same_object_in_stage_1() -> None:
    f = syn.unit(D, 1)
    m = Mapper(_spec(), MappingConfig(refinement="none"))
    m.integrate(syn.local_graph(0, [_seg([0, 0, 0], [0.8, 0.4, 0.4], f)]))
    # Two halves of the box in one frame, both fitting the object fully: the one with the better affinity
    # (its feature is the object's own) takes it, the other becomes a new object.
    d = m.integrate(
        syn.local_graph(
            1,
            [
                _seg([0.0, 0, 0], [0.3, 0.4, 0.4], syn.jitter(f, 0.05, 2)),
                _seg([0.3, 0, 0], [0.8, 0.4, 0.4], f),
            ],
        )
    )
    assert [s.object_id for s in d.segments] == ["m:O1", "m:O0"]
    assert d.created == ("m:O1",)
    # With refinement the duplicate is merged back in the same frame.
    m2 = Mapper(_spec())
    m2.integrate(syn.local_graph(0, [_seg([0, 0, 0], [0.8, 0.4, 0.4], f)]))
    d2 = m2.integrate(
        syn.local_graph(
            1,
            [
                _seg([0.0, 0, 0], [0.3, 0.4, 0.4], syn.jitter(f, 0.05, 2)),
                _seg([0.3, 0, 0], [0.8, 0.4, 0.4], f),
            ],
        )
    )
    assert [(x.absorbed, x.into) for x in d2.merges] == [("m:O1", "m:O0")]
    assert [o.id for o in m2.state().objects] == ["m:O0"]


def test_voxel_fit_keeps_a_look_alike_neighbour_apart_where_box_iou_merges_it() -> None:
    f = syn.unit(D, 1)
    # An L-shaped object's bounding box swallows a small neighbour sitting in its corner: high box IoU,
    # but the neighbour's cells lie two voxels away from the object's.
    import dataclasses

    upright = _seg([0.0, 0, 0], [0.1, 0.4, 0.6], f)
    base = _seg([0.0, 0, 0], [0.6, 0.4, 0.1], f)
    cells = np.unique(np.concatenate([upright.voxels, base.voxels]), axis=0)
    el = dataclasses.replace(
        _seg([0.0, 0, 0], [0.6, 0.4, 0.6], f),
        voxels=cells,
        points=((cells + 0.5) * VS).astype(np.float32),
    )
    cube = _seg([0.25, 0.1, 0.2], [0.55, 0.35, 0.55], syn.jitter(f, 0.02, 3))

    def run(geometry: str) -> list[str]:
        m = Mapper(_spec(), MappingConfig(refinement="none", stage1={"geometry": geometry}))
        m.integrate(syn.local_graph(0, [el]))
        return [s.object_id for s in m.integrate(syn.local_graph(1, [cube])).segments]

    assert run("box_iou") == ["m:O0"]
    assert run("fit") == ["m:O1"]


def test_near_overlap_grants_one_voxel_of_slack_and_measures_the_smaller_set() -> None:
    from service.mapping.objects import near_overlap

    sheet = geo.pack(_seg([0, 0, 0], [0.4, 0.4, 0.05], syn.unit(D, 1)).voxels)  # 8 x 8 x 1 cells
    above = geo.pack(_seg([0.1, 0.1, 0.05], [0.3, 0.3, 0.1], syn.unit(D, 1)).voxels)  # 4 x 4, one cell up
    two_up = geo.pack(_seg([0.1, 0.1, 0.1], [0.3, 0.3, 0.15], syn.unit(D, 1)).voxels)
    assert geo.overlap(sheet, 0, above, 0) == 0.0
    assert near_overlap(sheet, above, 256) == 1.0
    assert near_overlap(above, sheet, 256) == 1.0
    assert near_overlap(sheet, two_up, 256) == 0.0
    # Half of the smaller set within one voxel: 0.5, on the full set and on an even sample of it.
    half = geo.pack(_seg([0.35, 0.1, 0.05], [0.55, 0.3, 0.1], syn.unit(D, 1)).voxels)
    assert near_overlap(half, sheet, 256) == 0.5
    assert near_overlap(half, sheet, 8) == 0.5


def _sheet_and(second: object, min_near: float | None) -> tuple[Mapper, object]:
    """A sheet seen whole, then again beside a second segment of like features (which cannot take the sheet
    in stage 1: the whole view does)."""
    f = syn.unit(D, 1)
    m = Mapper(_spec(), MappingConfig(stage2={"min_near": min_near}))
    m.integrate(syn.local_graph(0, [_seg([0, 0, 0], [0.4, 0.4, 0.05], f)]))
    return m, m.integrate(syn.local_graph(1, [_seg([0, 0, 0], [0.4, 0.4, 0.05], f), second]))


def test_a_fragment_one_voxel_off_its_object_merges_by_the_near_share() -> None:
    # A patch of the sheet one voxel off it (depth noise): no cell shared, every cell within one voxel.
    patch = _seg([0.1, 0.1, 0.05], [0.3, 0.3, 0.1], syn.jitter(syn.unit(D, 1), 0.05, 2))
    m, d = _sheet_and(patch, 0.9)
    assert d.created == ("m:O1",)
    assert [(x.absorbed, x.into) for x in d.merges] == [("m:O1", "m:O0")]
    assert [(o.id, o.n_obs) for o in m.state().objects] == [("m:O0", 3)]
    m, d = _sheet_and(patch, None)
    assert d.merges == () and [o.id for o in m.state().objects] == ["m:O0", "m:O1"]


def test_an_object_standing_on_a_surface_is_not_merged_by_the_near_share() -> None:
    # A 3-cell cube on the sheet: only its bottom layer (9 of 27 cells) lies within one voxel of the sheet.
    cube = _seg([0.1, 0.1, 0.05], [0.25, 0.25, 0.2], syn.jitter(syn.unit(D, 1), 0.05, 2))
    m, d = _sheet_and(cube, 0.9)
    assert d.created == ("m:O1",) and d.merges == ()
    assert [o.id for o in m.state().objects] == ["m:O0", "m:O1"]
