"""Spatial indexes of the mapper: a box grid for stage-1 candidates and a voxel-block hash for stage-2 neighbours.

Both map a cell to the set of object sequence numbers touching it, so a lookup costs the cells of the query,
never the size of the map.
"""

from __future__ import annotations

import math

import numpy as np


def cell_range(bmin: np.ndarray, bmax: np.ndarray, cell: float) -> tuple[int, int, int, int, int, int]:
    """The grid cells (lowest x, y, z, then highest) a box [bmin, bmax] covers, at cell side ``cell``."""
    lo = [math.floor(float(x) / cell) for x in bmin]
    hi = [math.floor(float(x) / cell) for x in bmax]
    return (lo[0], lo[1], lo[2], hi[0], hi[1], hi[2])


class BoxGrid:
    """Axis-aligned boxes registered in every grid cell they cover."""

    def __init__(self, cell: float) -> None:
        self._cell = cell
        self._cells: dict[tuple[int, int, int], set[int]] = {}
        self._of: dict[int, tuple[int, int, int, int, int, int]] = {}

    def _range(self, bmin: np.ndarray, bmax: np.ndarray) -> tuple[int, int, int, int, int, int]:
        return cell_range(bmin, bmax, self._cell)

    @staticmethod
    def _iter(r: tuple[int, int, int, int, int, int]):
        for i in range(r[0], r[3] + 1):
            for j in range(r[1], r[4] + 1):
                for k in range(r[2], r[5] + 1):
                    yield (i, j, k)

    def insert(self, seq: int, bmin: np.ndarray, bmax: np.ndarray) -> None:
        """Register (or move) object ``seq`` with the box [bmin, bmax]."""
        r = self._range(bmin, bmax)
        old = self._of.get(seq)
        if old == r:
            return
        if old is not None:
            self.remove(seq)
        self._of[seq] = r
        for cell in self._iter(r):
            self._cells.setdefault(cell, set()).add(seq)

    def remove(self, seq: int) -> None:
        """Forget object ``seq`` (no error when absent)."""
        r = self._of.pop(seq, None)
        if r is None:
            return
        for cell in self._iter(r):
            s = self._cells.get(cell)
            if s is not None:
                s.discard(seq)
                if not s:
                    del self._cells[cell]

    def query(self, bmin: np.ndarray, bmax: np.ndarray) -> set[int]:
        """Objects whose registered cells intersect the cells of the box."""
        out: set[int] = set()
        for cell in self._iter(self._range(bmin, bmax)):
            s = self._cells.get(cell)
            if s:
                out |= s
        return out


def _in_sorted(values: np.ndarray, sorted_keys: np.ndarray) -> np.ndarray:
    """Whether each of ``values`` is in the sorted array ``sorted_keys`` (a binary search each)."""
    if sorted_keys.size == 0:
        return np.zeros(values.shape, dtype=bool)
    pos = np.searchsorted(sorted_keys, values)
    return sorted_keys[np.minimum(pos, sorted_keys.size - 1)] == values


class VoxelHash:
    """Voxel blocks (cells of ``block`` voxels per side) -> the objects with a voxel in them."""

    def __init__(self) -> None:
        self._cells: dict[int, set[int]] = {}
        self._of: dict[int, np.ndarray] = {}

    def insert(self, seq: int, blocks: np.ndarray) -> None:
        """Register (or update) object ``seq`` with its sorted unique block keys."""
        old = self._of.get(seq)
        if old is not None:
            if old.shape == blocks.shape and np.array_equal(old, blocks):
                return
            gone = old[~_in_sorted(old, blocks)] if old.size else old
            new = blocks[~_in_sorted(blocks, old)] if blocks.size else blocks
        else:
            gone = np.empty(0, dtype=np.int64)
            new = blocks
        for key in gone.tolist():
            s = self._cells.get(key)
            if s is not None:
                s.discard(seq)
                if not s:
                    del self._cells[key]
        for key in new.tolist():
            self._cells.setdefault(key, set()).add(seq)
        self._of[seq] = blocks

    def remove(self, seq: int) -> None:
        """Forget object ``seq`` (no error when absent)."""
        old = self._of.pop(seq, None)
        if old is None:
            return
        for key in old.tolist():
            s = self._cells.get(key)
            if s is not None:
                s.discard(seq)
                if not s:
                    del self._cells[key]

    def neighbours(self, seq: int) -> set[int]:
        """Objects sharing at least one block with ``seq`` (``seq`` itself excluded)."""
        out: set[int] = set()
        blocks = self._of.get(seq)
        if blocks is None:
            return out
        for key in blocks.tolist():
            s = self._cells.get(key)
            if s:
                out |= s
        out.discard(seq)
        return out


class UnionFind:
    """Disjoint sets over integers; the root of a set is always its smallest member (the oldest object)."""

    def __init__(self) -> None:
        self._parent: dict[int, int] = {}

    def find(self, x: int) -> int:
        p = self._parent.setdefault(x, x)
        if p != x:
            root = self.find(p)
            self._parent[x] = root
            return root
        return x

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return
        lo, hi = (ra, rb) if ra < rb else (rb, ra)
        self._parent[hi] = lo

    def groups(self) -> dict[int, list[int]]:
        """root -> sorted members, for every element seen."""
        out: dict[int, list[int]] = {}
        for x in sorted(self._parent):
            out.setdefault(self.find(x), []).append(x)
        return out
