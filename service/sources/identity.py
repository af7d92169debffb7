"""A recording's identity (``records.SourceIdentity``): format, path, a fingerprint of its first frames and
its intrinsics, so that a map refuses frames of another recording under its id."""

from __future__ import annotations

import hashlib
import itertools
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from service.errors import InvalidInput
from service.records import Frame, SourceIdentity

FINGERPRINT_FRAMES = 3
"""How many of a source's first frames its fingerprint covers."""


def fingerprint(frames: Iterable[Frame]) -> str:
    """SHA-256 over the images, depth, pose, intrinsics and timestamp of ``frames``, in order."""
    h = hashlib.sha256()
    for f in frames:
        for arr in (f.rgb, f.depth, f.K, f.T_world_cam):
            a = np.ascontiguousarray(arr)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        h.update(np.float64(f.timestamp).tobytes())
    return h.hexdigest()


def identify(spec: str, frames: Iterable[Frame]) -> SourceIdentity | None:
    """The identity of the source ``spec`` whose frames are ``frames`` (re-iterable: only its first few are read);
    None for the ingest spool (``spool:MAP``), whose frames come from clients, not from one recording.

    Raises:
        InvalidInput: the source has no frames.
    """
    from service.sources import FORMATS, detect_format

    if spec.startswith("spool:"):
        return None
    fmt, sep, rest = spec.partition(":")
    if sep and fmt.lower() in FORMATS:
        fmt, path = fmt.lower(), Path(rest)
    else:
        path = Path(spec)
        fmt = detect_format(path)
    first = list(itertools.islice(iter(frames), FINGERPRINT_FRAMES))
    if not first:
        raise InvalidInput(f"{spec}: the source has no frames")
    K = np.asarray(first[0].K, dtype=np.float64)
    h, w = first[0].rgb.shape[:2]
    return SourceIdentity(
        format=fmt,
        path=str(path.resolve()),
        fingerprint=fingerprint(first),
        intrinsics=(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])),
        size=(int(w), int(h)),
    )
