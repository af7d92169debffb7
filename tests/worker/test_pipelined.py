"""The pipelined worker: perception one frame ahead on its own thread (``service.prefetch``), commits in source
order, a frame acknowledged only once committed, a bounded lead (backpressure), failures that stop both
threads. Against the real Neo4j with the synthetic pipeline; the kill -9 and restart tests in
``test_worker.py`` run the same (pipelined) worker."""

from __future__ import annotations

import itertools
import threading
from typing import Any

import pytest

from service.errors import Conflict
from service.mapping.compare import state_diffs
from service.mapping.config import MappingConfig
from service.mapping.synthetic import SyntheticPipeline, synthetic_frames
from service.prefetch import Prefetch
from service.records import Frame, LocalGraph
from service.worker import RetryPolicy, Worker, WorkerOptions
from tests.worker.test_worker import _history, _renamed, _store

N = 10
FAST = RetryPolicy(first_s=0.05, max_s=0.5, give_up_s=60.0)
WAIT_S = 20.0


# ------------------------------------------------------------------ Prefetch


def test_prefetch_keeps_input_order_and_a_bounded_lead() -> None:
    consumed = 0
    lead: list[int] = []

    def work(i: int) -> int:
        lead.append(i - consumed)  # how far ahead of the consumer the producer starts item i
        return i * i

    out = []
    with Prefetch(range(200), work, depth=3) as ahead:
        for r in ahead:
            out.append(r)
            consumed += 1
    assert out == [i * i for i in range(200)]
    assert max(lead) <= 3 + 1  # depth finished results waiting, plus the one being computed


def test_prefetch_peek_shows_the_next_done_result_without_taking_it() -> None:
    release = threading.Event()

    def work(i: int) -> int:
        if i == 1:
            assert release.wait(WAIT_S)
        return i * 10

    with Prefetch(range(3), work, depth=2) as ahead:
        it = iter(ahead)
        assert next(it) == 0
        assert ahead.peek() is None  # item 1 is not done
        release.set()
        for _ in range(int(WAIT_S / 0.01)):
            if ahead.peek() is not None:
                break
            threading.Event().wait(0.01)
        assert ahead.peek() == 10 and ahead.peek() == 10  # peeking takes nothing
        assert list(it) == [10, 20]
        assert ahead.peek() is None  # the end is not a result


def test_prefetch_overlaps_the_next_item_with_the_consumer() -> None:
    started = {i: threading.Event() for i in range(3)}

    def work(i: int) -> int:
        started[i].set()
        return i

    with Prefetch(range(3), work, depth=1) as ahead:
        for i in ahead:
            if i == 0:  # item 1 is produced while the consumer still holds item 0
                assert started[1].wait(WAIT_S)


def test_prefetch_raises_the_producers_error_at_its_item_and_stops_early() -> None:
    def work(i: int) -> int:
        if i == 4:
            raise ValueError("bad frame 4")
        return i

    got = []
    with pytest.raises(ValueError, match="bad frame 4"), Prefetch(range(10), work, depth=2) as ahead:
        for r in ahead:
            got.append(r)
    assert got == [0, 1, 2, 3]
    produced = []
    ahead = Prefetch(itertools.count(), lambda i: produced.append(i) or i, depth=2)
    assert next(iter(ahead)) == 0
    ahead.close()
    assert not ahead._thread.is_alive() and len(produced) <= 4  # an endless source stops with the consumer
    with pytest.raises(ValueError, match="depth"):
        Prefetch(range(1), lambda i: i, depth=0)


# ------------------------------------------------------------------ the worker


class _Recording:
    """A store around the real one that logs each commit; ``hold`` makes the commit of a frame wait."""

    def __init__(self, inner: Any, log: list[tuple[str, int]]) -> None:
        self.inner, self.log = inner, log
        self.before_commit: dict[int, Any] = {}
        self.fail_at: int | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def commit_frame(self, map_id: str, delta: Any, **kw: Any) -> Any:
        idx = delta.frame.frame_idx
        hook = self.before_commit.get(idx)
        if hook is not None:
            hook()
        if idx == self.fail_at:
            raise Conflict(f"frame {idx} refused (test)")
        result = self.inner.commit_frame(map_id, delta, **kw)
        self.log.append(("commit", idx))
        return result


class _LoggingPipeline:
    """The synthetic pipeline, logging when each frame's perception starts; ``before`` hooks per frame."""

    def __init__(self, log: list[tuple[str, int]]) -> None:
        self.inner = SyntheticPipeline(seed=2)
        self.semantic_dim, self.dense_dim = self.inner.semantic_dim, self.inner.dense_dim
        self.encoder_name, self.voxel_size = self.inner.encoder_name, self.inner.voxel_size
        self.log = log
        self.before: dict[int, Any] = {}
        self.fail_at: int | None = None

    def process(self, frame: Frame) -> LocalGraph:
        self.log.append(("perceive", frame.frame_idx))
        hook = self.before.get(frame.frame_idx)
        if hook is not None:
            hook()
        if frame.frame_idx == self.fail_at:
            raise RuntimeError(f"perception failed on frame {frame.frame_idx} (test)")
        return self.inner.process(frame)


class _AckedFrames(list):
    """Frames with an ``ack`` like the spool's, logged."""

    def __init__(self, frames: list[Frame], log: list[tuple[str, int]]) -> None:
        super().__init__(frames)
        self.log = log

    def ack(self, frame_idx: int) -> None:
        self.log.append(("ack", frame_idx))


def _pipelined(driver: Any, map_id: str, depth: int = 2) -> tuple[Worker, _Recording, _LoggingPipeline, Any]:
    log: list[tuple[str, int]] = []
    store = _Recording(_store(driver), log)
    pipe = _LoggingPipeline(log)
    options = WorkerOptions(retry=FAST, lease_ttl_s=5.0, pipeline_depth=depth)
    return (
        Worker(store, map_id, pipe, MappingConfig(), options),
        store,
        pipe,
        _AckedFrames(synthetic_frames(N), log),
    )


def _events(log: list[tuple[str, int]], kind: str) -> list[int]:
    return [i for k, i in log if k == kind]


@pytest.mark.neo4j
def test_pipelined_run_commits_in_order_acks_after_commit_and_equals_the_serial_map(
    driver: Any, map_id: str
) -> None:
    worker, store, pipe, frames = _pipelined(driver, map_id)
    # Perception of frame 1 must run while frame 0 is being committed: each waits for the other to start.
    commit0_started, perceive1_started = threading.Event(), threading.Event()
    overlapped: list[bool] = []
    pipe.before[1] = lambda: (perceive1_started.set(), overlapped.append(commit0_started.wait(WAIT_S)))
    store.before_commit[0] = lambda: (
        commit0_started.set(),
        overlapped.append(perceive1_started.wait(WAIT_S)),
    )
    rep = worker.run(frames)
    assert overlapped == [True, True]
    log = store.log
    assert _events(log, "commit") == list(range(N)) and _events(log, "ack") == list(range(N))
    for k in range(N):  # each frame acknowledged only after its commit
        assert log.index(("commit", k)) < log.index(("ack", k))
    assert rep.frames_committed == N and len(rep.freshness_ms) == N and len(rep.stage_ms["perception"]) == N
    assert all(f >= b for f, b in zip(rep.freshness_ms, rep.backend_ms, strict=True))
    serial = map_id + "-serial"
    options = WorkerOptions(retry=FAST, lease_ttl_s=5.0, pipeline_depth=0)
    Worker(_store(driver), serial, SyntheticPipeline(seed=2), MappingConfig(), options).run(
        synthetic_frames(N)
    )
    plain = _store(driver)
    assert state_diffs(_renamed(plain.load_state(serial), serial, map_id), plain.load_state(map_id)) == []
    assert _history(driver, serial, N) == _history(driver, map_id, N)


@pytest.mark.neo4j
def test_perception_waits_when_commits_fall_behind(driver: Any, map_id: str) -> None:
    depth = 2
    worker, store, pipe, frames = _pipelined(driver, map_id, depth=depth)
    release = threading.Event()
    store.before_commit[0] = lambda: release.wait(WAIT_S)
    # While frame 0's commit is held, perception may finish `depth` more frames and start one after them,
    # then it must block. Half a second after it starts that last one, the commit goes on; a producer past
    # its bound would start frame depth + 2 meanwhile (which releases the commit at once).
    pipe.before[depth + 1] = lambda: threading.Timer(0.5, release.set).start()
    pipe.before[depth + 2] = release.set
    worker.run(frames)
    log = store.log
    first_commit = log.index(("commit", 0))
    assert _events(log[:first_commit], "perceive") == list(range(depth + 2))  # 1 .. depth + 1 ahead, no more
    assert _events(log, "commit") == list(range(N))


@pytest.mark.neo4j
def test_a_commit_failure_stops_perception_and_acks_only_what_is_committed(driver: Any, map_id: str) -> None:
    worker, store, _, frames = _pipelined(driver, map_id)
    store.fail_at = 3
    with pytest.raises(Conflict, match="frame 3"):
        worker.run(frames)
    assert _events(store.log, "ack") == [0, 1, 2] and _events(store.log, "commit") == [0, 1, 2]
    assert not any(t.name == "ssg-perception" and t.is_alive() for t in threading.enumerate())
    assert store.inner.last_frame(map_id) == 2


@pytest.mark.neo4j
def test_a_perception_failure_reaches_the_caller_after_the_frames_before_it(driver: Any, map_id: str) -> None:
    worker, store, pipe, frames = _pipelined(driver, map_id)
    pipe.fail_at = 5
    with pytest.raises(RuntimeError, match="frame 5"):
        worker.run(frames)
    assert _events(store.log, "commit") == [0, 1, 2, 3, 4] and _events(store.log, "ack") == [0, 1, 2, 3, 4]
    # A rerun resumes after frame 4 and perceives nothing twice that is already in the map.
    worker2, store2, _, frames2 = _pipelined(driver, map_id)
    rep = worker2.run(frames2)
    assert (rep.frames_skipped, rep.frames_committed) == (5, N - 5)
    assert _events(store2.log, "perceive") == list(range(5, N))


def test_pipeline_depth_must_not_be_negative() -> None:
    from service.errors import InvalidInput

    with pytest.raises(InvalidInput, match="pipeline_depth"):
        WorkerOptions(pipeline_depth=-1)


class _Stop(BaseException):
    """What ``ssg map``'s SIGTERM handler raises (a BaseException, like KeyboardInterrupt)."""


@pytest.mark.neo4j
def test_a_stop_mid_run_gives_the_lease_back_and_stops_perception(driver: Any, map_id: str) -> None:
    log: list[tuple[str, int]] = []
    store = _Recording(_store(driver), log)

    def stop_after(frame_idx: int) -> None:
        if frame_idx == 3:
            raise _Stop

    options = WorkerOptions(retry=FAST, lease_ttl_s=30.0, pipeline_depth=2, on_commit=stop_after)
    worker = Worker(store, map_id, _LoggingPipeline(log), MappingConfig(), options)
    with pytest.raises(_Stop):
        worker.run(_AckedFrames(synthetic_frames(N), log))
    assert _events(log, "commit") == [0, 1, 2, 3] and _events(log, "ack") == [0, 1, 2, 3]
    assert max(_events(log, "perceive")) <= 3 + 2 + 1  # never more than the bound ahead of the last commit
    assert not any(t.name == "ssg-perception" and t.is_alive() for t in threading.enumerate())
    plain = _store(driver)
    assert plain.acquire_lease(map_id, "next-writer", 5.0).taken_over_from is None  # given back, not expired
    assert plain.last_frame(map_id) == 3
