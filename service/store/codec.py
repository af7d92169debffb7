"""Compact encodings of the arrays the graph stores, and the content hash of a frame delta.

Neo4j properties cannot hold numpy arrays; lists of floats cost 8 bytes a value and are slow to ship. So large
arrays travel and rest as byte arrays with a fixed layout (documented in ``cypher/README.md``):

- voxel cells: little-endian int32 triples (12 bytes a cell); from 64 cells on, the triples are delta-coded
  (each cell minus the one before, int32 wrap-around) and zlib-compressed behind a one-byte tag that names the
  encoding's version, because they are most of a frame's bytes (Bolt, transaction log and store) and
  neighbouring cells differ by small steps: tag ``H`` (written now) holds the deltas as int16 in byte planes
  when every delta fits, tag ``Z`` (the fallback, and every compressed blob written before ``H``) as int32.
  A compressed blob's length is never a multiple of 12, which tells it from the plain layout;
- an object's dense feature: little-endian float32 (bit-exact for rehydration);
- a segment's dense and semantic features: little-endian float16 (history, half the size; lossy).

The object's semantic embedding is a list of floats instead, because the vector index reads only lists.

The content hash of a frame delta (:func:`delta_hash`) is SHA-256 of a canonical uncompressed form, stored as
``"sha256:<hex>"``.
"""

# ruff: noqa: F821  (jaxtyping shape strings are not forward references)
from __future__ import annotations

import hashlib
import struct
import zlib
from typing import Any

import numpy as np
from jaxtyping import Float, Int

from service.errors import InvalidInput
from service.records import FrameDelta

VOXEL_COMPRESS_MIN = 64
"""Voxel arrays of at least this many cells are stored compressed; smaller ones as plain triples."""
_VOXEL_TAG_I32 = b"Z"
"""Compressed layout 1: zlib(level 1) of the int32 row deltas, first row as is."""
_VOXEL_TAG_I16 = b"H"
"""Compressed layout 2: zlib(level 1, RLE) of the first row (int32) and the int16 row deltas in byte planes."""
_I16_MIN, _I16_MAX = -(2**15), 2**15 - 1


def voxels_to_bytes(voxels: Int[np.ndarray, "M 3"]) -> bytes:
    """Encode voxel cells as little-endian int32 triples, delta-coded and zlib-compressed when large.

    The layout (``cypher/README.md``): fewer than ``VOXEL_COMPRESS_MIN`` cells: the plain triples (12 * M
    bytes); otherwise, when every row delta (row i minus row i-1, int32 wrap-around) fits in int16, ``b"H"`` +
    zlib(level 1, strategy RLE) of the first row as little-endian int32 (12 bytes) followed by the deltas'
    (M - 1, 6) little-endian int16 byte matrix stored column by column (six planes: x low bytes, x high bytes,
    y low, y high, z low, z high); when some delta does not fit, ``b"Z"`` + zlib(level 1) of the int32 deltas
    (first row as is). Either tagged form gets one zero byte more when its length would be a multiple of 12.
    Lossless, order kept.

    The int16 byte planes halve zlib's input and put the (mostly constant) high bytes in long runs, which the
    RLE strategy codes in one pass: about half the encoding time of ``b"Z"`` and about 0.6 of its size on the
    cells of real frames.

    Shapes:
        voxels: (M, 3) integer cells -> at most 12 * M + 1 bytes (about a tenth of that for object surfaces).
    """
    arr = np.asarray(voxels)
    if arr.size == 0:
        return b""
    cells = np.ascontiguousarray(arr.reshape(-1, 3), dtype="<i4")
    if cells.shape[0] < VOXEL_COMPRESS_MIN:
        return cells.tobytes()
    deltas = np.subtract(cells[1:], cells[:-1])  # int32 wraps around; the decoder's cumulative sum wraps back
    if deltas.min() >= _I16_MIN and deltas.max() <= _I16_MAX:
        planes = deltas.astype("<i2").view(np.uint8).reshape(-1, 6).T
        z = zlib.compressobj(1, zlib.DEFLATED, 15, 8, zlib.Z_RLE)
        out = _VOXEL_TAG_I16 + z.compress(cells[0].tobytes()) + z.compress(planes.tobytes()) + z.flush()
    else:
        out = _voxels_to_bytes_i32(cells)
    return out + b"\0" if len(out) % 12 == 0 else out


def _voxels_to_bytes_i32(cells: Int[np.ndarray, "M 3"]) -> bytes:
    """Layout ``b"Z"`` (without the pad byte): the int32 row deltas, first row as is, zlib level 1."""
    deltas = cells.copy()
    deltas[1:] -= cells[:-1]  # int32 wraps around, and the cumulative sum in decoding wraps back
    return _VOXEL_TAG_I32 + zlib.compress(deltas.tobytes(), 1)


def voxels_from_bytes(data: bytes | None) -> Int[np.ndarray, "M 3"]:
    """Decode :func:`voxels_to_bytes` (any layout, any version) into a native int32 (M, 3) array (a copy)."""
    if not data:
        return np.zeros((0, 3), dtype=np.int32)
    if len(data) % 12 == 0:
        return np.frombuffer(data, dtype="<i4").reshape(-1, 3).astype(np.int32)
    tag = data[:1]
    if tag not in (_VOXEL_TAG_I16, _VOXEL_TAG_I32):
        raise InvalidInput(
            f"voxel bytes of length {len(data)} are neither int32 triples nor tagged compressed "
            f"(tag {tag!r}, expected {_VOXEL_TAG_I16!r} or {_VOXEL_TAG_I32!r})"
        )
    raw = zlib.decompressobj().decompress(data[1:])  # a trailing pad byte is left as unused data
    if tag == _VOXEL_TAG_I32:
        deltas = np.frombuffer(raw, dtype="<i4").reshape(-1, 3).astype(np.int32)
        return np.cumsum(deltas, axis=0, dtype=np.int32)
    if len(raw) < 12 or (len(raw) - 12) % 6 != 0:
        raise InvalidInput(f"voxel bytes tagged {tag!r} decompress to {len(raw)} bytes, not 12 + 6 * (M - 1)")
    out = np.empty((1 + (len(raw) - 12) // 6, 3), dtype=np.int32)
    out[0] = np.frombuffer(raw, dtype="<i4", count=3)
    planes = np.frombuffer(raw, dtype=np.uint8, offset=12).reshape(6, -1)
    out[1:] = np.ascontiguousarray(planes.T).view("<i2")
    return np.cumsum(out, axis=0, dtype=np.int32, out=out)


def f32_to_bytes(vec: Float[np.ndarray, "D"]) -> bytes:
    """Encode a vector as little-endian float32 bytes (lossless for float32 input)."""
    return np.ascontiguousarray(np.asarray(vec).reshape(-1), dtype="<f4").tobytes()


def f32_from_bytes(data: bytes | None) -> Float[np.ndarray, "D"]:
    """Decode :func:`f32_to_bytes` into a native float32 vector."""
    if not data:
        return np.zeros((0,), dtype=np.float32)
    return np.frombuffer(data, dtype="<f4").astype(np.float32)


def f16_to_bytes(vec: Float[np.ndarray, "D"]) -> bytes:
    """Encode a vector as little-endian float16 bytes (about 3 significant digits; for history)."""
    return np.ascontiguousarray(np.asarray(vec).reshape(-1), dtype="<f2").tobytes()


def f16_from_bytes(data: bytes | None) -> Float[np.ndarray, "D"]:
    """Decode :func:`f16_to_bytes` into a float32 vector."""
    if not data:
        return np.zeros((0,), dtype=np.float32)
    return np.frombuffer(data, dtype="<f2").astype(np.float32)


def floats(vec: Float[np.ndarray, "D"]) -> list[float]:
    """A small vector as a list of Python floats (float32 -> float64 is exact, so it round-trips)."""
    a = np.asarray(vec, dtype=np.float32).reshape(-1)
    # float32 -> float is exact either way; through float64 is faster for long vectors, directly for short ones
    return (a if a.size <= 64 else a.astype(np.float64)).tolist()


HASH_PREFIX = "sha256:"
"""Prefix of a stored delta hash: the kind of hash it is."""


_LEN = struct.Struct("<Q").pack
_INLINE_MAX = 2048
"""Array bytes up to this size are joined with the small fields around them; larger ones go to the hash alone."""
_HEADERS: dict[tuple[str, tuple[int, ...]], bytes] = {}
"""The length-prefixed ``f"{dtype}{shape}"`` text of an array, by (dtype, shape); cleared when it grows large."""


def _text(s: str) -> bytes:
    b = s.encode("utf-8")
    return _LEN(len(b)) + b


def _num(x: float | int | None) -> bytes:
    return _text("None" if x is None else (str(x) if isinstance(x, int) else float(x).hex()))


class _Canonical:
    """Writes the canonical form of a delta into a hash with few ``update`` calls.

    Every field is a length-prefixed UTF-8 text (``<Q`` byte count, then the bytes) and an array is the text
    ``f"{dtype}{shape}"`` followed by its raw bytes in that dtype. Hashing a sequence of ``update`` calls equals
    hashing their concatenation, so the small pieces are collected in a list and fed joined, and an array larger
    than ``_INLINE_MAX`` bytes is fed on its own from its buffer (no copy): the bytes hashed are exactly those of
    one ``update`` per piece.
    """

    __slots__ = ("_h", "parts")

    def __init__(self, h: Any) -> None:
        self._h = h
        self.parts: list[Any] = []

    def array(self, a: Any, dtype: str) -> None:
        arr = np.ascontiguousarray(a if type(a) is np.ndarray else np.asarray(a), dtype=dtype)
        key = (dtype, arr.shape)
        head = _HEADERS.get(key)
        if head is None:
            if len(_HEADERS) >= 4096:
                _HEADERS.clear()
            head = _HEADERS[key] = _text(f"{dtype}{arr.shape}")
        if arr.nbytes <= _INLINE_MAX:
            self.parts += (head, arr)
        else:
            self.parts.append(head)
            self._h.update(b"".join(self.parts))
            self.parts.clear()
            self._h.update(arr)

    def hexdigest(self) -> str:
        self._h.update(b"".join(self.parts))
        self.parts.clear()
        return self._h.hexdigest()


def delta_hash(delta: FrameDelta) -> str:
    """A content hash of everything a delta writes (timings excluded): equal deltas, equal hashes.

    ``"sha256:"`` + the SHA-256 hex digest of the delta's canonical uncompressed form (never of the compressed
    blobs, whose bytes may differ between zlib builds). Arrays are hashed at the precision the store keeps them
    in, so a re-sent delta that decodes to the same stored graph hashes the same.
    """
    return HASH_PREFIX + _digest(delta, hashlib.sha256())


_TAGS = {
    t: _text(t)
    for t in ("frame", "segments", "created", "objects", "merges", "predicates", "predicates_removed")
}
"""The section names of the canonical form, as length-prefixed texts."""


def _digest(delta: FrameDelta, hasher: Any) -> str:
    h = _Canonical(hasher)
    put, array, text, num = h.parts.append, h.array, _text, _num
    fr = delta.frame
    put(_TAGS["frame"])
    for fv in (fr.index, fr.timestamp, fr.width, fr.height):
        put(num(fv))
    array(fr.T_world_cam, "<f8")
    array(fr.K, "<f8")
    put(_TAGS["segments"])
    for s in delta.segments:
        put(text(s.id))
        put(text(s.object_id))
        for a in (s.centroid, s.bbox_min, s.bbox_max, s.descriptor):
            array(a, "<f4")
        put(num(s.n_points))
        put(num(s.view_score))
        put(text(repr(tuple(int(v) for v in s.pixel_box))))
        array(s.dense, "<f2")
        array(s.semantic, "<f2")
        array(np.asarray(s.voxels).reshape(-1, 3), "<i4")
    put(_TAGS["created"])
    for c in delta.created:
        put(text(c))
    put(_TAGS["objects"])
    for o in delta.objects:
        put(text(o.id))
        for v in (o.first_frame, o.last_frame, o.n_obs, o.weight, o.retired_frame):
            put(num(v))
        for a in (o.centroid, o.bbox_min, o.bbox_max, o.descriptor, o.dense, o.semantic):
            array(a, "<f4")
        array(np.asarray(o.voxels).reshape(-1, 3), "<i4")
    put(_TAGS["merges"])
    for m in delta.merges:
        put(text(m.absorbed))
        put(text(m.into))
    put(_TAGS["predicates"])
    for p in delta.predicates:
        put(text(p.subject))
        put(text(p.predicate))
        put(text(p.object))
        put(num(p.score))
        put(text(p.source))
    put(_TAGS["predicates_removed"])
    for t in delta.predicates_removed:
        for part in t:
            put(text(part))
    return h.hexdigest()


class Rows(list):  # type: ignore[type-arg]
    """Query parameter rows with a short ``repr``.

    The Python driver (5.28, ``Bolt5x5.run``) formats every RUN message's parameters for its debug log even when
    debug logging is off; for a frame's 1.7 MB of voxels and features that ``repr`` costs more than the whole
    server-side write. The packer accepts list subclasses, so wrapping the rows removes that cost.
    """

    def __repr__(self) -> str:
        return f"<{len(self)} rows>"
