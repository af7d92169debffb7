"""Stage 2's cannot-link (``service.mapping.cannot_link``): objects observed as two segments of one frame stay two
objects; the observation runs that carry the constraint across frames, through a resume and eviction."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from service.mapping import cannot_link as cl
from service.mapping import geometry as geo
from service.mapping import synthetic as syn
from service.mapping.compare import delta_diffs, object_diffs, state_diffs
from service.mapping.config import EvictionConfig, MappingConfig, Stage2Config
from service.mapping.eviction import MemoryLoader
from service.mapping.mapper import Mapper
from service.mapping.objects import merge_groups
from service.records import MapSpec, Merge
from tests.mapping.test_eviction import _tour

VS = 0.05
D, E = 32, 16

OFF = MappingConfig(stage2=Stage2Config(cannot_link=False))
KEPT = MappingConfig(stage2=Stage2Config(cannot_link=True, cannot_link_runs=8))


def _spec() -> MapSpec:
    return MapSpec(map_id="m", encoder="test", semantic_dim=E, dense_dim=D, voxel_size=VS)


def test_runs_go_on_through_consecutive_integrated_frames_and_keep_the_most_recent() -> None:
    r = cl.observe(None, 3, None, keep=2)
    assert r == ((3, 3),)
    r = cl.observe(r, 5, previous=3, keep=2)  # frame 4 was never integrated: 3 and 5 are consecutive
    assert r == ((3, 5),)
    assert cl.observe(r, 5, previous=3, keep=2) == ((3, 5),)  # the same frame twice counts once
    r = cl.observe(r, 9, previous=7, keep=2)  # not observed in frame 7: a new run
    assert r == ((3, 5), (9, 9))
    assert cl.observe(r, 12, previous=10, keep=2) == ((9, 9), (12, 12))


def test_union_joins_overlapping_and_adjacent_runs() -> None:
    assert cl.union(((0, 2), (8, 9)), ((3, 4), (6, 6)), keep=None) == ((0, 4), (6, 6), (8, 9))
    assert cl.union(((0, 2), (8, 9)), ((3, 4), (6, 6)), keep=2) == ((6, 6), (8, 9))
    assert cl.union(None, ((1, 1),)) == ((1, 1),)
    assert cl.union(None, None) == ()


@pytest.mark.parametrize(
    ("a", "b", "met"),
    [
        (((0, 5),), ((5, 9),), True),
        (((0, 4),), ((5, 9),), False),
        (((0, 1), (4, 4), (9, 12)), ((2, 3), (5, 8), (12, 20)), True),
        (((0, 1), (4, 4), (9, 11)), ((2, 3), (5, 8), (12, 20)), False),
        (None, ((0, 9),), False),
        ((), ((0, 9),), False),
    ],
)
def test_two_objects_meet_when_two_of_their_runs_share_a_frame(a, b, met) -> None:
    assert cl.meet(a, b) is met
    assert cl.meet(b, a) is met


def test_merge_groups_never_joins_two_groups_observed_together_even_through_a_chain() -> None:
    # 0 and 2 were observed together; 1 overlaps both (strongest with 0): it joins 0, and 2 stays apart.
    runs = {0: ((4, 4),), 1: ((1, 1),), 2: ((4, 4),)}
    edges = [(0, 1, 0.9), (1, 2, 0.8), (0, 2, 0.7)]
    assert merge_groups(edges, lambda s: 1, None, runs.get) == {0: [0, 1], 2: [2]}
    assert merge_groups(edges, lambda s: 1, None) == {0: [0, 1, 2]}
    # The group's runs are its members' together: 1 and 3 never met, but 3 met 0 and 1 joined 0 first.
    runs[3] = ((4, 4),)
    runs[2] = ((7, 7),)
    assert merge_groups([(0, 1, 0.9), (1, 3, 0.8)], lambda s: 1, None, runs.get) == {0: [0, 1], 3: [3]}


def _seg(bmin, bmax, dense):
    return syn.box_segment(bmin, bmax, dense, syn.unit(E, 99), VS)


TABLE = ([0.0, 0.0, 0.0], [1.0, 1.0, 0.15])
"""A table top 15 cm thick (noise thickens a surface over several voxels)."""
TOY = ([0.4, 0.4, 0.05], [0.55, 0.55, 0.2])
"""A toy on it, 2 of its 3 layers of cells inside the table's: overlap 2/3, above stage 2's 0.55."""


def _table_and_toy(cfg: MappingConfig, toy_again: bool):
    f = syn.unit(D, 1)
    m = Mapper(_spec(), cfg)
    toy, table = _seg(*TOY, syn.jitter(f, 0.3, 2)), _seg(*TABLE, f)
    assert geo.overlap(geo.pack(toy.voxels), 0, geo.pack(table.voxels), 0) == pytest.approx(2 / 3)
    d0 = m.integrate(syn.local_graph(0, [table, toy]))
    frame1 = [_seg(*TABLE, syn.jitter(f, 0.05, 3))] + (
        [_seg(*TOY, syn.jitter(f, 0.3, 4))] if toy_again else []
    )
    d1 = m.integrate(syn.local_graph(1, frame1))
    return m, d0, d1


def test_a_toy_inside_its_tables_cells_is_merged_into_it_without_the_constraint() -> None:
    m, d0, d1 = _table_and_toy(OFF, toy_again=True)
    assert d0.created == ("m:O0", "m:O1") and d0.merges == (Merge(absorbed="m:O1", into="m:O0"),)
    # Frame 1: the toy's segment finds only the table (the toy object is gone), and the table is taken by the
    # table's segment: a new toy object, merged again.
    assert d1.created == ("m:O2",) and d1.merges == (Merge(absorbed="m:O2", into="m:O0"),)
    assert [(o.id, o.n_obs, o.observed) for o in m.state().objects] == [("m:O0", 4, None)]


def test_a_toy_seen_beside_its_table_in_each_frame_stays_apart_with_the_constraint() -> None:
    m, d0, d1 = _table_and_toy(KEPT, toy_again=True)
    assert d0.created == ("m:O0", "m:O1") and d0.merges == ()
    assert d1.created == () and d1.merges == ()
    assert [s.object_id for s in d1.segments] == ["m:O0", "m:O1"]
    assert [(o.id, o.n_obs, o.observed) for o in m.state().objects] == [
        ("m:O0", 2, ((0, 1),)),
        ("m:O1", 2, ((0, 1),)),
    ]


def test_a_table_seen_without_its_toy_does_not_absorb_it_once_they_were_seen_together() -> None:
    m, _, d1 = _table_and_toy(OFF, toy_again=False)
    assert d1.merges == ()  # already merged in frame 0
    assert [o.id for o in m.state().objects] == ["m:O0"]
    # The toy is not observed in frame 1, but the two were observed together in frame 0: they stay apart.
    m, _, d1 = _table_and_toy(KEPT, toy_again=False)
    assert d1.merges == ()
    assert [(o.id, o.observed) for o in m.state().objects] == [("m:O0", ((0, 1),)), ("m:O1", ((0, 0),))]


def test_kept_runs_give_the_same_map_after_a_resume_and_with_eviction() -> None:
    # The tour splits objects into two segments of a frame now and then: the runs keep such fragments apart
    # (its 40 frames merge nothing with the constraint, 61 times without).
    graphs = _tour(7, 40)
    plain = Mapper(_spec(), KEPT)
    deltas = [plain.integrate(g) for g in graphs]
    assert sum(len(d.merges) for d in deltas) == 0
    off = Mapper(_spec(), OFF)
    assert sum(len(off.integrate(g).merges) for g in graphs) == 61
    first = Mapper(_spec(), KEPT)
    for g in graphs[:25]:
        first.integrate(g)
    state = first.state()
    assert all(o.observed for o in state.objects)
    # What carries the constraint over a resume is the stored runs: a state without them (a map stored before
    # they were kept) merges fragments again.
    old = replace(state, objects=tuple(replace(o, observed=None) for o in state.objects))
    forgot = Mapper(_spec(), KEPT, old)
    assert [len(forgot.integrate(g).merges) for g in graphs[25:28]] == [2, 0, 1]
    cfg = KEPT.model_copy(update={"eviction": EvictionConfig(after_frames=3)})
    store = MemoryLoader(state)
    resumed = Mapper(_spec(), cfg, state, loader=store)
    assert resumed.n_in_memory < resumed.n_objects
    for g, d in zip(graphs[25:], deltas[25:], strict=True):
        got = resumed.integrate(g)
        assert delta_diffs(got, d) == []
        store.apply(got)
    assert resumed.eviction is not None and resumed.eviction.read_back > 0
    assert state_diffs(resumed.state(), plain.state()) == []


def test_the_comparison_sees_the_runs() -> None:
    m, _, _ = _table_and_toy(KEPT, toy_again=True)
    a = m.state().objects[0]
    b = type(a)(**{**a.__dict__, "observed": ((0, 0),)})
    assert object_diffs(a, b) == ["m:O0.observed: ((0, 1),) != ((0, 0),)"]
    assert np.array_equal(a.voxels, b.voxels)
