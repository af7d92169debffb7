"""The worker against a real Neo4j: commits, resume, kill -9 mid-run, Neo4j restarting under it, retries.

The perception pipeline is the synthetic stand-in (``SyntheticPipeline``): every frame depends only on its
index, exactly like the real pipeline on a recorded sequence, so crash safety is tested on the backend alone.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from service.mapping.compare import state_diffs
from service.mapping.config import MappingConfig
from service.mapping.mapper import Mapper
from service.mapping.synthetic import SyntheticPipeline, synthetic_frames
from service.records import MapSpec, MapState, ObjectState, Predicate
from service.worker import RetryPolicy, Worker, WorkerOptions, with_retry

N_FRAMES = 14
FAST = RetryPolicy(first_s=0.05, max_s=0.5, give_up_s=120.0)


def _store(driver: Any) -> Any:
    from service.store.writer import MapStore

    return MapStore(driver)


def _reader(driver: Any) -> Any:
    from service.config import Settings
    from service.runtime import Runtime

    return Runtime(Settings(), driver).reader()


def _renamed(state: MapState, old: str, new: str) -> MapState:
    """The same state with ids of map ``old`` written as ids of map ``new`` (to compare two maps)."""

    def rid(s: str) -> str:
        return new + s[len(old) :] if s.startswith(old + ":") else s

    objs = tuple(
        ObjectState(**{**{f: getattr(o, f) for f in o.__dataclass_fields__}, "id": rid(o.id)})
        for o in state.objects
    )
    preds = tuple(
        Predicate(rid(p.subject), p.predicate, rid(p.object), p.score, p.source) for p in state.predicates
    )
    spec = MapSpec(
        new, state.spec.encoder, state.spec.semantic_dim, state.spec.dense_dim, state.spec.voxel_size
    )
    return MapState(spec, state.last_frame, objs, preds, state.next_object_seq, state.up)


def _history(driver: Any, map_id: str, frames: int) -> list[tuple]:
    """Per frame: segment -> object assignments, merges, predicates added and retired (map id stripped)."""
    out = []
    n = len(map_id)
    for k in range(frames):
        with _reader(driver) as reader:
            c = reader.frame_changes(map_id, k)
        out.append(
            (
                tuple((s.segment_id[n:], s.object_id[n:]) for s in c.segments),
                tuple((m.absorbed[n:], m.into[n:]) for m in c.merged),
                tuple(
                    sorted((p.subject[n:], p.predicate, p.object[n:], p.score) for p in c.predicates_added)
                ),
                tuple(sorted((a[n:], t, b[n:]) for a, t, b in c.predicates_retired)),
            )
        )
    return out


def _frame_count(driver: Any, map_id: str) -> int:
    with driver.session() as s:
        return int(s.run("MATCH (f:Frame {map_id: $m}) RETURN count(f) AS n", m=map_id).single()["n"])


def _run(store: Any, map_id: str, frames: int = N_FRAMES, **kw: Any) -> Any:
    options = WorkerOptions(retry=FAST, lease_ttl_s=kw.pop("lease_ttl_s", 5.0), **kw)
    return Worker(store, map_id, SyntheticPipeline(seed=2), MappingConfig(), options).run(
        synthetic_frames(frames)
    )


@pytest.mark.neo4j
def test_worker_commits_each_frame_and_the_stored_state_is_the_mappers(
    driver: Any, map_id: str, index_state: Any
) -> None:
    store = _store(driver)
    rep = _run(store, map_id)
    assert (rep.frames_committed, rep.frames_skipped, rep.last_frame) == (N_FRAMES, 0, N_FRAMES - 1)
    pipe = SyntheticPipeline(seed=2)
    spec = MapSpec(map_id, "synthetic", pipe.semantic_dim, pipe.dense_dim, pipe.voxel_size, map_id)
    mapper = Mapper(spec, MappingConfig())
    merges = 0
    for f in synthetic_frames(N_FRAMES):
        merges += len(mapper.integrate(pipe.process(f)).merges)
    assert merges > 0
    assert state_diffs(store.load_state(map_id), mapper.state()) == []
    assert rep.objects == mapper.n_objects
    # The run wrote every vector-index copy its commits queued: none is left queued, every object has one.
    row = index_state(map_id)
    assert row["queued"] == 0 and row["copies"] == row["n"] > rep.objects  # retired objects included
    assert rep.embeddings_indexed >= row["n"]
    # A second run finds everything committed and changes nothing.
    again = _run(store, map_id)
    assert (again.frames_committed, again.frames_skipped) == (0, N_FRAMES)
    assert _frame_count(driver, map_id) == N_FRAMES


@pytest.mark.neo4j
def test_stopped_and_resumed_run_equals_an_uninterrupted_one(driver: Any, map_id: str) -> None:
    store = _store(driver)
    ref = map_id + "-ref"
    _run(store, ref)
    first = _run(store, map_id, frames=6)
    assert first.frames_committed == 6
    second = _run(store, map_id)
    assert (second.frames_skipped, second.frames_committed) == (6, N_FRAMES - 6)
    assert state_diffs(_renamed(store.load_state(ref), ref, map_id), store.load_state(map_id)) == []
    assert _history(driver, ref, N_FRAMES) == _history(driver, map_id, N_FRAMES)


_CHILD = """
import sys
from neo4j import GraphDatabase
from service.mapping.synthetic import SyntheticPipeline, synthetic_frames
from service.store.writer import MapStore
from service.mapping.config import MappingConfig
from service.worker import Worker, WorkerOptions

uri, map_id, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
drv = GraphDatabase.driver(uri)
def hook(i):
    print(f"COMMITTED {i}", flush=True)
options = WorkerOptions(lease_ttl_s=2.0, on_commit=hook)
rep = Worker(MapStore(drv), map_id, SyntheticPipeline(seed=2), MappingConfig(), options).run(synthetic_frames(n))
print(f"DONE {rep.frames_committed} {rep.frames_skipped}", flush=True)
"""


def _child(uri: str, map_id: str, n: int) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    return subprocess.Popen(
        [sys.executable, "-c", _CHILD, uri, map_id, str(n)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


@pytest.mark.neo4j
def test_kill_9_mid_run_then_rerun_gives_the_uninterrupted_map(
    driver: Any, map_id: str, neo4j_server: tuple[str, Any]
) -> None:
    store = _store(driver)
    ref = map_id + "-ref"
    _run(store, ref)
    uri = neo4j_server[0]
    proc = _child(uri, map_id, N_FRAMES)
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith("COMMITTED 4"):
            break
    # Land the kill somewhere inside the next frames' work (pipeline, association or the commit itself).
    time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    committed = store.last_frame(map_id)
    assert committed is not None and 4 <= committed < N_FRAMES - 1
    # The same command again: it waits out the dead writer's lease (2 s), resumes after the last commit.
    rerun = _child(uri, map_id, N_FRAMES)
    out, err = rerun.communicate(timeout=120)
    assert rerun.returncode == 0, err[-2000:]
    assert f"DONE {N_FRAMES - 1 - committed} {committed + 1}" in out
    assert state_diffs(_renamed(store.load_state(ref), ref, map_id), store.load_state(map_id)) == []
    assert _history(driver, ref, N_FRAMES) == _history(driver, map_id, N_FRAMES)
    assert _frame_count(driver, map_id) == N_FRAMES


class _FlakyStore:
    """A store whose commits fail the way a restarting server makes them fail, around a real store."""

    def __init__(self, inner: Any, fail_at: dict[int, str]) -> None:
        self.inner, self.fail_at, self.calls = inner, dict(fail_at), []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def commit_frame(self, map_id: str, delta: Any, **kw: Any) -> Any:
        from neo4j.exceptions import ServiceUnavailable, SessionExpired

        idx = delta.frame.frame_idx
        self.calls.append(idx)
        mode = self.fail_at.pop(idx, None)
        if mode == "before":
            raise ServiceUnavailable("server went away before the commit")
        if mode == "after":
            self.inner.commit_frame(map_id, delta, **kw)
            raise SessionExpired("connection lost after the commit, before its answer")
        return self.inner.commit_frame(map_id, delta, **kw)


@pytest.mark.neo4j
def test_commit_retries_lose_no_frame_and_commit_none_twice(driver: Any, map_id: str) -> None:
    flaky = _FlakyStore(_store(driver), {2: "before", 5: "after", 9: "before"})
    rep = _run(flaky, map_id)
    assert rep.frames_committed == N_FRAMES and rep.retries >= 3
    assert rep.commits_already_applied == 1  # frame 5 landed the first time; its retry found it
    assert flaky.calls == sorted(flaky.calls) and set(flaky.calls) == set(range(N_FRAMES))
    assert _frame_count(driver, map_id) == N_FRAMES
    ref = map_id + "-ref"
    _run(_store(driver), ref)
    assert state_diffs(_renamed(_store(driver).load_state(ref), ref, map_id), flaky.load_state(map_id)) == []


@pytest.mark.neo4j
def test_driver_retries_inside_a_commit_are_counted_in_the_summary(driver: Any, map_id: str) -> None:
    from neo4j.exceptions import SessionExpired

    store = _store(driver)
    calls = {"n": 0}

    def fail_twice(step: str) -> None:
        # Mid-commit, the way a lost connection fails a managed transaction: the driver retries it itself.
        calls["n"] += step == "segments"
        if step == "segments" and calls["n"] in (2, 4):  # frame 1's first try and frame 2's first try
            raise SessionExpired("connection lost mid-commit")

    store._fault_hook = fail_twice
    rep = _run(store, map_id, frames=4)
    assert (rep.frames_committed, rep.retries) == (4, 2)
    assert rep.summary().endswith(", 2 retries")
    assert _frame_count(driver, map_id) == 4


def test_with_retry_backs_off_exponentially_then_gives_up() -> None:
    from neo4j.exceptions import ServiceUnavailable

    from service.errors import StoreUnavailable

    waits: list[float] = []
    calls = {"n": 0}

    def flaky() -> int:
        calls["n"] += 1
        if calls["n"] < 5:
            raise ServiceUnavailable("down")
        return 42

    assert with_retry(flaky, "x", RetryPolicy(first_s=0.1, max_s=0.4), sleep=waits.append) == 42
    assert waits == [0.1, 0.2, 0.4, 0.4]

    def never() -> int:
        raise ServiceUnavailable("down")

    with pytest.raises(StoreUnavailable, match="stayed unavailable"):
        with_retry(never, "commit", RetryPolicy(first_s=0.01, max_s=0.01, give_up_s=0.05))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
@pytest.mark.neo4j
def test_neo4j_restart_under_a_running_worker(tmp_path: Path) -> None:
    """Our own Neo4j (never the shared one), killed and restarted while the worker runs."""
    from neo4j import GraphDatabase

    from service.store import local_neo4j

    port = _free_port()
    data = tmp_path / "neo4j"
    inst = local_neo4j.start(data, bolt_port=port, heap="512m", pagecache="256m", timeout_s=240)
    drv = GraphDatabase.driver(inst.uri, max_transaction_retry_time=2.0)
    try:
        store = _store(drv)
        n = 30
        restarted = threading.Event()

        def hook(i: int) -> None:
            if i == 8 and not restarted.is_set():
                restarted.set()
                threading.Thread(target=_bounce, args=(data, port), daemon=True).start()

        pipe = SyntheticPipeline(seed=2)
        slow = _SlowPipeline(pipe, 0.15)
        options = WorkerOptions(
            retry=RetryPolicy(first_s=0.2, max_s=2.0, give_up_s=300.0), lease_ttl_s=60.0, on_commit=hook
        )
        rep = Worker(store, "restart", slow, MappingConfig(), options).run(synthetic_frames(n))
        assert restarted.is_set() and rep.retries > 0
        assert rep.frames_committed == n
        assert _frame_count(drv, "restart") == n
        mapper = Mapper(
            MapSpec("restart", "synthetic", pipe.semantic_dim, pipe.dense_dim, pipe.voxel_size, "restart")
        )
        for f in synthetic_frames(n):
            mapper.integrate(pipe.process(f))
        assert state_diffs(store.load_state("restart"), mapper.state()) == []
    finally:
        drv.close()
        local_neo4j.stop(data)


class _SlowPipeline:
    def __init__(self, inner: SyntheticPipeline, delay_s: float) -> None:
        self.inner, self.delay_s = inner, delay_s
        self.semantic_dim, self.dense_dim, self.voxel_size = (
            inner.semantic_dim,
            inner.dense_dim,
            inner.voxel_size,
        )
        self.encoder_name = inner.encoder_name

    def process(self, frame: Any) -> Any:
        time.sleep(self.delay_s)
        return self.inner.process(frame)


def _bounce(data: Path, port: int) -> None:
    from service.store import local_neo4j

    local_neo4j.kill(data)
    time.sleep(1.0)
    local_neo4j.start(data, bolt_port=port, heap="512m", pagecache="256m", timeout_s=240)


def _ssg_map(uri: str, map_id: str) -> subprocess.Popen[str]:
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "NEO4J_URI": uri, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "service.cli", "map", "--source", f"sim:{root / 'tests/data/sample'}"]
    cmd += ["--map-id", map_id, "--preset", "oracle", "--no-progress", "--lease-ttl", "3"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=root)


@pytest.mark.slow
@pytest.mark.neo4j
def test_ssg_map_killed_mid_run_on_the_sample_resumes_to_the_same_map(
    driver: Any, map_id: str, neo4j_server: tuple[str, Any]
) -> None:
    """The real command and the real oracle pipeline on the committed sample, killed with SIGKILL mid-run."""
    uri = neo4j_server[0]
    store = _store(driver)
    ref = map_id + "-ref"
    done = _ssg_map(uri, ref)
    out, err = done.communicate(timeout=900)
    assert done.returncode == 0, err[-3000:]
    n = store.last_frame(ref) + 1
    assert n == 8
    proc = _ssg_map(uri, map_id)
    deadline = time.monotonic() + 900
    while time.monotonic() < deadline:
        try:
            last = store.last_frame(map_id)
        except Exception:  # the map does not exist until the worker created it
            last = None
        if last is not None and last >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    killed_at = store.last_frame(map_id)
    assert killed_at is not None and killed_at < n - 1, "the run finished before it could be killed"
    again = _ssg_map(uri, map_id)
    out, err = again.communicate(timeout=900)
    assert again.returncode == 0, err[-3000:]
    assert f"{n - 1 - killed_at} frames committed, {killed_at + 1} already in the map" in out
    assert state_diffs(_renamed(store.load_state(ref), ref, map_id), store.load_state(map_id)) == []
    assert _history(driver, ref, n) == _history(driver, map_id, n)
    assert _frame_count(driver, map_id) == n
