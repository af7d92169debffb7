"""Compact encodings of the arrays the graph stores, and the content hash of a frame delta.

Neo4j properties cannot hold numpy arrays; lists of floats cost 8 bytes a value and are slow to ship. So large
arrays travel and rest as byte arrays with a fixed layout (documented in ``cypher/README.md``):

- voxel cells: behind one header byte, raw int32 triples for small arrays, else delta-coded (each cell minus
  the one before, int32 wrap-around) in byte planes and zlib-compressed, the header naming the deltas' width
  (2 bytes when all fit, else 4), because they are most of a frame's bytes (Bolt, transaction log and store)
  and neighbouring cells differ by small steps;
- an object's working state but its id and cells (``state_to_bytes``): named fields, vectors as little-endian
  float32 (bit-exact for rehydration, and decoded with ``frombuffer`` instead of a Python float per value);
- a segment's dense and semantic features: little-endian float16 (history, half the size; lossy).

The object's semantic embedding is also stored as a list of floats, because the vector index and Cypher read only
lists.

The content hash of a frame delta (:func:`delta_hash`) is SHA-256 of a canonical uncompressed form, stored as
``"sha256:<hex>"``.
"""

# ruff: noqa: F821  (jaxtyping shape strings are not forward references)
from __future__ import annotations

import hashlib
import math
import struct
import zlib
from collections.abc import Sequence
from typing import Any

import numpy as np
from jaxtyping import Float, Int

from service.errors import InvalidInput
from service.records import FrameDelta

VOXEL_COMPRESS_MIN = 64
"""Voxel arrays of at least this many cells are delta-coded and compressed; smaller ones are stored raw (setting
up a zlib stream and the byte planes costs about 30 us, more than a small array saves)."""
VOXEL_RAW = 0
"""Header byte of the raw form: the little-endian int32 triples follow as they are."""
VOXEL_WIDTHS = (2, 4)
"""Header bytes of the compressed form: the bytes per delta component."""
_I16_MIN, _I16_MAX = -(2**15), 2**15 - 1


def voxels_to_bytes(voxels: Int[np.ndarray, "M 3"]) -> bytes:
    """Encode voxel cells, lossless and in order, behind one header byte that names the form.

    The layout (``cypher/README.md``, "Voxel bytes"): no cells: ``b""``. Fewer than ``VOXEL_COMPRESS_MIN``
    cells: byte 0, then the little-endian int32 triples. Otherwise one byte ``w``, the bytes per delta component
    (2 when every row delta, row i minus row i-1 with int32 wrap-around, fits in int16, else 4), then zlib
    (level 1, strategy RLE) of row 0 as little-endian int32 (12 bytes) followed by the (M - 1, 3) deltas as
    little-endian int{8w}, stored by byte plane: the (M - 1, 3w) byte matrix written column by column (x's
    lowest bytes first, ..., z's highest bytes last).

    Neighbouring cells of a surface differ by small steps, so the high planes are long constant runs, which the
    RLE strategy codes in one pass: about a tenth of the raw triples' size on the cells of real frames.

    Shapes:
        voxels: (M, 3) integer cells -> at most 12 * M + 1 bytes (about a tenth of that for object surfaces).
    """
    arr = np.asarray(voxels)
    if arr.size == 0:
        return b""
    cells = np.ascontiguousarray(arr.reshape(-1, 3), dtype="<i4")
    if cells.shape[0] < VOXEL_COMPRESS_MIN:
        return bytes((VOXEL_RAW,)) + cells.tobytes()
    deltas = np.subtract(cells[1:], cells[:-1])  # int32 wraps around; the decoder's cumulative sum wraps back
    width = 2 if deltas.min() >= _I16_MIN and deltas.max() <= _I16_MAX else 4
    planes = deltas.astype(f"<i{width}").view(np.uint8).reshape(-1, 3 * width).T
    z = zlib.compressobj(1, zlib.DEFLATED, 15, 8, zlib.Z_RLE)
    return bytes((width,)) + z.compress(cells[0].tobytes()) + z.compress(planes.tobytes()) + z.flush()


def voxels_from_bytes(data: bytes | None) -> Int[np.ndarray, "M 3"]:
    """Decode :func:`voxels_to_bytes` into a native int32 (M, 3) array (a copy).

    Raises:
        InvalidInput: the bytes are not of that layout.
    """
    if not data:
        return np.zeros((0, 3), dtype=np.int32)
    head = data[0]
    if head == VOXEL_RAW and (len(data) - 1) % 12 == 0:
        return np.frombuffer(data, dtype="<i4", offset=1).reshape(-1, 3).astype(np.int32)
    if head not in VOXEL_WIDTHS:
        raise InvalidInput(
            f"voxel bytes of length {len(data)} start with {head}: neither the raw form ({VOXEL_RAW}, then 12 "
            f"bytes a cell) nor a delta width in {VOXEL_WIDTHS} (maps of an older schema must be rebuilt)"
        )
    try:
        raw = zlib.decompress(data[1:])
    except zlib.error as exc:
        raise InvalidInput(f"voxel bytes of length {len(data)} do not hold a zlib stream: {exc}") from None
    row = 3 * head
    if len(raw) < 12 or (len(raw) - 12) % row != 0:
        raise InvalidInput(
            f"voxel bytes of width {head} decompress to {len(raw)} bytes, not 12 + {row} * (M - 1)"
        )
    out = np.empty((1 + (len(raw) - 12) // row, 3), dtype=np.int32)
    out[0] = np.frombuffer(raw, dtype="<i4", count=3)
    planes = np.frombuffer(raw, dtype=np.uint8, offset=12).reshape(row, -1)
    out[1:] = np.ascontiguousarray(planes.T).view(f"<i{head}")
    return np.cumsum(out, axis=0, dtype=np.int32, out=out)


STATE_MAGIC = b"OS1"
"""First bytes of an object's packed working state (``state_to_bytes``), naming the layout."""
_STATE_DTYPES = ("<f4", "<f8", "<i4", "<i8")
"""Array element types of the packed state, by their code (the index)."""
_NATIVE = tuple(np.dtype(d).newbyteorder("=") for d in _STATE_DTYPES)
_NONE, _INT, _FLOAT, _STR, _ARRAY, _INTS = range(6)
_B2 = struct.Struct("<BB")
_H = struct.Struct("<H")
_I = struct.Struct("<I")
_Q = struct.Struct("<q")
_D = struct.Struct("<d")
_Field = tuple[str, int, int, int, int, tuple[int, ...]]
"""A field of a parsed head: its name, kind, offset in the values, size in bytes, dtype code and shape."""
_LAYOUTS: dict[bytes, list[_Field]] = {}
"""Parsed heads of packed states, by their bytes (every object of a map has the same head): per field its name,
kind, offset in the values, size in bytes, dtype code and shape."""


def state_to_bytes(fields: Sequence[tuple[str, Any]]) -> bytes:
    """Pack named values (an object's working state, ``rows.state_bytes``) into one byte string.

    The layout (``cypher/README.md``, "State bytes"): ``STATE_MAGIC``, the head's length (``<H``), the head, then
    the values one after the other. The head has per field a byte with the length of its ASCII name, the name, a
    byte naming its kind and what the kind needs to size its value: none (0; no value), int (1; an ``<q``), float
    (2; an ``<d``), text (3, ``<I`` byte count; UTF-8), array (4, a dtype code of ``_STATE_DTYPES``, the number
    of dimensions, ``<I`` per dimension; the little-endian elements in C order), or a tuple of ints or of
    equal-length tuples of ints (5, as an array of ``<i8``; decoded back to tuples). Arrays keep their dtype (float32
    as float32: bit-exact). The objects of a map share one head, so a reader parses it once. A value of any
    other type is refused, so a new field cannot be written in a form it would not read back as.

    Raises:
        InvalidInput: a value of another type, or a name that is not ASCII of at most 255 bytes.
    """
    head: list[bytes] = []
    values: list[bytes] = []
    for name, v in fields:
        key = name.encode("ascii")
        head.append(bytes((len(key),)) + key)
        if v is None:
            head.append(b"\x00")
        elif isinstance(v, (bool, np.bool_)):
            raise InvalidInput(f"state field {name!r}: a bool has no packed form (store it as an int)")
        elif isinstance(v, (int, np.integer)):
            head.append(b"\x01")
            values.append(_Q.pack(int(v)))
        elif isinstance(v, (float, np.floating)):
            head.append(b"\x02")
            values.append(_D.pack(float(v)))
        elif isinstance(v, str):
            b = v.encode("utf-8")
            head.append(b"\x03" + _I.pack(len(b)))
            values.append(b)
        elif isinstance(v, np.ndarray):
            code = _array_code(name, v)
            a = np.ascontiguousarray(v, dtype=_STATE_DTYPES[code])
            head.append(bytes((_ARRAY, code, a.ndim)) + b"".join(_I.pack(n) for n in a.shape))
            values.append(a.tobytes())
        elif isinstance(v, tuple):
            a = np.asarray(v) if v else np.zeros(0, dtype="<i8")
            if a.dtype.kind not in "iu" or a.ndim > 2:
                raise InvalidInput(
                    f"state field {name!r}: a tuple must hold ints or equal-length tuples of ints"
                )
            a = a.astype("<i8")
            head.append(bytes((_INTS, 3, a.ndim)) + b"".join(_I.pack(n) for n in a.shape))
            values.append(a.tobytes())
        else:
            raise InvalidInput(f"state field {name!r}: {type(v).__name__} has no packed form")
    h = b"".join(head)
    return STATE_MAGIC + _H.pack(len(h)) + h + b"".join(values)


def _array_code(name: str, v: np.ndarray) -> int:
    for code, dt in enumerate(_STATE_DTYPES):
        if v.dtype.kind == np.dtype(dt).kind and v.dtype.itemsize == np.dtype(dt).itemsize:
            return code
    raise InvalidInput(
        f"state field {name!r}: arrays of {v.dtype} have no packed form (one of {_STATE_DTYPES})"
    )


def _layout(head: bytes) -> list[_Field]:
    """Parse a head of ``state_to_bytes`` (raises ``struct.error``, ``IndexError``, ... when it is malformed)."""
    out: list[_Field] = []
    at = offset = 0
    while at < len(head):
        n = head[at]
        name = head[at + 1 : at + 1 + n].decode("ascii")
        at += 1 + n
        kind = head[at]
        at += 1
        code, size = 0, 0
        shape: tuple[int, ...] = ()
        if kind in (_INT, _FLOAT):
            size = 8
        elif kind == _STR:
            (size,) = _I.unpack_from(head, at)
            at += 4
        elif kind in (_ARRAY, _INTS):
            code, ndim = _B2.unpack_from(head, at)
            shape = struct.unpack_from(f"<{ndim}I", head, at + 2)
            at += 2 + 4 * ndim
            size = math.prod(shape) * _NATIVE[code].itemsize
        elif kind != _NONE:
            raise ValueError(f"field {name!r} of unknown kind {kind}")
        out.append((name, kind, offset, size, code, shape))
        offset += size
    return out


def state_from_bytes(data: bytes) -> dict[str, Any]:
    """The named values of :func:`state_to_bytes` (arrays as writable native copies, tuples as tuples).

    Raises:
        InvalidInput: the bytes are not of that layout.
    """
    if not data.startswith(STATE_MAGIC) or len(data) < 5:
        raise InvalidInput(f"state bytes of length {len(data)} do not start with {STATE_MAGIC!r} and a head")
    (n,) = _H.unpack_from(data, 3)
    head = data[5 : 5 + n]
    layout = _LAYOUTS.get(head)
    if layout is None:
        try:
            layout = _layout(head)
        except (struct.error, ValueError, IndexError, UnicodeDecodeError) as exc:
            raise InvalidInput(f"state bytes of length {len(data)}: a malformed head ({exc})") from None
        if len(_LAYOUTS) >= 256:
            _LAYOUTS.clear()
        _LAYOUTS[head] = layout
    base = 5 + n
    end = base + (layout[-1][2] + layout[-1][3] if layout else 0)
    if len(head) != n or end != len(data):
        raise InvalidInput(f"state bytes of length {len(data)}: the head describes {end}")
    out: dict[str, Any] = {}
    for name, kind, offset, size, code, shape in layout:
        at = base + offset
        if kind == _ARRAY:
            dt = _NATIVE[code]
            out[name] = np.frombuffer(data, dt, size // dt.itemsize, at).reshape(shape).copy()
        elif kind == _INT:
            out[name] = _Q.unpack_from(data, at)[0]
        elif kind == _FLOAT:
            out[name] = _D.unpack_from(data, at)[0]
        elif kind == _NONE:
            out[name] = None
        elif kind == _STR:
            try:
                out[name] = data[at : at + size].decode("utf-8")
            except UnicodeDecodeError as exc:
                raise InvalidInput(f"state bytes: field {name!r} is not UTF-8 ({exc})") from None
        else:
            a = np.frombuffer(data, "<i8", size // 8, at).reshape(shape).tolist()
            out[name] = tuple(tuple(r) for r in a) if len(shape) == 2 else tuple(a)
    return out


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

    def __init__(self, h: hashlib._Hash) -> None:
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
            self._h.update(arr.data)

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


def _digest(delta: FrameDelta, hasher: hashlib._Hash) -> str:
    h = _Canonical(hasher)
    put, array, text, num = h.parts.append, h.array, _text, _num
    fr = delta.frame
    put(_TAGS["frame"])
    for fv in (fr.frame_idx, fr.timestamp, fr.width, fr.height):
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
        if o.retired_reason is not None:  # why it was retired (a state without one hashes as before)
            put(text(o.retired_reason))
        if o.observed is not None:  # the kept observation runs (a state without them hashes as before)
            put(text(",".join(str(int(v)) for run in o.observed for v in run)))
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
