"""History reads on a hand-built five-frame map with a merge: as-of snapshots, change sets, lineage, rehydration.

Frames 0, 1, 2, 4, 6 (index 3 and 5 skipped, as a strided source does):

- F0: S0 -> O0, S1 -> O1 (both created)
- F1: S0 -> O0, S1 -> O2 (created); predicate O2 STANDING_ON O1
- F2: S0 -> O1, S1 -> O2; predicate O0 CLOSE_BY O1
- F4: S0 -> O2, S1 -> O0; O2 merged into O1 (its STANDING_ON is retired with it)
- F6: S0 -> O1, S1 -> O3 (created); CLOSE_BY retired; predicate O3 LYING_ON O1
"""

from __future__ import annotations

import numpy as np
import pytest

from service.bench.synthetic_map import frame_info
from service.errors import InvalidInput, NotFound
from service.records import DESCRIPTOR_DIM, FrameDelta, Merge, ObjectState, Predicate, SegmentRecord
from service.store.models import MergeEvent, Observation, SegmentRef

E = 384
D = 16
RNG = np.random.default_rng(3)
# One fixed embedding per object: the as-of embedding of an object with several segments is then known exactly.
EMB = {k: (v / np.linalg.norm(v)).astype(np.float32) for k, v in enumerate(RNG.standard_normal((4, E)))}


def _cells(k: int, frame: int) -> np.ndarray:
    """Distinct cells per (object, frame), so a union over segments is checkable."""
    return np.array([[k, frame, 0], [k, frame, 1]], dtype=np.int32)


def _seg(mid: str, frame: int, j: int, k: int, *, emb_of: int | None = None) -> SegmentRecord:
    c = np.array([k, frame, 0.5], dtype=np.float32)
    return SegmentRecord(
        id=f"{mid}:F{frame}:S{j}",
        object_id=f"{mid}:O{k}",
        centroid=c,
        bbox_min=c - 0.25,
        bbox_max=c + 0.25,
        descriptor=np.zeros(DESCRIPTOR_DIM, np.float32),
        n_points=100 * (frame + 1),
        view_score=0.5,
        pixel_box=(0, 0, 10, 10),
        dense=np.ones(D, np.float32) / 4,
        semantic=EMB[k if emb_of is None else emb_of],
        voxels=_cells(k, frame),
    )


def _obj(mid: str, k: int, first: int, last: int, n_obs: int, retired: int | None = None) -> ObjectState:
    rng = np.random.default_rng(100 * k + last)
    return ObjectState(
        id=f"{mid}:O{k}",
        first_frame=first,
        last_frame=last,
        n_obs=n_obs,
        weight=0.5 * n_obs,
        centroid=rng.standard_normal(3).astype(np.float32),
        bbox_min=rng.standard_normal(3).astype(np.float32),
        bbox_max=rng.standard_normal(3).astype(np.float32),
        descriptor=rng.standard_normal(DESCRIPTOR_DIM).astype(np.float32),
        dense=rng.standard_normal(D).astype(np.float32),
        semantic=EMB[k],
        voxels=rng.integers(-1000, 1000, (7, 3)).astype(np.int32),
        retired_frame=retired,
    )


def five_frames(mid: str) -> list[FrameDelta]:
    o = lambda *a, **kw: _obj(mid, *a, **kw)  # noqa: E731
    p = lambda s, t, b, sc=0.9: Predicate(f"{mid}:O{s}", t, f"{mid}:O{b}", sc)  # noqa: E731
    return [
        FrameDelta(frame_info(0), (_seg(mid, 0, 0, 0), _seg(mid, 0, 1, 1)), (f"{mid}:O0", f"{mid}:O1"),
                   (o(0, 0, 0, 1), o(1, 0, 0, 1))),
        FrameDelta(frame_info(1), (_seg(mid, 1, 0, 0), _seg(mid, 1, 1, 2)), (f"{mid}:O2",),
                   (o(0, 0, 1, 2), o(2, 1, 1, 1)), predicates=(p(2, "STANDING_ON", 1),)),
        FrameDelta(frame_info(2), (_seg(mid, 2, 0, 1), _seg(mid, 2, 1, 2)), (),
                   (o(1, 0, 2, 2), o(2, 1, 2, 2)), predicates=(p(0, "CLOSE_BY", 1, 0.6),)),
        # S0 of frame 4 was associated with O2, which the refinement then merges into O1.
        FrameDelta(frame_info(4), (_seg(mid, 4, 0, 2), _seg(mid, 4, 1, 0)), (),
                   (o(2, 1, 4, 3, retired=4), o(1, 0, 4, 5), o(0, 0, 4, 3)), merges=(Merge(f"{mid}:O2", f"{mid}:O1"),)),
        FrameDelta(frame_info(6), (_seg(mid, 6, 0, 1), _seg(mid, 6, 1, 3)), (f"{mid}:O3",),
                   (o(1, 0, 6, 6), o(3, 6, 6, 1)), predicates=(p(3, "LYING_ON", 1, 0.7),),
                   predicates_removed=((f"{mid}:O0", "CLOSE_BY", f"{mid}:O1"),)),
    ]  # fmt: skip


# object k as of n: the (frame, object-the-segment-was-assigned-to) of every segment aggregated into it
EXPECTED = {
    0: {0: [(0, 0)], 1: [(0, 1)]},
    1: {0: [(0, 0), (1, 0)], 1: [(0, 1)], 2: [(1, 2)]},
    2: {0: [(0, 0), (1, 0)], 1: [(0, 1), (2, 1)], 2: [(1, 2), (2, 2)]},
    4: {0: [(0, 0), (1, 0), (4, 0)], 1: [(0, 1), (2, 1), (1, 2), (2, 2), (4, 2)]},
    6: {0: [(0, 0), (1, 0), (4, 0)], 1: [(0, 1), (2, 1), (1, 2), (2, 2), (4, 2), (6, 1)], 3: [(6, 3)]},
}
EXPECTED[3] = EXPECTED[2]  # frame 3 was skipped: the map as of 3 is the map as of 2
EXPECTED[5] = EXPECTED[4]


@pytest.fixture
def history(store, spec):
    deltas = five_frames(spec.map_id)
    for d in deltas:
        assert store.commit_frame(spec.map_id, d).applied
    return spec.map_id, deltas


@pytest.mark.parametrize("n", sorted(EXPECTED))
def test_objects_as_of_each_frame(reader, history, n: int) -> None:
    mid, _ = history
    snaps = reader.objects_as_of(mid, n)
    expected = EXPECTED[n]
    assert [s.id for s in snaps] == [f"{mid}:O{k}" for k in sorted(expected)]
    for s in snaps:
        k = int(s.id.rsplit("O", 1)[1])
        segs = expected[k]
        frames = [f for f, _ in segs]
        assert s.n_obs == len(segs)
        assert s.last_frame == max(frames)
        assert s.first_frame == min(f for f, kk in segs if kk == k)
        cells = np.unique(np.concatenate([_cells(kk, f) for f, kk in segs]), axis=0)
        np.testing.assert_array_equal(s.voxels, cells)
        assert s.voxels.dtype == np.int32
        w = np.array([100.0 * (f + 1) for f in frames])
        cents = np.array([[kk, f, 0.5] for f, kk in segs])
        np.testing.assert_allclose(s.centroid, (cents * w[:, None]).sum(0) / w.sum(), rtol=1e-6)
        np.testing.assert_allclose(s.bbox_min, cents.min(0) - 0.25, rtol=1e-6)
        np.testing.assert_allclose(s.bbox_max, cents.max(0) + 0.25, rtol=1e-6)
        emb = sum(EMB[kk].astype(np.float64) for _, kk in segs)
        np.testing.assert_allclose(s.embedding, emb / np.linalg.norm(emb), atol=2e-3)  # float16 history
        assert s.absorbed == ((f"{mid}:O2",) if k == 1 and n >= 4 else ())


def test_objects_now_is_the_stored_state_of_alive_objects(reader, history) -> None:
    mid, deltas = history
    now = reader.objects_as_of(mid)
    assert [s.id for s in now] == [f"{mid}:O0", f"{mid}:O1", f"{mid}:O3"]
    o1 = next(o for o in deltas[4].objects if o.id == f"{mid}:O1")
    s1 = now[1]
    assert (s1.first_frame, s1.last_frame, s1.n_obs, s1.absorbed) == (0, 6, 6, (f"{mid}:O2",))
    np.testing.assert_array_equal(s1.embedding, o1.semantic)
    np.testing.assert_array_equal(s1.voxels, np.unique(o1.voxels, axis=0))


def test_frame_changes(reader, history) -> None:
    mid, _ = history
    o = lambda k: f"{mid}:O{k}"  # noqa: E731
    c4 = reader.frame_changes(mid, 4)
    assert c4.frame_idx == 4
    assert c4.created == ()
    assert c4.updated == (o(2), o(1), o(0))
    assert c4.merged == (Merge(o(2), o(1)),)
    assert c4.predicates_added == ()
    assert c4.predicates_retired == ((o(2), "STANDING_ON", o(1)),)
    assert c4.segments == (SegmentRef(f"{mid}:F4:S0", 4, o(2)), SegmentRef(f"{mid}:F4:S1", 4, o(0)))
    c6 = reader.frame_changes(mid, 6)
    assert (c6.created, c6.updated, c6.merged) == ((o(3),), (o(1),), ())
    assert c6.predicates_added == (Predicate(o(3), "LYING_ON", o(1), 0.7, "rules"),)
    assert c6.predicates_retired == ((o(0), "CLOSE_BY", o(1)),)
    c1 = reader.frame_changes(mid, 1)
    assert c1.created == (o(2),) and c1.updated == (o(0),)
    assert c1.predicates_added == (Predicate(o(2), "STANDING_ON", o(1), 0.9, "rules"),)
    with pytest.raises(NotFound, match="no committed frame 3"):
        reader.frame_changes(mid, 3)


def test_lineage(reader, history) -> None:
    mid, _ = history
    o = lambda k: f"{mid}:O{k}"  # noqa: E731
    s = lambda f, j: f"{mid}:F{f}:S{j}"  # noqa: E731
    l1 = reader.lineage(o(1))
    assert (l1.map_id, l1.first_frame, l1.retired_frame, l1.merged_into) == (mid, 0, None, None)
    assert l1.observations == (
        Observation(0, s(0, 1), o(1)),
        Observation(1, s(1, 1), o(2)),
        Observation(2, s(2, 0), o(1)),
        Observation(2, s(2, 1), o(2)),
        Observation(4, s(4, 0), o(2)),
        Observation(6, s(6, 0), o(1)),
    )
    assert l1.absorbed == (MergeEvent(o(2), o(1), 4),)
    l2 = reader.lineage(o(2))
    assert (l2.first_frame, l2.retired_frame) == (1, 4)
    assert l2.merged_into == MergeEvent(o(2), o(1), 4)
    assert [ob.segment_id for ob in l2.observations] == [s(1, 1), s(2, 1), s(4, 0)]
    assert l2.absorbed == ()
    with pytest.raises(NotFound):
        reader.lineage(f"{mid}:O99")


def test_load_state_round_trips_bit_exactly(store, history) -> None:
    mid, deltas = history
    state = store.load_state(mid)
    assert state.spec == store.get_map(mid)
    assert (state.last_frame, state.next_object_seq) == (6, 4)
    latest: dict[str, ObjectState] = {}
    for d in deltas:
        latest.update({ob.id: ob for ob in d.objects})
    alive = [latest[f"{mid}:O{k}"] for k in (0, 1, 3)]
    assert [ob.id for ob in state.objects] == [ob.id for ob in alive]
    for got, want in zip(state.objects, alive, strict=True):
        assert (got.first_frame, got.last_frame, got.n_obs, got.weight, got.retired_frame) == (
            want.first_frame, want.last_frame, want.n_obs, want.weight, None,
        )  # fmt: skip
        for name in ("centroid", "bbox_min", "bbox_max", "descriptor", "dense", "semantic", "voxels"):
            a, b = getattr(got, name), getattr(want, name)
            assert a.dtype == b.dtype and a.shape == b.shape, name
            assert a.tobytes() == b.tobytes(), name  # bit-exact, not merely close
    assert state.predicates == (Predicate(f"{mid}:O3", "LYING_ON", f"{mid}:O1", 0.7, "rules"),)


def test_frame_changes_list_an_object_created_and_absorbed_in_the_same_frame(store, reader, spec) -> None:
    mid = spec.map_id
    o = lambda *a, **kw: _obj(mid, *a, **kw)  # noqa: E731
    deltas = [
        FrameDelta(frame_info(0), (_seg(mid, 0, 0, 0),), (f"{mid}:O0",), (o(0, 0, 0, 1),)),
        # O1 is created by S1 of frame 1 and merged into O0 by the refinement of that same frame.
        FrameDelta(frame_info(1), (_seg(mid, 1, 0, 0), _seg(mid, 1, 1, 1)), (f"{mid}:O1",),
                   (o(1, 1, 1, 1, retired=1), o(0, 0, 1, 3)), merges=(Merge(f"{mid}:O1", f"{mid}:O0"),)),
    ]  # fmt: skip
    for d in deltas:
        assert store.commit_frame(mid, d).applied
    c1 = reader.frame_changes(mid, 1)
    assert c1.created == (f"{mid}:O1",)
    assert c1.merged == (Merge(f"{mid}:O1", f"{mid}:O0"),)


def test_as_of_past_the_last_frame_is_refused(reader, history) -> None:
    mid, _ = history
    with pytest.raises(InvalidInput, match=r"as_of 7 is past the last committed frame of map .* \(6\)"):
        reader.objects_as_of(mid, 7)
    assert [s.id for s in reader.objects_as_of(mid, 6)] == [s.id for s in reader.objects_as_of(mid)]


@pytest.mark.neo4j
def test_states_as_of_each_frame_are_the_mappers_and_at_the_last_frame_the_map_now(
    driver, store, map_id
) -> None:
    """A worker-made map with merges: as of every frame k, each alive object's centroid, box, observations,
    voxel count and embedding are what the mapper held after frame k; as of the last frame, exactly now."""
    import dataclasses

    from service.mapping.config import MappingConfig
    from service.mapping.mapper import Mapper
    from service.mapping.synthetic import SyntheticPipeline, synthetic_frames
    from service.records import MapSpec
    from service.store.models import ObjectQuery
    from service.worker import RetryPolicy, Worker, WorkerOptions

    n = 12
    pipe = SyntheticPipeline(seed=5)
    options = WorkerOptions(retry=RetryPolicy(first_s=0.05))
    Worker(store, map_id, pipe, MappingConfig(), options).run(synthetic_frames(n))
    mapper = Mapper(
        MapSpec(map_id, pipe.encoder_name, pipe.semantic_dim, pipe.dense_dim, pipe.voxel_size, map_id)
    )
    merges = 0
    from service.config import Settings
    from service.runtime import Runtime

    try:
        with Runtime(Settings(), driver).reader() as reader:
            for f in synthetic_frames(n):
                merges += len(mapper.integrate(pipe.process(f)).merges)
                want = {o.id: o for o in mapper.state().objects}
                got = reader.object_states_as_of(map_id, f.frame_idx)
                assert [s.id for s in got] == sorted(want, key=lambda i: int(i.rsplit("O", 1)[1]))
                for s in got:
                    o = want[s.id]
                    assert (s.first_frame, s.last_frame, s.n_obs, s.voxel_count) == (
                        o.first_frame,
                        o.last_frame,
                        o.n_obs,
                        len(o.voxels),
                    )
                    np.testing.assert_array_equal(s.centroid, o.centroid)
                    np.testing.assert_array_equal(s.bbox_min, o.bbox_min)
                    np.testing.assert_array_equal(s.embedding, o.semantic)
            assert merges > 0
            last = reader.objects(map_id, ObjectQuery(as_of=n - 1, limit=1000))
            now = reader.objects(map_id, ObjectQuery(limit=1000))
            # Labels, kind and size (``about``) are the latest state, given with the listing now only.
            by_id = sorted((dataclasses.replace(o, about=None) for o in now), key=lambda o: o.id)
            assert sorted(last, key=lambda o: o.id) == by_id
    finally:
        store.delete_map(map_id)
