"""Pruning of tentative objects (``PruneConfig``): objects seen too few times or too small leave the live map once
their grace period has passed, retired with their reason and their predicates; history keeps them; resume and
eviction give the same map."""

from __future__ import annotations

import numpy as np
import pytest

from service.mapping import synthetic as syn
from service.mapping.compare import delta_diffs, state_diffs
from service.mapping.config import EvictionConfig, MappingConfig, PruneConfig, SpuriousConfig
from service.mapping.eviction import IdleBoxes, MemoryLoader, resume_since
from service.mapping.mapper import Mapper
from service.records import FrameDelta, LocalGraph, MapSpec, MapState

VS = 0.05
D, E = 32, 16
TABLE = ([0.0, 0.0, 0.0], [1.0, 0.6, 0.4])
CUP = ([0.4, 0.2, 0.4], [0.6, 0.4, 0.6])  # 4 x 4 x 4 = 64 cells, standing on the table: not spurious (>= 40)
FAR = ([3.0, 3.0, 0.0], [3.2, 3.2, 0.2])  # 64 cells, alone


def _spec() -> MapSpec:
    return MapSpec(map_id="m", encoder="test", semantic_dim=E, dense_dim=D, voxel_size=VS)


def _prune(**kw: object) -> MappingConfig:
    return MappingConfig(prune=PruneConfig(enabled=True, **kw))  # type: ignore[arg-type]


def _seg(box: tuple[list[float], list[float]], seed: int, k: int = 0):
    """A view of ``box`` with the features of object ``seed`` (slightly jittered per frame ``k``)."""
    return syn.box_segment(
        box[0], box[1], syn.jitter(syn.unit(D, seed), 0.02, 100 * seed + k), syn.unit(E, seed), VS
    )


def _run(
    cfg: MappingConfig, frames: list[list[tuple[tuple[list[float], list[float]], int]]]
) -> tuple[Mapper, list[FrameDelta]]:
    m = Mapper(_spec(), cfg)
    return m, [
        m.integrate(syn.local_graph(k, [_seg(b, s, k) for b, s in segs])) for k, segs in enumerate(frames)
    ]


def _retired(d: FrameDelta) -> list[tuple[str, int | None, str | None, int]]:
    return [
        (o.id, o.retired_frame, o.retired_reason, o.n_obs) for o in d.objects if o.retired_frame is not None
    ]


def test_a_one_frame_fragment_is_pruned_after_the_grace_period() -> None:
    frames = [[(TABLE, 1), (FAR, 2)]] + [[(TABLE, 1)]] * 4
    m, deltas = _run(_prune(min_observations=2, grace_frames=3), frames)
    assert deltas[0].created == ("m:O0", "m:O1")
    # Frames 1 and 2: the fragment may still be seen again.
    assert _retired(deltas[1]) == [] and _retired(deltas[2]) == []
    # Frame 3 = its last observation (0) + 3: pruned, without a merge.
    assert _retired(deltas[3]) == [("m:O1", 3, "pruned", 1)]
    assert deltas[3].merges == ()
    assert [o.id for o in m.state().objects] == ["m:O0"] and m.n_objects == 1
    assert _retired(deltas[4]) == []
    # Off, by the spurious rule alone (64 cells are not tiny), it stays; by default (10 frames) it would be
    # pruned in frame 10.
    off, _ = _run(MappingConfig(prune=PruneConfig(enabled=False)), frames)
    assert [o.id for o in off.state().objects] == ["m:O0", "m:O1"]


def test_an_object_seen_in_enough_frames_is_kept() -> None:
    # Seen in frames 0 and 2 (again within the grace period): two observations, never tentative again.
    frames = [[(TABLE, 1), (FAR, 2)], [(TABLE, 1)], [(TABLE, 1), (FAR, 2)]] + [[(TABLE, 1)]] * 8
    m, deltas = _run(_prune(min_observations=2, grace_frames=3), frames)
    assert all(_retired(d) == [] for d in deltas)
    assert [(o.id, o.n_obs) for o in m.state().objects] == [("m:O0", 11), ("m:O1", 2)]
    # With three observations required, two are not enough: pruned 3 frames after the last one (frame 2).
    _, deltas3 = _run(_prune(min_observations=3, grace_frames=3), frames)
    assert [k for k, d in enumerate(deltas3) if _retired(d)] == [5]
    assert _retired(deltas3[5]) == [("m:O1", 5, "pruned", 2)]


def test_an_object_with_few_cells_is_pruned_once_out_of_view_whatever_its_observations() -> None:
    frames = [[(TABLE, 1), (FAR, 2)]] * 4 + [[(TABLE, 1)]] * 4
    m, deltas = _run(_prune(min_observations=1, min_cells=100, grace_frames=2), frames)
    # Seen in every frame up to 3 it stays; last seen in frame 3, it is pruned in frame 5 with its 4 observations.
    assert [k for k, d in enumerate(deltas) if _retired(d)] == [5]
    assert _retired(deltas[5]) == [("m:O1", 5, "pruned", 4)]
    assert [o.id for o in m.state().objects] == ["m:O0"]  # the table's 12 x 20 x 8 cells are enough


def test_the_spurious_rule_is_asked_first_and_keeps_its_reason() -> None:
    speck = ([3.0, 3.0, 0.0], [3.1, 3.1, 0.1])  # 8 cells, seen once: spurious and tentative
    frames = [[(TABLE, 1), (speck, 2)]] + [[(TABLE, 1)]] * 5
    cfg = MappingConfig(
        spurious=SpuriousConfig(grace_frames=5), prune=PruneConfig(enabled=True, grace_frames=2)
    )
    _, deltas = _run(cfg, frames)
    # The pruning rule's shorter grace period decides first.
    assert _retired(deltas[2]) == [("m:O1", 2, "pruned", 1)]
    _, deltas = _run(cfg.model_copy(update={"prune": PruneConfig(enabled=True, grace_frames=5)}), frames)
    assert _retired(deltas[5]) == [("m:O1", 5, "spurious", 1)]


def test_a_pruned_object_retires_its_live_predicates_and_history_keeps_it() -> None:
    frames = [[(TABLE, 1), (CUP, 2)]] + [[(TABLE, 1)]] * 3
    m, deltas = _run(_prune(min_observations=2, grace_frames=3), frames)
    d0, d3 = deltas[0], deltas[3]
    on = ("m:O1", "STANDING_ON", "m:O0")
    assert on in {(p.subject, p.predicate, p.object) for p in d0.predicates}
    assert _retired(d3) == [("m:O1", 3, "pruned", 1)]
    assert d3.predicates_removed == (on,)
    assert m.state().predicates == ()
    # The frame-0 segment stays assigned to the pruned object, and its retired state is the one frame 0 wrote.
    assert [s.object_id for s in d0.segments] == ["m:O0", "m:O1"]
    cup0 = next(o for o in d0.objects if o.id == "m:O1")
    cup3 = next(o for o in d3.objects if o.id == "m:O1")
    assert (cup3.first_frame, cup3.last_frame) == (0, 0)
    assert np.array_equal(np.unique(cup3.voxels, axis=0), np.unique(cup0.voxels, axis=0))
    assert np.array_equal(cup3.semantic, cup0.semantic)
    # Before frame 3 the predicate was live: the map as of frames 0-2 holds the cup on the table.
    assert all(d.predicates_removed == () for d in deltas[:3])


def _tour(seed: int, frames: int) -> list[LocalGraph]:
    """A camera walking back and forth over a row of 60 boxes (every object leaves the view and comes back),
    with splits for stage 2 and, every third frame, a fragment of 64 cells or more seen once (pruned, not
    spurious) and every fourth a speck of 8 cells (spurious). Small boxes on top of others (under 30 cells)
    are pruned whenever they are out of view for the grace period."""
    scene = syn.SyntheticScene(dense_dim=D, semantic_dim=E, voxel_size=VS, seed=seed, row=10)
    scene.add_objects(60)
    rng = np.random.default_rng(seed)
    corners = np.stack([b[0][:2] for b in scene.boxes])
    graphs = []
    for k in range(frames):
        phase = (k % 20) / 20.0
        x = 9.0 * (2 * phase if phase < 0.5 else 2 - 2 * phase)
        centre = np.array([x, 2.0 + 1.5 * np.sin(k / 3.0)])
        near = np.argsort(np.linalg.norm(corners - centre, axis=1), kind="stable")[:8]
        segs = list(scene.observe(k, sorted(near.tolist()), split_prob=0.3, rng=rng).segments)
        lo = np.array([x, centre[1], 0.8])
        if k % 3 == 0:
            side = 0.2 if k % 2 else 0.25
            segs.append(syn.box_segment(lo, lo + side, syn.unit(D, 2000 + k), syn.unit(E, k), VS))
        if k % 4 == 1:
            segs.append(syn.box_segment(lo + 0.5, lo + 0.6, syn.unit(D, 1000 + k), syn.unit(E, k), VS))
        graphs.append(syn.local_graph(k, segs))
    return graphs


PRUNING = PruneConfig(enabled=True, min_observations=2, min_cells=30, grace_frames=7)


def _reasons(deltas: list[FrameDelta]) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in deltas:
        for o in d.objects:
            if o.retired_reason is not None:
                out[o.retired_reason] = out.get(o.retired_reason, 0) + 1
    return out


@pytest.mark.parametrize("k", [0, 6, 17])
def test_a_resumed_mapper_prunes_what_an_uninterrupted_one_does(k: int) -> None:
    graphs = _tour(3, 30)
    cfg = MappingConfig(prune=PRUNING)
    straight = Mapper(_spec(), cfg)
    deltas = [straight.integrate(g) for g in graphs]
    reasons = _reasons(deltas)
    assert reasons.get("pruned", 0) >= 5 and reasons.get("spurious", 0) >= 3 and reasons.get("merged", 0) > 0
    first = Mapper(_spec(), cfg)
    for g in graphs[: k + 1]:
        first.integrate(g)
    resumed = Mapper(_spec(), cfg, first.state())
    for g, d in zip(graphs[k + 1 :], deltas[k + 1 :], strict=True):
        assert delta_diffs(resumed.integrate(g), d) == [], f"frame {g.frame_idx}"
    assert state_diffs(resumed.state(), straight.state()) == []


@pytest.mark.parametrize("after", [1, 3])
def test_pruning_gives_the_same_map_with_eviction_and_after_a_resume_with_eviction(after: int) -> None:
    graphs = _tour(5, 50)
    plain_cfg = MappingConfig(prune=PRUNING)
    cfg = plain_cfg.model_copy(update={"eviction": EvictionConfig(after_frames=after)})
    plain = Mapper(_spec(), plain_cfg)
    store = MemoryLoader()
    evicting = Mapper(_spec(), cfg, loader=store)
    deltas = []
    for g in graphs:
        a, b = plain.integrate(g), evicting.integrate(g)
        assert delta_diffs(b, a) == [], f"frame {g.frame_idx}"
        store.apply(b)
        deltas.append(a)
    assert _reasons(deltas).get("pruned", 0) >= 5
    assert evicting.eviction is not None and evicting.eviction.evictions > 20
    assert state_diffs(evicting.state(), plain.state()) == []
    # A resume with eviction reads the objects of the pruning rule's grace period (7 frames, longer than the
    # spurious rule's 5 and the eviction's), so it decides their fate as the uninterrupted mapper does.
    first = Mapper(_spec(), plain_cfg)
    for g in graphs[:30]:
        first.integrate(g)
    full = first.state()
    since = resume_since(cfg, full.last_frame)
    assert since == 29 + 1 - 7
    old = [o for o in full.objects if o.last_frame < since]
    recent = [o for o in full.objects if o.last_frame >= since]
    keep = {o.id for o in recent}
    idle = IdleBoxes(
        tuple(o.id for o in old),
        np.array([o.bbox_min for o in old], np.float32).reshape(-1, 3),
        np.array([o.bbox_max for o in old], np.float32).reshape(-1, 3),
    )
    state = MapState(
        full.spec,
        full.last_frame,
        tuple(recent),
        tuple(p for p in full.predicates if p.subject in keep or p.object in keep),
        full.next_object_seq,
        up=full.up,
    )
    loader = MemoryLoader(full)
    resumed = Mapper(_spec(), cfg, state, loader=loader, idle=idle)
    for g, d in zip(graphs[30:], deltas[30:], strict=True):
        got = resumed.integrate(g)
        assert delta_diffs(got, d) == [], f"frame {g.frame_idx}"
        loader.apply(got)
    assert state_diffs(resumed.state(), plain.state()) == []
