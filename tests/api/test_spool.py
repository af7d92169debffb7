"""The durable ingest spool: atomic frames, indices never reused, bounded, acknowledged only after commit."""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from service.errors import InvalidInput, NotFound, Overloaded
from service.records import Frame
from service.spool import Accepted, Spool, SpoolRemoval, SpoolSource, _locked, pending_indices


def _frame(seed: int, h: int = 12, w: int = 16) -> Frame:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, 3] = rng.standard_normal(3)
    return Frame(
        frame_idx=-1,
        timestamp=float(seed) * 0.1,
        rgb=rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
        depth=rng.random((h, w), dtype=np.float32),
        K=np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]]),
        T_world_cam=T,
    )


def test_put_iterate_ack_round_trip(tmp_path: Path) -> None:
    spool = Spool(tmp_path, max_frames=10)
    frames = [_frame(i) for i in range(3)]
    assert [spool.put("m1", f).frame_idx for f in frames] == [0, 1, 2]
    src = SpoolSource(tmp_path, "m1")
    assert len(src) == 3
    got = list(src)
    assert [f.frame_idx for f in got] == [0, 1, 2]
    for f, g in zip(frames, got, strict=True):
        assert np.array_equal(f.rgb, g.rgb) and np.array_equal(f.depth, g.depth)
        assert np.array_equal(f.T_world_cam, g.T_world_cam) and np.array_equal(f.K, g.K)
        assert g.timestamp == f.timestamp and g.rgb.dtype == np.uint8 and g.depth.dtype == np.float32
    src.ack(0)
    src.ack(0)  # idempotent
    assert [f.frame_idx for f in SpoolSource(tmp_path, "m1")] == [1, 2]


def test_indices_never_reused_after_ack_and_min_index(tmp_path: Path) -> None:
    spool = Spool(tmp_path)
    spool.put("m", _frame(0))
    SpoolSource(tmp_path, "m").ack(0)
    assert spool.put("m", _frame(1)).frame_idx == 1
    assert spool.put("m", _frame(2), min_index=40).frame_idx == 40
    assert spool.put("m", _frame(3)).frame_idx == 41
    # A fresh Spool object (an API restart) continues from the persisted counter.
    assert Spool(tmp_path).put("m", _frame(4)).frame_idx == 42


def test_full_spool_raises_overloaded(tmp_path: Path) -> None:
    spool = Spool(tmp_path, max_frames=2, retry_after_s=3)
    spool.put("a", _frame(0))
    spool.put("b", _frame(1))
    with pytest.raises(Overloaded) as info:
        spool.put("a", _frame(2))
    assert info.value.retry_after_s == 3
    SpoolSource(tmp_path, "a").ack(0)
    assert spool.put("a", _frame(2)).frame_idx == 1


def test_partial_writes_are_invisible(tmp_path: Path) -> None:
    # A crash during a write leaves only a temporary file, which readers never see.
    spool = Spool(tmp_path)
    spool.put("m", _frame(0))
    (tmp_path / "m" / ".tmp-deadbeef").write_bytes(b"half a frame")
    assert [f.frame_idx for f in SpoolSource(tmp_path, "m")] == [0]
    assert pending_indices(tmp_path / "m") == [0]


def _put_many(spool_dir: str, n: int, out: mp.Queue) -> None:
    spool = Spool(Path(spool_dir), max_frames=1000)
    out.put([spool.put("m", _frame(i, 4, 4)).frame_idx for i in range(n)])


def test_concurrent_writers_get_distinct_indices(tmp_path: Path) -> None:
    ctx = mp.get_context("fork")
    q: mp.Queue = ctx.Queue()
    procs = [ctx.Process(target=_put_many, args=(str(tmp_path), 8, q)) for _ in range(3)]
    for p in procs:
        p.start()
    got = sorted(i for _ in procs for i in q.get(timeout=60))
    for p in procs:
        p.join(timeout=60)
    assert got == list(range(24))
    assert pending_indices(tmp_path / "m") == list(range(24))


def test_follow_waits_for_new_frames(tmp_path: Path) -> None:
    spool = Spool(tmp_path)
    spool.put("m", _frame(0))
    src = SpoolSource(tmp_path, "m", follow=True, poll_s=0.02, idle_timeout_s=1.0)

    def later() -> None:
        time.sleep(0.2)
        spool.put("m", _frame(1))

    t = threading.Thread(target=later)
    t.start()
    got = [f.frame_idx for f in src]
    t.join()
    assert got == [0, 1]


def test_bad_map_ids_and_missing_spool(tmp_path: Path) -> None:
    for bad in ("../x", ".hidden", "a/b", "", "x" * 200):
        with pytest.raises(InvalidInput):
            Spool(tmp_path).put(bad, _frame(0))
    with pytest.raises(NotFound):
        SpoolSource(tmp_path, "nothing")


def test_dead_letter_moves_the_frame_with_its_reason_and_is_listed(tmp_path: Path) -> None:
    spool = Spool(tmp_path)
    for i in range(3):
        spool.put("m", _frame(i))
    src = SpoolSource(tmp_path, "m")
    where = src.dead_letter(1, "ValueError: cell_dbscan expects finite coordinates")
    assert where == tmp_path / "m" / "dead-letter" / "0000000001.npz" and where.exists()
    assert pending_indices(tmp_path / "m") == [0, 2]
    assert [f.frame_idx for f in SpoolSource(tmp_path, "m")] == [0, 2]
    st = spool.status()
    assert st.pending == (("m", 2),) and st.dead_letter == (("m", 1),) and st.total == 2
    [entry] = spool.dead_letters()
    assert (entry.map_id, entry.frame_idx, entry.reason) == (
        "m",
        1,
        "ValueError: cell_dbscan expects finite coordinates",
    )
    assert spool.dead_letters("m") == [entry] and spool.dead_letters("other") == []


def test_an_unreadable_spooled_file_goes_to_dead_letter_and_the_rest_is_read(tmp_path: Path) -> None:
    spool = Spool(tmp_path)
    for i in range(3):
        spool.put("m", _frame(i))
    (tmp_path / "m" / "0000000001.npz").write_bytes(b"not a frame")
    src = SpoolSource(tmp_path, "m")
    assert [f.frame_idx for f in src] == [0, 2]
    assert src.dead_lettered == 1
    [entry] = spool.dead_letters("m")
    assert entry.frame_idx == 1 and "not a readable spooled frame" in entry.reason


def test_an_idempotency_key_stores_a_frame_once(tmp_path: Path) -> None:
    from service.errors import Conflict
    from service.spool import Accepted

    spool = Spool(tmp_path)
    assert spool.put("m", _frame(0), idempotency_key="f-0") == Accepted(0)
    assert spool.put("m", _frame(0), idempotency_key="f-0") == Accepted(0, duplicate=True)
    assert spool.put("m", _frame(1), idempotency_key="f-1") == Accepted(1)
    assert pending_indices(tmp_path / "m") == [0, 1]
    # Acknowledged (committed) and gone from the spool: a late retry is still recognised.
    src = SpoolSource(tmp_path, "m")
    src.ack(0)
    assert spool.put("m", _frame(0), idempotency_key="f-0") == Accepted(0, duplicate=True)
    # In dead letter: recognised too.
    src.dead_letter(1, "ValueError: poison")
    assert spool.put("m", _frame(1), idempotency_key="f-1") == Accepted(1, duplicate=True)
    assert pending_indices(tmp_path / "m") == []
    with pytest.raises(Conflict, match="other content"):
        spool.put("m", _frame(5), idempotency_key="f-0")
    for bad in ("", "with space", "x" * 129, "é"):
        with pytest.raises(InvalidInput, match="Idempotency-Key"):
            spool.put("m", _frame(2), idempotency_key=bad)
    # The same key in another map is another frame.
    assert spool.put("n", _frame(0), idempotency_key="f-0") == Accepted(0)


def test_a_crash_between_the_key_record_and_the_frame_is_repaired_by_the_retry(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import service.spool as spool_mod

    spool = Spool(tmp_path)
    spool.put("m", _frame(0), idempotency_key="a")
    real = spool_mod._write_frame

    def die(*args: object, **kw: object) -> None:
        raise SystemExit("killed")  # the process dies after the key record, before the frame

    monkeypatch.setattr(spool_mod, "_write_frame", die)
    with pytest.raises(SystemExit):
        spool.put("m", _frame(1), idempotency_key="b")
    monkeypatch.setattr(spool_mod, "_write_frame", real)
    assert pending_indices(tmp_path / "m") == [0]
    # The retry writes it, at the index it was given, once.
    assert spool.put("m", _frame(1), idempotency_key="b") == spool_mod.Accepted(1)
    assert spool.put("m", _frame(1), idempotency_key="b") == spool_mod.Accepted(1, duplicate=True)
    assert spool.put("m", _frame(2), idempotency_key="c") == spool_mod.Accepted(2)
    assert [f.timestamp for f in SpoolSource(tmp_path, "m")] == [0.0, 0.1, 0.2]


def test_clean_removes_stale_temporary_files_and_expired_keys(tmp_path: Path) -> None:
    import os

    spool = Spool(tmp_path, key_ttl_s=100.0)
    spool.put("m", _frame(0), idempotency_key="k")
    stale = tmp_path / "m" / ".tmp-0123"
    fresh = tmp_path / "m" / ".tmp-4567"
    stale.write_bytes(b"half a frame")
    fresh.write_bytes(b"being written")
    now = time.time()
    os.utime(stale, (now - 7200, now - 7200))
    assert spool.clean(now) == 1
    assert not stale.exists() and fresh.exists() and pending_indices(tmp_path / "m") == [0]
    assert spool.put("m", _frame(0), idempotency_key="k").duplicate
    assert (
        spool.clean(now + 200) == 1
    )  # the key record, past its 100 s; the temporary file is not an hour old
    assert fresh.exists() and pending_indices(tmp_path / "m") == [0]
    assert not spool.put("m", _frame(0), idempotency_key="k").duplicate  # a key past its ttl is a new frame


def test_remove_map_takes_its_frames_dead_letter_and_keys_and_numbering_restarts(tmp_path: Path) -> None:
    spool = Spool(tmp_path)
    for i in range(3):
        spool.put("gone", _frame(i), idempotency_key=f"k{i}")
    spool.put("kept", _frame(9))
    src = SpoolSource(tmp_path, "gone")
    src.ack(0)
    src.dead_letter(1, "ValueError: poison")
    removed = spool.remove_map("gone")
    assert (removed.existed, removed.pending, removed.dead_letter) == (True, 1, 1)
    assert removed.summary() == "map gone: spool folder removed (1 frames waiting, 1 in dead letter)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept"]  # nothing left aside either
    assert spool.remove_map("gone") == SpoolRemoval(map_id="gone", existed=False)
    # A new map under the id: its own numbering, and an old key is a new frame now.
    assert spool.put("gone", _frame(0), idempotency_key="k0") == Accepted(frame_idx=0, duplicate=False)
    assert [f.frame_idx for f in SpoolSource(tmp_path, "kept")] == [0]
    with pytest.raises(InvalidInput):
        spool.remove_map("../kept")


def test_a_put_waiting_for_the_lock_of_a_removed_folder_writes_a_new_one(tmp_path: Path) -> None:
    spool = Spool(tmp_path)
    spool.put("m", _frame(0))
    spool.put("m", _frame(1))
    d = spool.map_dir("m")
    aside = tmp_path / ".deleted-m-test"
    got: list[object] = []
    with _locked(d):  # as remove_map holds it: the put below waits on the old folder's lock
        t = threading.Thread(target=lambda: got.append(spool.put("m", _frame(2))))
        t.start()
        time.sleep(0.3)
        assert not got
        os.replace(d, aside)
    t.join(10)
    assert got == [Accepted(frame_idx=0)]  # written to a fresh folder, numbered from 0
    assert pending_indices(d) == [0] and pending_indices(aside) == [0, 1]
    assert Spool(tmp_path).clean() == 1 and not aside.exists()  # a removal a crash cut short is finished
