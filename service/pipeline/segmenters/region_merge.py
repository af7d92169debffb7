"""Merging over-segments of one smooth surface: a region adjacency graph over the geometric segmenter's
components, where two components are adjacent when they face each other across a thin band of colour-edge
pixels only (no missing depth, no depth discontinuity, no concave fold between them), and adjacent
components of similar mean colour are merged, most similar first.

On real frames texture (wood grain, printed pages, JPEG blocks, motion blur) draws colour edges that close
into loops inside one surface; the geometry across such a band says "the same smooth surface" and the
colour on both sides is the same, so the cut was texture, not a boundary. A magazine on a table is flat on
its support too, but its colour differs: it stays apart.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Int


def adjacent_pairs(
    comp: Int[np.ndarray, "h w"], hard: Bool[np.ndarray, "h w"], gap: int
) -> tuple[Int[np.ndarray, "P 2"], Int[np.ndarray, " P"]]:
    """Pairs of components (smaller id first) that face each other horizontally or vertically across at
    most ``gap`` pixels of non-component pixels, none of them ``hard``; with the number of such pixel pairs.

    Shapes:
        comp: (h, w) int (0 = no component), hard: (h, w) -> pairs (P, 2), contacts (P,)
    """
    n = int(comp.max()) + 1
    keys = []
    for axis in (0, 1):
        c = comp if axis == 1 else comp.T
        hd = hard if axis == 1 else hard.T
        w = c.shape[1]
        blocked = np.zeros((c.shape[0], max(w - 1, 0)), bool)
        for r in range(1, gap + 2):
            if r >= w:
                break
            a, b = c[:, : w - r], c[:, r:]
            if r > 1:
                # The pixel just before b joins the band: it must be free (no component) and not hard.
                mid = c[:, r - 1 : w - 1] > 0
                blocked = blocked[:, : w - r] | mid | hd[:, r - 1 : w - 1]
            else:
                blocked = blocked[:, : w - r]
            ok = (a > 0) & (b > 0) & (a != b) & ~blocked
            lo, hi = np.minimum(a[ok], b[ok]), np.maximum(a[ok], b[ok])
            keys.append(lo.astype(np.int64) * n + hi)
    if not keys:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
    uniq, counts = np.unique(np.concatenate(keys), return_counts=True)
    return np.stack([uniq // n, uniq % n], axis=1), counts


def merge_similar(
    comp: Int[np.ndarray, "h w"],
    hard: Bool[np.ndarray, "h w"],
    colour: np.ndarray,
    *,
    gap: int,
    max_delta: float,
    min_contact: int,
) -> Int[np.ndarray, "h w"]:
    """``comp`` with adjacent components (``adjacent_pairs``, at least ``min_contact`` pixel pairs) merged
    while the mean colours of the two merged groups differ by less than ``max_delta`` (Euclidean, in the
    units of ``colour``), most similar pair first; merged components take the smallest id of their group.

    Shapes:
        comp: (h, w) int, hard: (h, w), colour: (h, w, C) -> (h, w) int
    """
    pairs, contacts = adjacent_pairs(comp, hard, gap)
    pairs = pairs[contacts >= min_contact]
    if len(pairs) == 0:
        return comp
    n = int(comp.max()) + 1
    flat = comp.ravel()
    size = np.bincount(flat, minlength=n).astype(np.float64)
    sums = np.stack(
        [np.bincount(flat, weights=colour[..., ch].ravel().astype(np.float64), minlength=n)
         for ch in range(colour.shape[-1])],
        axis=1,
    )  # fmt: skip
    mean = sums / np.maximum(size, 1)[:, None]
    delta = np.linalg.norm(mean[pairs[:, 0]] - mean[pairs[:, 1]], axis=1)
    parent = np.arange(n)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = int(parent[i])
        return i

    for j in np.argsort(delta, kind="stable").tolist():
        if delta[j] >= max_delta:
            break
        a, b = root(int(pairs[j, 0])), root(int(pairs[j, 1]))
        if a == b:
            continue
        # Compare the groups as they are now, not the original components: no drift along a gradient.
        d = np.linalg.norm(sums[a] / size[a] - sums[b] / size[b])
        if d >= max_delta:
            continue
        keep, gone = min(a, b), max(a, b)
        parent[gone] = keep
        sums[keep] += sums[gone]
        size[keep] += size[gone]
    roots = np.array([root(i) for i in range(n)])
    return roots[comp]
