"""The durable ingest spool: frames accepted by the API wait here until the worker has committed them.

Layout: ``<spool_dir>/<map_id>/`` holds one ``<index:010d>.npz`` per accepted frame (arrays only, loaded with
``allow_pickle=False``), a ``.lock`` file and a ``next_index`` file. A frame is written to a temporary file,
fsynced, renamed into place and its directory fsynced, so a crash of the API leaves either the whole frame or
nothing; the index is assigned under an exclusive ``flock`` on ``.lock`` so that concurrent API processes never
hand out the same index. The worker reads frames in index order with :class:`SpoolSource` and calls
:meth:`SpoolSource.ack` only after the frame's transaction committed, so a crash of the worker loses nothing:
unacknowledged frames are read again on restart (the store's commit is idempotent per frame index).

Dead letter: a frame the worker cannot map (perception or association raise on it, or its file is unreadable) is
moved with its reason to ``<spool_dir>/<map_id>/dead-letter/`` (``<index:010d>.npz`` and ``<index:010d>.json``)
by :meth:`SpoolSource.dead_letter`, so that the map goes on with the next frames and nothing is lost: moving the
``.npz`` back into the map's directory queues it again.

Idempotency: a frame put with an ``idempotency_key`` (the API's ``Idempotency-Key`` header) is stored once per
(map, key). Under the map's lock the spool records the key in ``keys/<sha256 of the key>.json`` with the index
it gives the frame and the frame's content digest, then writes the frame, then advances ``next_index``; the
worker marks the record ``acked`` before it removes the frame. A retry of the same key finds the record and
returns the first index (a retry with other content is a :class:`~service.errors.Conflict`); only when the first
request died between the record and the frame is the frame written by the retry, at the same index unless another
frame took it meanwhile. No index is used up by a crash, so a retried ingest numbers its frames as an
uninterrupted one.
Key records are kept for ``key_ttl_s`` (a day by default) and removed, with stale temporary files, by
:meth:`Spool.clean` at the API's start.

Deleting a map (``ssg maps delete``, ``DELETE /maps/{id}``) removes its folder with :meth:`Spool.remove_map`:
renamed aside under the map's lock, then removed, so an ingest racing it writes a new folder or waits.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.errors import Conflict, InvalidInput, NotFound, Overloaded
from service.records import Frame

log = logging.getLogger(__name__)

MAP_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$"
"""Map ids the spool accepts: they name a directory, so no separators and no leading dot."""
_MAP_ID = re.compile(MAP_ID_PATTERN)
_FRAME_FILE = re.compile(r"^(\d{10})\.npz$")
_REASON_FILE = re.compile(r"^(\d{10})\.json$")
SPOOL_FORMAT_VERSION = 1
DEAD_LETTER = "dead-letter"
"""Sub-directory of a map's spool directory holding the frames the worker could not map."""
KEYS = "keys"
"""Sub-directory of a map's spool directory holding the idempotency-key records."""
IDEMPOTENCY_KEY_PATTERN = r"^[\x21-\x7e]{1,128}$"
"""Idempotency keys the spool accepts: 1-128 printable ASCII characters without spaces."""
_IDEMPOTENCY_KEY = re.compile(IDEMPOTENCY_KEY_PATTERN)
DELETED = ".deleted-"
"""Prefix of a removed map's spool folder between its rename and its removal (``Spool.clean`` ends a crashed one)."""
STALE_TMP_S = 3600.0
"""A temporary file older than this is the remains of a crashed write (``Spool.clean`` removes it)."""


def check_map_id(map_id: str) -> str:
    """Return ``map_id`` when it is a valid map id.

    Raises:
        InvalidInput: it is not 1-128 characters of letters, digits, ``_``, ``.``, ``-`` starting alphanumeric.
    """
    if not _MAP_ID.match(map_id):
        raise InvalidInput(
            f"map id {map_id!r} is not valid; expected 1-128 characters of letters, digits, '_', '.', '-', "
            "starting with a letter or digit"
        )
    return map_id


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def check_idempotency_key(key: str) -> str:
    """Return ``key`` when it is a valid idempotency key.

    Raises:
        InvalidInput: it is not 1-128 printable ASCII characters without spaces.
    """
    if not _IDEMPOTENCY_KEY.match(key):
        raise InvalidInput(
            f"Idempotency-Key {key[:40]!r} is not valid; expected 1-128 printable ASCII characters without spaces"
        )
    return key


@dataclass(frozen=True)
class SpoolStatus:
    """Frames waiting per map (accepted, not yet acknowledged by the worker) and frames in dead letter."""

    pending: tuple[tuple[str, int], ...]
    """(map id, frames waiting), sorted by map id."""
    dead_letter: tuple[tuple[str, int], ...] = ()
    """(map id, frames in its dead-letter folder), sorted by map id, maps with none left out."""

    @property
    def total(self) -> int:
        return sum(n for _, n in self.pending)


@dataclass(frozen=True)
class DeadLetter:
    """A frame the worker could not map, with why."""

    map_id: str
    frame_idx: int
    reason: str
    """The error's type and message."""
    at: float
    """When it was moved (Unix seconds)."""
    path: Path
    """The frame's file in the dead-letter folder."""


@dataclass(frozen=True)
class SpoolRemoval:
    """What ``Spool.remove_map`` removed of one map's spool folder."""

    map_id: str
    existed: bool
    """Whether the map had a spool folder."""
    pending: int = 0
    """Frames that were waiting for the worker."""
    dead_letter: int = 0
    """Frames that were in its dead-letter folder."""

    def summary(self) -> str:
        if not self.existed:
            return f"map {self.map_id}: no spool folder"
        return (
            f"map {self.map_id}: spool folder removed ({self.pending} frames waiting, "
            f"{self.dead_letter} in dead letter)"
        )


@dataclass(frozen=True)
class Accepted:
    """What ``Spool.put`` did: the frame's index, and whether an earlier request with the same key stored it."""

    frame_idx: int
    duplicate: bool = False


class Spool:
    """Writer side of the spool (the API), bounded by ``max_frames`` waiting frames over all maps."""

    def __init__(
        self,
        spool_dir: Path,
        max_frames: int = 256,
        retry_after_s: float = 2.0,
        key_ttl_s: float = 86_400.0,
    ) -> None:
        self.spool_dir = Path(spool_dir)
        self.max_frames = max_frames
        self.retry_after_s = retry_after_s
        self.key_ttl_s = key_ttl_s

    def map_dir(self, map_id: str) -> Path:
        return self.spool_dir / check_map_id(map_id)

    def status(self) -> SpoolStatus:
        """Frames waiting per map."""
        if not self.spool_dir.is_dir():
            return SpoolStatus(pending=())
        out, dead = [], []
        for d in sorted(self.spool_dir.iterdir()):
            if d.is_dir() and _MAP_ID.match(d.name):
                out.append((d.name, len(pending_indices(d))))
                n_dead = len(_dead_indices(d))
                if n_dead:
                    dead.append((d.name, n_dead))
        return SpoolStatus(pending=tuple(out), dead_letter=tuple(dead))

    def dead_letters(self, map_id: str | None = None) -> list[DeadLetter]:
        """The frames in dead letter (of one map, or of all), by map id and frame index."""
        if map_id is not None:
            dirs = [self.map_dir(map_id)]
        elif self.spool_dir.is_dir():
            dirs = [d for d in sorted(self.spool_dir.iterdir()) if d.is_dir() and _MAP_ID.match(d.name)]
        else:
            dirs = []
        return [entry for d in dirs for entry in _dead_letters(d)]

    def put(
        self, map_id: str, frame: Frame, *, min_index: int = 0, idempotency_key: str | None = None
    ) -> Accepted:
        """Store ``frame`` durably and return the index it was given (its own ``frame_idx`` is ignored).

        Indices increase per map and are never reused, also after the worker acknowledged and removed frames;
        ``min_index`` lifts the next index above frames the map already has in the store. With
        ``idempotency_key``, a frame already stored under that key is not stored again (the module docstring).

        Raises:
            Overloaded: ``max_frames`` frames are already waiting (``retry_after_s`` says when to retry).
            InvalidInput: the map id or the key is not valid.
            Conflict: the key was used for a frame with other content.
        """
        d = self.map_dir(map_id)
        key = None if idempotency_key is None else check_idempotency_key(idempotency_key)
        digest = _frame_digest(frame) if key is not None else ""
        with _locked(d):
            if key is not None:
                record = _read_key(d, key)
                if record is not None:
                    if record["digest"] != digest:
                        raise Conflict(
                            f"Idempotency-Key {key[:40]!r} of map {map_id} was used for frame {record['index']} "
                            "with other content; expected a new key for a new frame"
                        )
                    frame_idx = int(record["index"])
                    written = (
                        record.get("state") == "acked"
                        or (d / f"{frame_idx:010d}.npz").exists()
                        or (d / DEAD_LETTER / f"{frame_idx:010d}.npz").exists()
                    )
                    if written:
                        return Accepted(frame_idx=frame_idx, duplicate=True)
                    # Else the first request died after recording the key, before the frame: store it now (at
                    # the same index unless another frame took it meanwhile).
            waiting = self.status().total
            if waiting >= self.max_frames:
                raise Overloaded(
                    f"the ingest spool is full ({waiting} frames waiting, limit {self.max_frames}); "
                    f"retry after {self.retry_after_s:g} s, when the worker has committed some",
                    retry_after_s=self.retry_after_s,
                )
            existing = pending_indices(d)
            frame_idx = max(_read_counter(d), min_index, (existing[-1] + 1) if existing else 0)
            if key is not None:
                # The record first: a crash after it leaves a key whose frame is missing, which a retry repairs.
                _write_key(d, key, {"key": key, "index": frame_idx, "digest": digest, "state": "stored"})
            _write_frame(d, frame_idx, frame, key or "")
            _write_counter(d, frame_idx + 1)
        return Accepted(frame_idx=frame_idx)

    def remove_map(self, map_id: str) -> SpoolRemoval:
        """Remove the map's spool folder: its waiting frames, dead letter, idempotency keys and index counter.

        Under the map's lock (an ingest in progress finishes first) the folder is renamed aside, then removed,
        so a frame posted meanwhile starts a new folder and never lands in a half-removed one. The map's next
        frames are numbered from its store's last frame again (from 0 for a deleted map).

        Raises:
            InvalidInput: the map id is not valid.
        """
        d = self.map_dir(map_id)
        aside = self.spool_dir / f"{DELETED}{map_id}-{uuid.uuid4().hex[:8]}"
        with _locked(d, create=False) as there:
            if not there:
                return SpoolRemoval(map_id=map_id, existed=False)
            pending, dead = len(pending_indices(d)), len(_dead_indices(d))
            os.replace(d, aside)
            _fsync_dir(self.spool_dir)
        shutil.rmtree(aside)
        log.info(
            "spool %s: removed map %s (%d frames waiting, %d in dead letter)",
            self.spool_dir,
            map_id,
            pending,
            dead,
        )
        return SpoolRemoval(map_id=map_id, existed=True, pending=pending, dead_letter=dead)

    def clean(self, now: float | None = None) -> int:
        """Remove temporary files of crashed writes (older than ``STALE_TMP_S``) and key records older than
        ``key_ttl_s``; returns how many files went. The API calls it at start."""
        now = time.time() if now is None else now
        removed = 0
        if not self.spool_dir.is_dir():
            return 0
        for d in self.spool_dir.iterdir():
            if d.name.startswith(DELETED) and d.is_dir():  # a removal that a crash cut short
                shutil.rmtree(d, ignore_errors=True)
                removed += 1
                continue
            if not (d.is_dir() and _MAP_ID.match(d.name)):
                continue
            for sub in (d, d / KEYS, d / DEAD_LETTER):
                for p in sub.iterdir() if sub.is_dir() else ():
                    if p.name.startswith(".tmp-"):
                        max_age = STALE_TMP_S
                    elif sub.name == KEYS:
                        max_age = self.key_ttl_s
                    else:
                        continue
                    with contextlib.suppress(FileNotFoundError):
                        if p.is_file() and now - p.stat().st_mtime > max_age:
                            p.unlink()
                            removed += 1
        if removed:
            log.info(
                "spool %s: removed %d stale temporary files and expired key records", self.spool_dir, removed
            )
        return removed


@contextlib.contextmanager
def _locked(d: Path, *, create: bool = True) -> Iterator[bool]:
    """Hold the exclusive lock of map folder ``d`` (made first with ``create``); yields whether ``d`` is there.

    The lock is taken again when ``d`` was removed (``Spool.remove_map``) while this waited for it: a lock held
    on a folder renamed aside would let a frame be written into a folder that no longer exists.
    """
    while True:
        if create:
            d.mkdir(parents=True, exist_ok=True)
        elif not d.is_dir():
            yield False
            return
        try:
            fh = open(d / ".lock", "a+b")  # noqa: SIM115 (closed by the with below; the open may fail alone)
        except FileNotFoundError:  # removed between the mkdir and the open
            continue
        with fh:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
            try:
                if _same_file(fh.fileno(), d / ".lock"):
                    yield True
                    return
            finally:
                fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _same_file(fd: int, path: Path) -> bool:
    try:
        return os.path.samestat(os.fstat(fd), os.stat(path))
    except FileNotFoundError:
        return False


def _read_counter(d: Path) -> int:
    try:
        return int((d / "next_index").read_text().strip())
    except (FileNotFoundError, ValueError):
        return 0


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".tmp-{uuid.uuid4().hex}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _write_counter(d: Path, value: int) -> None:
    _atomic_write(d / "next_index", f"{value}\n".encode())


def _key_path(d: Path, key: str) -> Path:
    return d / KEYS / f"{hashlib.sha256(key.encode()).hexdigest()}.json"


def _read_key(d: Path, key: str) -> dict | None:
    try:
        record = json.loads(_key_path(d, key).read_text())
    except (FileNotFoundError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get("key") == key else None


def _write_key(d: Path, key: str, record: dict) -> None:
    path = _key_path(d, key)
    path.parent.mkdir(exist_ok=True)
    _atomic_write(path, json.dumps(record).encode())


def _frame_digest(frame: Frame) -> str:
    """SHA-256 over what a frame holds (images, calibration, pose, timestamp)."""
    h = hashlib.sha256()
    for arr in (frame.rgb, frame.depth, frame.K, frame.T_world_cam):
        a = np.ascontiguousarray(arr)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    h.update(np.float64(frame.timestamp).tobytes())
    return h.hexdigest()


def _write_frame(d: Path, frame_idx: int, frame: Frame, key: str = "") -> None:
    import io

    buf = io.BytesIO()
    np.savez(
        buf,
        version=np.int64(SPOOL_FORMAT_VERSION),
        index=np.int64(frame_idx),
        idempotency_key=np.str_(key),
        timestamp=np.float64(frame.timestamp),
        rgb=np.ascontiguousarray(frame.rgb, dtype=np.uint8),
        depth=np.ascontiguousarray(frame.depth, dtype=np.float32),
        K=np.asarray(frame.K, dtype=np.float64),
        T_world_cam=np.asarray(frame.T_world_cam, dtype=np.float64),
    )
    _atomic_write(d / f"{frame_idx:010d}.npz", buf.getvalue())


def pending_indices(d: Path) -> list[int]:
    """Indices of the frames waiting in one map's spool directory, ascending."""
    if not d.is_dir():
        return []
    return sorted(int(m.group(1)) for p in d.iterdir() if (m := _FRAME_FILE.match(p.name)))


def _dead_indices(d: Path) -> list[int]:
    dl = d / DEAD_LETTER
    if not dl.is_dir():
        return []
    return sorted(int(m.group(1)) for p in dl.iterdir() if (m := _REASON_FILE.match(p.name)))


def _dead_letters(d: Path) -> list[DeadLetter]:
    out = []
    for i in _dead_indices(d):
        try:
            info = json.loads((d / DEAD_LETTER / f"{i:010d}.json").read_text())
        except (FileNotFoundError, ValueError):
            continue
        out.append(
            DeadLetter(
                map_id=d.name,
                frame_idx=i,
                reason=str(info.get("reason", "")),
                at=float(info.get("at", 0.0)),
                path=d / DEAD_LETTER / f"{i:010d}.npz",
            )
        )
    return out


def _read_key_of(path: Path) -> str:
    """The idempotency key a spooled frame was put with ("" for none or an unreadable file)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return str(z["idempotency_key"]) if "idempotency_key" in z.files else ""
    except (OSError, KeyError, ValueError):
        return ""


def read_frame(path: Path) -> Frame:
    """Load one spooled frame.

    Raises:
        InvalidInput: the file is not a spooled frame of a known format version.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            version = int(z["version"])
            if version != SPOOL_FORMAT_VERSION:
                raise InvalidInput(f"{path}: spool format version {version}; expected {SPOOL_FORMAT_VERSION}")
            return Frame(
                frame_idx=int(z["index"]),
                timestamp=float(z["timestamp"]),
                rgb=z["rgb"],
                depth=z["depth"],
                K=z["K"],
                T_world_cam=z["T_world_cam"],
            )
    except (OSError, KeyError, ValueError) as exc:
        raise InvalidInput(f"{path} is not a readable spooled frame: {exc}") from exc


class SpoolSource:
    """A ``FrameSource`` over one map's spool: frames in index order, removed only when acknowledged.

    With ``follow=True`` iteration waits for new frames (polling every ``poll_s``) and never ends by itself
    unless ``idle_timeout_s`` passes without a new frame; without it, iteration ends at the last frame present.
    """

    def __init__(
        self,
        spool_dir: Path,
        map_id: str,
        *,
        follow: bool = False,
        poll_s: float = 0.2,
        idle_timeout_s: float | None = None,
    ) -> None:
        self.dir = Path(spool_dir) / check_map_id(map_id)
        self.map_id = map_id
        self.dead_lettered = 0
        """Frames this source moved to dead letter (unreadable files and those the worker gave up on)."""
        self.follow = follow
        self.poll_s = poll_s
        self.idle_timeout_s = idle_timeout_s
        if not follow and not self.dir.is_dir():
            raise NotFound(
                f"no spool for map {map_id!r} under {spool_dir}; expected frames ingested through the API"
            )

    def __len__(self) -> int:
        """Frames waiting now."""
        return len(pending_indices(self.dir))

    def __iter__(self) -> Iterator[Frame]:
        last = -1
        idle_since = time.monotonic()
        while True:
            fresh = [i for i in pending_indices(self.dir) if i > last]
            for i in fresh:
                path = self.dir / f"{i:010d}.npz"
                if not path.exists():  # acknowledged meanwhile by another reader
                    continue
                try:
                    frame = read_frame(path)
                except InvalidInput as exc:
                    self.dead_letter(i, str(exc))
                    last = i
                    continue
                last = i
                idle_since = time.monotonic()
                yield frame
            if not self.follow:
                return
            if not fresh:
                if self.idle_timeout_s is not None and time.monotonic() - idle_since > self.idle_timeout_s:
                    return
                time.sleep(self.poll_s)

    def ack(self, frame_idx: int) -> None:
        """Remove frame ``frame_idx`` from the spool; call only after its commit succeeded (idempotent).

        A frame put with an idempotency key has its key record marked ``acked`` first, so that a late retry of
        the same key is still recognised once the frame is gone.
        """
        path = self.dir / f"{frame_idx:010d}.npz"
        key = _read_key_of(path) if path.exists() else ""
        if key:
            record = _read_key(self.dir, key)
            if record is not None and record.get("state") != "acked":
                _write_key(self.dir, key, {**record, "state": "acked"})
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
            _fsync_dir(self.dir)

    def dead_letter(self, frame_idx: int, reason: str) -> Path:
        """Move frame ``frame_idx`` with ``reason`` to the map's dead-letter folder; returns where it went.

        The reason is written first, then the frame moved by a rename (one file system), so a crash in between
        leaves the frame in the spool, where it is read and moved again.
        """
        dl = self.dir / DEAD_LETTER
        dl.mkdir(exist_ok=True)
        info = {"map_id": self.map_id, "index": frame_idx, "reason": reason, "at": time.time()}
        _atomic_write(dl / f"{frame_idx:010d}.json", json.dumps(info, indent=1).encode())
        target = dl / f"{frame_idx:010d}.npz"
        with contextlib.suppress(FileNotFoundError):
            os.replace(self.dir / f"{frame_idx:010d}.npz", target)
            _fsync_dir(dl)
            _fsync_dir(self.dir)
        self.dead_lettered += 1
        log.error("map %s: frame %d moved to dead letter %s: %s", self.map_id, frame_idx, target, reason)
        return target
