"""Geometry of object state: packed voxel keys, consistent down-sampling, boxes and the OBB descriptor.

Voxels are kept as sorted ``int64`` keys (21 bits per axis), so that set operations are ``np.union1d`` and
``np.intersect1d`` on flat arrays. A voxel set over its cap is thinned by *consistent hashing*: a cell survives
level ``l`` when the low ``l`` bits of its hash are zero. Every object thins with the same hash, so two capped
objects compared at the higher of their two levels keep exactly the same cells of their common part, and their
overlap is estimated without bias.
"""

# ruff: noqa: F821  (jaxtyping shape strings are not forward references)
from __future__ import annotations

import numpy as np
from jaxtyping import Float, Int

from service.descriptor import box_descriptor as descriptor  # noqa: F401  (the one descriptor)
from service.descriptor import box_descriptors as descriptors  # noqa: F401

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
MAX_LEVEL = 20
_LEVEL_SAMPLE = 64


def pack(voxels: Int[np.ndarray, "M 3"]) -> Int[np.ndarray, "M"]:
    """Sorted unique int64 keys of voxel cells (coordinates within +-2^20 cells).

    Shapes:
        voxels: (M, 3) integer cells -> (K,) int64 keys, K <= M.
    """
    return unique_sorted(pack_raw(voxels))


def pack_raw(voxels: Int[np.ndarray, "M 3"]) -> Int[np.ndarray, "M"]:
    """int64 keys of voxel cells in row order (duplicates kept).

    Shapes:
        voxels: (M, 3) -> (M,) int64.
    """
    v = np.asarray(voxels).reshape(-1, 3)
    out = v[:, 0].astype(np.int64) + _OFFSET
    out <<= 2 * _BITS
    out |= (v[:, 1].astype(np.int64) + _OFFSET) << _BITS
    out |= v[:, 2].astype(np.int64) + _OFFSET
    return out


def unique_sorted(keys: np.ndarray) -> np.ndarray:
    """Sorted unique values of an int64 array (a sort and a mask: faster here than numpy's hashing unique)."""
    if keys.size <= 1:
        return np.asarray(keys, dtype=np.int64).copy()
    if bool(np.all(keys[1:] > keys[:-1])):  # already sorted and unique (voxelised cells usually are)
        return np.asarray(keys, dtype=np.int64).copy()
    a = np.sort(keys)
    keep = np.empty(a.shape[0], dtype=bool)
    keep[0] = True
    np.not_equal(a[1:], a[:-1], out=keep[1:])
    return a[keep]


def union(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Union of two sorted unique key arrays."""
    if a.size == 0:
        return b.copy()
    if b.size == 0:
        return a.copy()
    # Two sorted runs: a stable sort (timsort) merges them in one pass.
    s = np.sort(np.concatenate([a, b]), kind="stable")
    keep = np.empty(s.shape[0], dtype=bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


def union_added(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(union(a, b), the keys of b not in a)`` of two sorted unique key arrays."""
    if a.size == 0:
        return b.copy(), b
    if b.size == 0:
        return a.copy(), b
    # A stable sort of the two runs merges them with a's copy of a shared key first, so a kept (first) key
    # that comes from b is one that a lacks.
    c = np.concatenate([a, b])
    order = np.argsort(c, kind="stable")
    s = c[order]
    keep = np.empty(s.shape[0], dtype=bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    merged = s[keep]
    keep &= order >= a.size
    return merged, s[keep]


def unpack(keys: Int[np.ndarray, "M"]) -> Int[np.ndarray, "M 3"]:
    """Voxel cells (int32) of packed keys, in key order.

    Shapes:
        keys: (M,) int64 -> (M, 3) int32.
    """
    k = np.asarray(keys, dtype=np.int64).reshape(-1)
    out = np.empty((k.shape[0], 3), dtype=np.int32)
    out[:, 0] = ((k >> (2 * _BITS)) & _MASK) - _OFFSET
    out[:, 1] = ((k >> _BITS) & _MASK) - _OFFSET
    out[:, 2] = (k & _MASK) - _OFFSET
    return out


def _mix(keys: np.ndarray) -> np.ndarray:
    # splitmix64 finaliser: a fixed, platform-independent hash, so thinning is the same in every process.
    z = keys.astype(np.uint64)
    with np.errstate(over="ignore"):
        z = (z + np.uint64(0x9E3779B97F4A7C15)) & np.uint64(0xFFFFFFFFFFFFFFFF)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return z


def thin(keys: np.ndarray, level: int) -> np.ndarray:
    """The cells that survive thinning at ``level`` (level 0 keeps everything)."""
    if level <= 0 or keys.size == 0:
        return keys
    mask = np.uint64((1 << level) - 1)
    return keys[(_mix(keys) & mask) == 0]


def level_of(keys: np.ndarray, cap: int) -> int:
    """The thinning level of a stored voxel set, derived from the set alone (so a resumed map agrees).

    A set smaller than a quarter of the cap was never thinned; otherwise its level is the number of low hash
    bits shared by an evenly spaced sample of 64 of its cells (all cells of a level-l set share l bits; a
    sample shares one more only with probability 2^-64). A deterministic function of the set either way.
    """
    if keys.size < max(cap // 4, 1):
        return 0
    sample = keys[:: max(1, keys.size // _LEVEL_SAMPLE)]
    acc = int(np.bitwise_or.reduce(_mix(sample)))
    level = 0
    while level < MAX_LEVEL and not (acc >> level) & 1:
        level += 1
    return level


def cap_keys(keys: np.ndarray, level: int, cap: int) -> tuple[np.ndarray, int]:
    """Thin ``keys`` (already at ``level``) further until at most ``cap`` remain; returns (keys, level)."""
    if keys.size <= cap:
        return keys, level
    h = _mix(keys)  # hashed once; each further level only tests one more bit
    keep = np.ones(keys.size, dtype=bool)
    while level < MAX_LEVEL:
        level += 1
        keep &= (h & np.uint64(1 << (level - 1))) == 0
        if int(np.count_nonzero(keep)) <= cap:
            break
    return keys[keep], level


def overlap(a: np.ndarray, level_a: int, b: np.ndarray, level_b: int) -> float:
    """|A ∩ B| / min(|A|, |B|) of two voxel sets, compared at their common thinning level."""
    lv = max(level_a, level_b)
    if level_a < lv:
        a = thin(a, lv)
    if level_b < lv:
        b = thin(b, lv)
    if a.size == 0 or b.size == 0:
        return 0.0
    inter = np.intersect1d(a, b, assume_unique=True).size
    return inter / min(a.size, b.size)


def box_iou(
    bmin: Float[np.ndarray, "3"],
    bmax: Float[np.ndarray, "3"],
    omin: Float[np.ndarray, "K 3"],
    omax: Float[np.ndarray, "K 3"],
) -> Float[np.ndarray, "K"]:
    """3D IoU of one axis-aligned box against K boxes (``box_iou_pairs`` with the one box repeated).

    Shapes:
        bmin, bmax: (3,); omin, omax: (K, 3) -> (K,).
    """
    k = np.shape(omin)[0]
    return box_iou_pairs(np.broadcast_to(bmin, (k, 3)), np.broadcast_to(bmax, (k, 3)), omin, omax)


def box_iou_pairs(
    amin: Float[np.ndarray, "K 3"],
    amax: Float[np.ndarray, "K 3"],
    bmin: Float[np.ndarray, "K 3"],
    bmax: Float[np.ndarray, "K 3"],
) -> Float[np.ndarray, "K"]:
    """3D IoU of K pairs of axis-aligned boxes, row by row.

    Shapes:
        amin, amax, bmin, bmax: (K, 3) -> (K,).
    """
    lo = np.maximum(amin, bmin)
    hi = np.minimum(amax, bmax)
    inter = np.prod(np.clip(hi - lo, 0.0, None), axis=1)
    va = np.prod(np.clip(amax - amin, 0.0, None), axis=1)
    vb = np.prod(np.clip(bmax - bmin, 0.0, None), axis=1)
    union = va + vb - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def normalise(v: np.ndarray) -> np.ndarray:
    """L2-normalised float32 copy (zero vectors stay zero)."""
    v = np.asarray(v, dtype=np.float32)
    n = float(np.linalg.norm(v))
    return (v / n).astype(np.float32) if n > 0 else v.copy()
