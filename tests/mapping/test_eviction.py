"""Eviction (``service.mapping.eviction``): objects out of view leave memory, come back from the loader, and the
map is the one a mapper holding everything makes: same deltas frame by frame, same final state."""

from __future__ import annotations

import numpy as np
import pytest

from service.errors import InvalidInput
from service.mapping import geometry as geo
from service.mapping import synthetic as syn
from service.mapping.compare import delta_diffs, state_diffs
from service.mapping.config import EvictionConfig, MappingConfig, PruneConfig, Stage2Config
from service.mapping.eviction import Eviction, IdleBoxes, MemoryLoader, Summaries, resume_since
from service.mapping.index import cell_range
from service.mapping.mapper import Mapper
from service.mapping.objects import Obj, prepare
from service.mapping.predicates import build_predicate_model
from service.mapping.predicates.base import PredicateContext
from service.records import LocalGraph, MapSpec, MapState

VS = 0.05
D, E = 32, 16


def _spec() -> MapSpec:
    return MapSpec(map_id="m", encoder="test", semantic_dim=E, dense_dim=D, voxel_size=VS)


def _evicting(after: int, cache_mib: float = 0.0, **kw: object) -> MappingConfig:
    """Eviction after ``after`` frames; without a cache of evicted objects unless ``cache_mib`` (every read-back
    then goes through the loader)."""
    return MappingConfig(eviction=EvictionConfig(after_frames=after, cache_mib=cache_mib), **kw)  # type: ignore[arg-type]


class _Recording:
    """The rules model, recording what each frame's predicate context held (objects and live predicates)."""

    def __init__(self) -> None:
        self._model = build_predicate_model(MappingConfig().predicates)
        self.source = self._model.source
        self.contexts: list[tuple[int, tuple[str, ...], tuple[tuple[str, str, str], ...]]] = []

    def predict(self, ctx: PredicateContext):
        self.contexts.append(
            (
                ctx.frame_idx,
                tuple(o.id for o in ctx.objects),
                tuple(sorted((p.subject, p.predicate, p.object) for p in ctx.live)),
            )
        )
        return self._model.predict(ctx)


def _tour(seed: int, frames: int, dense: int = D, semantic: int = E) -> list[LocalGraph]:
    """A camera that walks through one room (x < 5 m), into the next (x > 5 m) and back, twice: every object
    of a room leaves the view for many frames and is seen again. Splits make stage 2 merge fragments, stacked
    boxes make predicates, and a tiny segment now and then is spurious."""
    scene = syn.SyntheticScene(dense_dim=dense, semantic_dim=semantic, voxel_size=VS, seed=seed, row=10)
    scene.add_objects(60)
    rng = np.random.default_rng(seed)
    corners = np.stack([b[0][:2] for b in scene.boxes])
    graphs = []
    for k in range(frames):
        phase = (k % 20) / 20.0  # 0 -> 1 -> 0 along x every 20 frames
        x = 9.0 * (2 * phase if phase < 0.5 else 2 - 2 * phase)
        centre = np.array([x, 2.0 + 1.5 * np.sin(k / 3.0)])
        near = np.argsort(np.linalg.norm(corners - centre, axis=1), kind="stable")[:8]
        g = scene.observe(k, sorted(near.tolist()), split_prob=0.3, rng=rng)
        segs = list(g.segments)
        if k % 4 == 1:  # a speck: seen once, tiny, retired after the grace period
            lo = np.array([x, centre[1], 0.6])
            segs.append(syn.box_segment(lo, lo + 0.1, syn.unit(dense, 1000 + k), syn.unit(semantic, k), VS))
        graphs.append(syn.local_graph(k, segs))
    return graphs


def _run_both(graphs: list[LocalGraph], cfg: MappingConfig) -> tuple[Mapper, Mapper, list[int], dict]:
    plain_model, ev_model = _Recording(), _Recording()
    plain = Mapper(
        _spec(), cfg.model_copy(update={"eviction": EvictionConfig()}), predicate_model=plain_model
    )
    store = MemoryLoader()
    evicting = Mapper(_spec(), cfg, predicate_model=ev_model, loader=store)
    in_memory = []
    counts = {"merges": 0, "predicates": 0, "retired": 0}
    for g in graphs:
        a = plain.integrate(g)
        b = evicting.integrate(g)
        assert delta_diffs(b, a) == [], f"frame {g.frame_idx}"
        store.apply(b)  # the worker commits a frame before it integrates the next
        in_memory.append(evicting.n_in_memory)
        assert evicting.n_objects == plain.n_objects
        counts["merges"] += len(a.merges)
        counts["predicates"] += len(a.predicates)
        counts["retired"] += sum(o.retired_frame is not None for o in a.objects) - len(a.merges)
    assert ev_model.contexts == plain_model.contexts
    assert state_diffs(evicting.state(), plain.state()) == []
    return plain, evicting, in_memory, counts


@pytest.mark.parametrize(
    ("seed", "after", "cache_mib"),
    [(3, 2, 0.0), (5, 4, 0.0), (11, 1, 0.0), (3, 2, 0.05), (11, 1, 0.05), (5, 4, 64.0)],
)
def test_a_tour_that_leaves_and_revisits_rooms_gives_the_same_map_with_eviction(
    seed: int, after: int, cache_mib: float
) -> None:
    """Without a cache of evicted objects, with one too small for them all (some come back from the cache, the
    others from the loader) and with one that holds them all."""
    graphs = _tour(seed, 60)
    plain, evicting, in_memory, counts = _run_both(graphs, _evicting(after, cache_mib))
    ev = evicting.eviction
    assert ev is not None
    # The sequence exercises what could differ: merges, predicates, the spurious rule, and objects that left
    # memory and came back.
    assert counts["merges"] > 0 and counts["predicates"] > 0 and counts["retired"] > 0
    assert ev.evictions > 20 and ev.read_back > 20
    assert min(in_memory[20:]) < plain.n_objects / 2
    if cache_mib == 0:
        assert ev.cache is None
        return
    assert ev.cache is not None and ev.cache.hits + ev.cache.misses == ev.read_back
    assert ev.cache.bytes <= ev.cache.budget
    if cache_mib < 1:
        assert ev.cache.hits > 10 and ev.cache.misses > 10
    else:
        assert ev.cache.misses == 0


def test_stage2_reads_back_an_evicted_neighbour_that_no_segment_box_reaches() -> None:
    """X is long; Y lies inside X's far end with a feature too different to merge. Both are evicted. A view of
    X's near end pulls X's feature towards Y's: stage 2 must now merge Y, which no segment's grid cells reach."""
    e1 = np.zeros(D, np.float32)
    e1[0] = 1.0
    e2 = np.zeros(D, np.float32)
    e2[1] = 1.0
    sem = syn.unit(E, 5)
    x = syn.box_segment([0, 0, 0], [2.0, 0.3, 0.3], e1, sem, VS)
    y = syn.box_segment([1.7, 0, 0], [1.95, 0.3, 0.3], e2, sem, VS)
    elsewhere = [syn.box_segment([20, 0, 0], [20.3, 0.3, 0.3], syn.unit(D, 9), sem, VS)]
    near_end = syn.box_segment([0, 0, 0], [0.3, 0.3, 0.3], geo.normalise(e1 + 2 * e2), sem, VS)
    graphs = [syn.local_graph(0, [x, y])] + [syn.local_graph(k, elsewhere) for k in range(1, 5)]
    graphs.append(syn.local_graph(5, [near_end]))
    # Y's grid cells (1 m) do not meet the segment's: stage 1 never looks at Y.
    ry, rs = cell_range(y.bbox_min, y.bbox_max, 1.0), cell_range(near_end.bbox_min, near_end.bbox_max, 1.0)
    assert ry[0] > rs[3]
    # X and Y are seen once: pruning (on by default) keeps such tentative objects in memory for its grace period,
    # so it is off here, where both must be evicted.
    plain, evicting, _, _ = _run_both(graphs, _evicting(2, prune=PruneConfig(enabled=False)))
    last = plain.state()
    assert [o.id for o in last.objects] == ["m:O0", "m:O2"]  # Y (O1) merged into X
    assert evicting.eviction is not None and evicting.eviction.read_back >= 2


def test_stage2_reaches_an_evicted_neighbour_through_a_candidate_in_memory() -> None:
    """As above, with X still in memory and only Y evicted (as when X was last read back for a predicate):
    X's blocks, as a stage-1 candidate of the segment, reach Y."""
    e1, e2 = np.eye(D, dtype=np.float32)[0], np.eye(D, dtype=np.float32)[1]
    sem = syn.unit(E, 5)
    first = syn.local_graph(
        0,
        [
            syn.box_segment([0, 0, 0], [2.0, 0.3, 0.3], e1, sem, VS),
            syn.box_segment([1.7, 0, 0], [1.95, 0.3, 0.3], e2, sem, VS),
        ],
    )
    near_end = syn.local_graph(
        1, [syn.box_segment([0, 0, 0], [0.3, 0.3, 0.3], geo.normalise(e1 + 2 * e2), sem, VS)]
    )
    plain, store = Mapper(_spec()), MemoryLoader()
    m = Mapper(_spec(), _evicting(5), loader=store)
    d0 = m.integrate(first)
    assert delta_diffs(d0, plain.integrate(first)) == []
    store.apply(d0)
    ev = m.eviction
    assert ev is not None
    y = m._objs[1]
    m._unindex(y)
    del m._objs[1]
    ev.put([y])
    assert ev.for_frame(prepare(near_end, _spec(), 256), m._grid, m._objs).tolist() == [1]
    want = plain.integrate(near_end)
    assert want.merges and delta_diffs(m.integrate(near_end), want) == []


@pytest.mark.parametrize("cache_mib", [0.0, 64.0])
def test_predicate_context_reads_back_the_evicted_end_of_a_live_predicate(cache_mib: float) -> None:
    """A long table and a cabinet close by its far end, both evicted; the table's near end is seen again beside
    a chair: the live predicate table-cabinet brings the cabinet into the predicate context, though neither a
    segment's grid cells nor the table's blocks reach it."""
    f, g, h = syn.unit(D, 1), syn.unit(D, 2), syn.unit(D, 3)
    sem = syn.unit(E, 4)
    table = syn.box_segment([0, 0, 0], [3.0, 1.0, 0.5], f, sem, VS)
    cabinet = syn.box_segment([3.08, 0, 0], [3.4, 0.4, 0.45], g, sem, VS)
    near_end = syn.box_segment([0, 0, 0], [0.5, 1.0, 0.5], f, sem, VS)
    chair = syn.box_segment([0, -0.45, 0], [0.4, -0.03, 0.45], h, sem, VS)
    elsewhere = [syn.box_segment([20, 0, 0], [20.3, 0.3, 0.3], syn.unit(D, 9), sem, VS)]
    graphs = [syn.local_graph(0, [table, cabinet]), syn.local_graph(1, [table, cabinet])]
    graphs += [syn.local_graph(k, elsewhere) for k in range(2, 6)]
    graphs.append(syn.local_graph(6, [near_end, chair]))
    _, evicting, _, counts = _run_both(graphs, _evicting(2, cache_mib))
    assert counts["predicates"] > 0
    ctx = evicting._model.contexts[-1]  # type: ignore[attr-defined]
    assert ctx[0] == 6 and ctx[1] == ("m:O0", "m:O1", "m:O3")  # the cabinet O1, read back for its predicate
    assert ctx[2] == (("m:O0", "CLOSE_BY", "m:O1"),)


def _resume_after(graphs: list, n: int) -> tuple[Mapper, list, MapState]:
    """A mapper holding everything run over all ``graphs`` (its deltas), and the state after the first ``n``."""
    plain = Mapper(_spec())
    deltas = [plain.integrate(g) for g in graphs]
    first = Mapper(_spec())
    for g in graphs[:n]:
        first.integrate(g)
    return plain, deltas, first.state()


def _continue_and_compare(
    resumed: Mapper, store: MemoryLoader, graphs: list, deltas: list, plain: Mapper
) -> None:
    """The resumed mapper gives the uninterrupted run's deltas frame by frame, and its final state."""
    for g, d in zip(graphs, deltas, strict=True):
        got = resumed.integrate(g)
        assert delta_diffs(got, d) == []
        store.apply(got)
    assert state_diffs(resumed.state(), plain.state()) == []


def test_resume_with_eviction_continues_the_same_map() -> None:
    graphs = _tour(7, 40)
    cfg = _evicting(3)
    plain, deltas, state = _resume_after(graphs, 25)
    store = MemoryLoader(state)
    resumed = Mapper(_spec(), cfg, state, loader=store)
    assert resumed.n_in_memory < resumed.n_objects == len(state.objects)
    _continue_and_compare(resumed, store, graphs[25:], deltas[25:], plain)


def _split(state: MapState, since: int) -> tuple[MapState, IdleBoxes]:
    """What ``MapStore.load_recent_state`` gives: the objects seen since ``since`` with their predicates, and
    the ids and boxes of the others."""
    recent = tuple(o for o in state.objects if o.last_frame >= since)
    keep = {o.id for o in recent}
    old = [o for o in state.objects if o.last_frame < since]
    preds = tuple(p for p in state.predicates if p.subject in keep or p.object in keep)
    idle = IdleBoxes(
        tuple(o.id for o in old),
        np.array([o.bbox_min for o in old], np.float32).reshape(-1, 3),
        np.array([o.bbox_max for o in old], np.float32).reshape(-1, 3),
    )
    return MapState(state.spec, state.last_frame, recent, preds, state.next_object_seq, up=state.up), idle


def test_resume_from_recent_objects_and_idle_boxes_continues_the_same_map() -> None:
    """A worker with eviction resumes without reading idle objects into memory, not even once."""
    graphs = _tour(7, 40)
    cfg = _evicting(3)
    plain, deltas, full = _resume_after(graphs, 25)
    since = resume_since(cfg, full.last_frame)
    assert since == 24 + 1 - 10  # the pruning rule's grace period (10) is longer than the eviction's 3 frames
    recent, idle = _split(full, since)
    assert 0 < len(recent.objects) < len(full.objects) and idle.ids
    store = MemoryLoader(full)
    resumed = Mapper(_spec(), cfg, recent, loader=store, idle=idle)
    assert resumed.n_objects == len(full.objects) and resumed.n_in_memory <= len(recent.objects)
    _continue_and_compare(resumed, store, graphs[25:], deltas[25:], plain)


def test_summaries_from_stored_boxes_equal_those_of_the_objects_in_memory() -> None:
    m = Mapper(_spec())
    for g in _tour(3, 20):
        m.integrate(g)
    objs = [o for o in m._objs.values() if o.keys.size]
    a = Eviction(3, MemoryLoader(), 1.0, m._block, VS)
    b = Eviction(3, MemoryLoader(), 1.0, m._block, VS)
    a.put(objs)
    b.put_boxes([o.seq for o in objs], np.stack([o.bmin for o in objs]), np.stack([o.bmax for o in objs]))
    assert np.array_equal(a.evicted.seqs, b.evicted.seqs) and np.array_equal(a.evicted.rows, b.evicted.rows)


def test_eviction_needs_a_loader_and_refuses_what_reads_the_whole_map() -> None:
    with pytest.raises(InvalidInput, match="region loader"):
        Mapper(_spec(), _evicting(5))
    with pytest.raises(InvalidInput, match="full"):
        Mapper(_spec(), _evicting(5, refinement="full"), loader=MemoryLoader())
    with pytest.raises(InvalidInput, match="auto"):
        Mapper(_spec(), _evicting(5, up="auto"), loader=MemoryLoader())
    with pytest.raises(ValueError, match="greater than or equal to 1"):
        EvictionConfig(after_frames=0)


def test_eviction_with_near_share_merging_gives_the_same_map() -> None:
    graphs = _tour(13, 40)
    _run_both(graphs, _evicting(2, stage2=Stage2Config(min_near=0.9)))


def _obj(seq: int, lo: np.ndarray, hi: np.ndarray, block: int) -> Obj:
    o = Obj(seq, f"m:O{seq}")
    cells = np.stack([lo, hi]).astype(np.int32)
    o.bmin, o.bmax = (lo * VS).astype(np.float32), ((hi + 1) * VS).astype(np.float32)
    o.blocks = geo.unique_sorted(geo.pack_raw(np.floor_divide(cells, block)))
    return o


def test_summaries_find_exactly_the_evicted_objects_whose_ranges_meet_a_query() -> None:
    rng = np.random.default_rng(0)
    block, cell = 4, 1.0
    s = Summaries()
    objs = {}
    for seq in rng.permutation(300).tolist():
        lo = rng.integers(-400, 400, 3)
        objs[seq] = _obj(seq, lo, lo + rng.integers(0, 60, 3), block)
    for part in (list(objs.values())[:200], list(objs.values())[200:]):
        blocks = np.array(
            [np.concatenate([geo.unpack(o.blocks).min(0), geo.unpack(o.blocks).max(0)]) for o in part]
        )
        s.add(
            np.array([o.seq for o in part]),
            np.stack([o.bmin for o in part]),
            np.stack([o.bmax for o in part]),
            blocks,
            cell,
        )
    gone = np.array(sorted(rng.choice(300, 100, replace=False).tolist()))
    s.remove(gone)
    alive = sorted(set(objs) - set(gone.tolist()))
    assert s.seqs.tolist() == alive and len(s) == 200 and (alive[0] in s) and (int(gone[0]) not in s)
    for _ in range(50):
        lo = rng.integers(-400, 400, 3)
        hi = lo + rng.integers(0, 40, 3)
        qb = np.concatenate([lo // block, hi // block])
        metres = np.concatenate([qb[:3] * block * VS, (qb[3:] + 1) * block * VS])[None]
        got = s.query(metres, qb[None], grid=False).tolist()
        want = []
        for seq in alive:
            b = geo.unpack(objs[seq].blocks)
            if np.all(b.min(0) <= qb[3:]) and np.all(b.max(0) >= qb[:3]):
                want.append(seq)
        assert got == want
        r = np.array(cell_range(lo * VS, hi * VS, cell))
        metres = np.concatenate([r[:3] * cell, (r[3:] + 1) * cell])[None]
        got = s.query(metres, r[None], grid=True).tolist()
        want = [
            q
            for q in alive
            if np.all(np.array(cell_range(objs[q].bmin, objs[q].bmax, cell))[:3] <= r[3:])
            and np.all(np.array(cell_range(objs[q].bmin, objs[q].bmax, cell))[3:] >= r[:3])
        ]
        assert got == want
