"""The durable ingest spool: frames accepted by the API wait here until the worker has committed them.

Layout: ``<spool_dir>/<map_id>/`` holds one ``<index:010d>.npz`` per accepted frame (arrays only, loaded with
``allow_pickle=False``), a ``.lock`` file and a ``next_index`` file. A frame is written to a temporary file,
fsynced, renamed into place and its directory fsynced, so a crash of the API leaves either the whole frame or
nothing; the index is assigned under an exclusive ``flock`` on ``.lock`` so that concurrent API processes never
hand out the same index. The worker reads frames in index order with :class:`SpoolSource` and calls
:meth:`SpoolSource.ack` only after the frame's transaction committed, so a crash of the worker loses nothing:
unacknowledged frames are read again on restart (the store's commit is idempotent per frame index).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.errors import InvalidInput, NotFound, Overloaded
from service.records import Frame

MAP_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$"
"""Map ids the spool accepts: they name a directory, so no separators and no leading dot."""
_MAP_ID = re.compile(MAP_ID_PATTERN)
_FRAME_FILE = re.compile(r"^(\d{10})\.npz$")
SPOOL_FORMAT_VERSION = 1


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


@dataclass(frozen=True)
class SpoolStatus:
    """Frames waiting per map (accepted, not yet acknowledged by the worker)."""

    pending: tuple[tuple[str, int], ...]
    """(map id, frames waiting), sorted by map id."""

    @property
    def total(self) -> int:
        return sum(n for _, n in self.pending)


class Spool:
    """Writer side of the spool (the API), bounded by ``max_frames`` waiting frames over all maps."""

    def __init__(self, spool_dir: Path, max_frames: int = 256, retry_after_s: float = 2.0) -> None:
        self.spool_dir = Path(spool_dir)
        self.max_frames = max_frames
        self.retry_after_s = retry_after_s

    def map_dir(self, map_id: str) -> Path:
        return self.spool_dir / check_map_id(map_id)

    def status(self) -> SpoolStatus:
        """Frames waiting per map."""
        if not self.spool_dir.is_dir():
            return SpoolStatus(pending=())
        out = []
        for d in sorted(self.spool_dir.iterdir()):
            if d.is_dir() and _MAP_ID.match(d.name):
                out.append((d.name, len(pending_indices(d))))
        return SpoolStatus(pending=tuple(out))

    def put(self, map_id: str, frame: Frame, *, min_index: int = 0) -> int:
        """Store ``frame`` durably and return the index it was given (its own ``index`` is ignored).

        Indices increase per map and are never reused, also after the worker acknowledged and removed frames;
        ``min_index`` lifts the next index above frames the map already has in the store.

        Raises:
            Overloaded: ``max_frames`` frames are already waiting (``retry_after_s`` says when to retry).
            InvalidInput: the map id is not valid.
        """
        d = self.map_dir(map_id)
        d.mkdir(parents=True, exist_ok=True)
        with _locked(d):
            waiting = self.status().total
            if waiting >= self.max_frames:
                raise Overloaded(
                    f"the ingest spool is full ({waiting} frames waiting, limit {self.max_frames}); "
                    f"retry after {self.retry_after_s:g} s, when the worker has committed some",
                    retry_after_s=self.retry_after_s,
                )
            existing = pending_indices(d)
            counter = _read_counter(d)
            frame_idx = max(counter, min_index, (existing[-1] + 1) if existing else 0)
            _write_frame(d, frame_idx, frame)
            _write_counter(d, frame_idx + 1)
        return frame_idx


@contextlib.contextmanager
def _locked(d: Path) -> Iterator[None]:
    with open(d / ".lock", "a+b") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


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


def _write_frame(d: Path, frame_idx: int, frame: Frame) -> None:
    import io

    buf = io.BytesIO()
    np.savez(
        buf,
        version=np.int64(SPOOL_FORMAT_VERSION),
        index=np.int64(frame_idx),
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
                frame = read_frame(path)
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
        """Remove frame ``index`` from the spool; call only after its commit succeeded (idempotent)."""
        path = self.dir / f"{frame_idx:010d}.npz"
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
            _fsync_dir(self.dir)
