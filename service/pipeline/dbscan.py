"""DBSCAN in torch as a batched union-find over all segments of a frame at once (Section 3.2 of the paper).

The algorithm, all of it vectorised so that it runs unchanged on CPU and CUDA:

1. **Neighbours on a voxel grid.** Points are binned into cells of side ``eps`` keyed by
   ``(segment, cx, cy, cz)``; a point's ``eps``-neighbours lie in its own cell or one of the 26 around it.
   Cells are sorted by key, and for each cell the 13 "forward" neighbour cells plus itself are looked up
   with ``searchsorted``. Candidate pairs are expanded per cell pair and tested in chunks, so memory stays
   bounded by ``chunk_pairs`` however large a segment is (no N x N distance matrix). Because the segment id
   is part of the key, neighbours never cross segments: a batch is exactly a set of independent runs.
2. **Core points**: at least ``min_points`` points (the point itself included) within distance ``<= eps``,
   as in scikit-learn and open3d.
3. **Union-find** on the core-core edges: hook the larger root onto the smaller one with ``scatter_reduce``
   (``amin``), then pointer jumping until every point points at its root; edges inside one tree are dropped
   each round, and rounds repeat until no edge joins two trees. The root of a cluster is its smallest core index.
4. **Border points** (not core, with a core neighbour) take the smallest root among their core neighbours.

Since roots are the smallest core index of each cluster, labels relabelled in increasing root order are
*identical* to scikit-learn's (which numbers clusters in the order of their first core point and gives a
border point to the first cluster that reaches it, i.e. the one with the smallest first core point), not
only equal up to a permutation.
"""

from __future__ import annotations

from typing import Literal

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor

from service.errors import InvalidInput

# The 13 forward offsets of the 26-neighbourhood (lexicographically positive), plus (0, 0, 0) first.
_OFFSETS = [(0, 0, 0)] + [
    (dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) > (0, 0, 0)
]


def dbscan(
    points: Float[Tensor, "N 3"],
    eps: float,
    min_points: int,
    segment_ids: Int[Tensor, " N"] | None = None,
    chunk_pairs: int = 4_000_000,
    neighbours: Literal["auto", "grid", "kdtree"] = "auto",
) -> Int[Tensor, " N"]:
    """Cluster points with DBSCAN, independently per segment, in one batched pass.

    Args:
        points: Coordinates; float32 or float64 (distances are compared in this dtype).
        eps: Neighbourhood radius; two points are neighbours when their distance is ``<= eps``.
        min_points: Neighbours (the point itself included) that make a point a core point.
        segment_ids: Segment of each point (any non-negative integers); ``None`` means one segment.
        chunk_pairs: Upper bound on candidate pairs tested at once (memory bound).
        neighbours: How the radius graph is built: ``grid`` (torch, any device), ``kdtree`` (scipy's
            cKDTree, CPU only: torch has no spatial index, and the C tree is 3-5x faster than the grid on a
            CPU), ``auto`` (``kdtree`` on CPU, ``grid`` elsewhere). Both give exactly the same pairs.

    Returns:
        Cluster label per point, ``-1`` for noise. Labels are consecutive from 0 over the whole batch, in
        increasing order of each cluster's smallest core-point index.

    Shapes:
        points: (N, 3); segment_ids: (N,); returns (N,) int64 on the device of ``points``.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise InvalidInput(f"dbscan expects points of shape (N, 3), got {tuple(points.shape)}")
    if not eps > 0:
        raise InvalidInput(f"dbscan eps must be > 0, got {eps}")
    if min_points < 1:
        raise InvalidInput(f"dbscan min_points must be >= 1, got {min_points}")
    n = points.shape[0]
    device = points.device
    if n == 0:
        return torch.empty(0, dtype=torch.long, device=device)
    if not torch.isfinite(points).all():
        raise InvalidInput("dbscan expects finite coordinates; drop NaN/inf points first")
    if segment_ids is None:
        segment_ids = torch.zeros(n, dtype=torch.long, device=device)
    elif segment_ids.shape != (n,):
        raise InvalidInput(f"segment_ids must have shape ({n},), got {tuple(segment_ids.shape)}")
    segment_ids = segment_ids.to(device=device, dtype=torch.long)
    if segment_ids.min() < 0:
        raise InvalidInput("segment_ids must be non-negative")

    if neighbours == "auto":
        neighbours = "kdtree" if device.type == "cpu" else "grid"
    if neighbours == "kdtree":
        src, dst = radius_pairs_kdtree(points, eps, segment_ids)
    elif neighbours == "grid":
        src, dst = radius_pairs(points, eps, segment_ids, chunk_pairs)
    else:
        raise InvalidInput(f"dbscan neighbours must be auto, grid or kdtree, got {neighbours!r}")
    counts = torch.ones(n, dtype=torch.long, device=device)
    counts.index_add_(0, src, torch.ones_like(src))
    counts.index_add_(0, dst, torch.ones_like(dst))
    core = counts >= min_points

    both = core[src] & core[dst]
    parent = _union_find(n, src[both], dst[both], device)

    labels = torch.full((n,), -1, dtype=torch.long, device=device)
    labels[core] = parent[core]
    # Border points: either end of a core/non-core edge may be the core one.
    big = torch.iinfo(torch.long).max
    border = torch.full((n,), big, dtype=torch.long, device=device)
    s_core, d_core = core[src], core[dst]
    m1 = s_core & ~d_core
    border.scatter_reduce_(0, dst[m1], parent[src[m1]], reduce="amin")
    m2 = d_core & ~s_core
    border.scatter_reduce_(0, src[m2], parent[dst[m2]], reduce="amin")
    is_border = ~core & (border != big)
    labels[is_border] = border[is_border]

    clustered = labels >= 0
    if clustered.any():
        _, inverse = torch.unique(labels[clustered], return_inverse=True)
        labels[clustered] = inverse
    return labels


def radius_pairs(
    points: Float[Tensor, "N 3"],
    eps: float,
    segment_ids: Int[Tensor, " N"],
    chunk_pairs: int = 4_000_000,
) -> tuple[Int[Tensor, " E"], Int[Tensor, " E"]]:
    """All unordered pairs ``(i, j)``, ``i != j``, of the same segment with distance ``<= eps``, each once.

    Shapes:
        points: (N, 3); segment_ids: (N,); returns two (E,) int64 tensors of point indices.
    """
    device = points.device
    cells = torch.floor(points / eps).to(torch.long)
    cells = cells - cells.min(dim=0).values + 1  # room for the -1 offset
    dims = cells.max(dim=0).values + 2
    n_seg = int(segment_ids.max()) + 1
    total = float(n_seg) * float(dims[0]) * float(dims[1]) * float(dims[2])
    if total >= 2**62:
        raise InvalidInput(
            f"dbscan grid too large ({total:.3g} cells): eps={eps} is tiny for the extent of the points"
        )
    sx, sy, sz = int(dims[0]), int(dims[1]), int(dims[2])
    keys = ((segment_ids * sx + cells[:, 0]) * sy + cells[:, 1]) * sz + cells[:, 2]
    order = torch.argsort(keys)
    sorted_keys = keys[order]
    uniq, counts = torch.unique_consecutive(sorted_keys, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts

    pts = points[order]
    eps_t = torch.tensor(eps, dtype=points.dtype, device=device)
    src_out: list[Tensor] = []
    dst_out: list[Tensor] = []
    for off in _OFFSETS:
        delta = (off[0] * sy + off[1]) * sz + off[2]
        target = uniq + delta
        pos = torch.searchsorted(uniq, target).clamp_max(uniq.numel() - 1)
        hit = uniq[pos] == target
        ca = torch.nonzero(hit).squeeze(1)
        cb = pos[hit]
        if ca.numel() == 0:
            continue
        na, nb = counts[ca], counts[cb]
        if off == (0, 0, 0):
            keep = na > 1
            ca, cb, na, nb = ca[keep], cb[keep], na[keep], nb[keep]
        sizes = na * nb
        # Cell pairs in chunks whose expanded candidate pairs stay under chunk_pairs.
        csum = torch.cumsum(sizes, 0)
        lo = 0
        n_pairs = ca.numel()
        while lo < n_pairs:
            base = int(csum[lo - 1]) if lo > 0 else 0
            hi = int(torch.searchsorted(csum, torch.tensor(base + chunk_pairs, device=device), right=True))
            hi = max(hi, lo + 1)
            s, e = _expand(starts[ca[lo:hi]], na[lo:hi], starts[cb[lo:hi]], nb[lo:hi], sizes[lo:hi])
            if off == (0, 0, 0):
                tri = s < e
                s, e = s[tri], e[tri]
            d = torch.linalg.vector_norm(pts[s] - pts[e], dim=1)
            close = d <= eps_t
            src_out.append(s[close])
            dst_out.append(e[close])
            lo = hi
    if not src_out:
        empty = torch.empty(0, dtype=torch.long, device=device)
        return empty, empty
    return order[torch.cat(src_out)], order[torch.cat(dst_out)]


def radius_pairs_kdtree(
    points: Float[Tensor, "N 3"], eps: float, segment_ids: Int[Tensor, " N"]
) -> tuple[Int[Tensor, " E"], Int[Tensor, " E"]]:
    """The pairs of ``radius_pairs`` from scipy's cKDTree (CPU), one tree per segment.

    Shapes:
        points: (N, 3); segment_ids: (N,); returns two (E,) int64 tensors on the device of ``points``.
    """
    import numpy as np
    from scipy.spatial import cKDTree

    p = points.detach().cpu().numpy()
    seg = segment_ids.detach().cpu().numpy()
    order = np.argsort(seg, kind="stable")
    starts = np.searchsorted(seg[order], np.unique(seg))
    ends = np.append(starts[1:], len(seg))
    out = []
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        idx = order[a:b]
        if len(idx) < 2:
            continue
        pairs = cKDTree(p[idx], balanced_tree=False, compact_nodes=False).query_pairs(
            eps, output_type="ndarray"
        )
        out.append(idx[pairs])
    if not out:
        empty = torch.empty(0, dtype=torch.long, device=points.device)
        return empty, empty
    t = torch.from_numpy(np.concatenate(out).astype(np.int64)).to(points.device)
    return t[:, 0].contiguous(), t[:, 1].contiguous()


def _expand(
    start_a: Tensor, n_a: Tensor, start_b: Tensor, n_b: Tensor, sizes: Tensor
) -> tuple[Tensor, Tensor]:
    """Every (a, b) point pair of each cell pair, as sorted-order indices."""
    rep = torch.repeat_interleave(torch.arange(sizes.numel(), device=sizes.device), sizes)
    offsets = torch.cumsum(sizes, 0) - sizes
    k = torch.arange(rep.numel(), device=sizes.device) - offsets[rep]
    nb = n_b[rep]
    return start_a[rep] + torch.div(k, nb, rounding_mode="floor"), start_b[rep] + k % nb


def _union_find(n: int, src: Tensor, dst: Tensor, device: torch.device) -> Int[Tensor, " N"]:
    """Roots of the connected components of the graph (n nodes, edges src-dst); root = smallest index."""
    parent = torch.arange(n, dtype=torch.long, device=device)
    if src.numel() == 0:
        return parent
    # First round without the gathers: every node is its own root, so the roots are the edge ends.
    parent.scatter_reduce_(0, torch.maximum(src, dst), torch.minimum(src, dst), reduce="amin")
    parent = _compress(parent)
    while src.numel() > 0:
        pu, pv = parent[src], parent[dst]
        joins = pu != pv
        if not bool(joins.any()):
            break
        src, dst, pu, pv = src[joins], dst[joins], pu[joins], pv[joins]
        # Hook roots: parent[x] <= x always holds, so the forest stays acyclic and the root is the minimum.
        parent.scatter_reduce_(0, torch.maximum(pu, pv), torch.minimum(pu, pv), reduce="amin")
        parent = _compress(parent)
    return parent


def _compress(parent: Tensor) -> Tensor:
    """Pointer jumping until every node points at its root."""
    while True:
        grand = parent[parent]
        if torch.equal(grand, parent):
            return parent
        parent = grand


def keep_largest_clusters(
    labels: Int[Tensor, " N"],
    segment_ids: Int[Tensor, " N"],
    min_ratio: float = 0.3,
) -> Bool[Tensor, " N"]:
    """Points to keep per segment: those of its largest cluster and of clusters at least ``min_ratio`` its size.

    This is the flying-pixel filter of the paper: noise and small detached clusters are dropped.

    Shapes:
        labels, segment_ids: (N,); returns (N,) bool.
    """
    n = labels.numel()
    if n == 0:
        return torch.zeros(0, dtype=torch.bool, device=labels.device)
    clustered = labels >= 0
    if not bool(clustered.any()):
        return clustered
    n_labels = int(labels.max()) + 1
    sizes = torch.zeros(n_labels, dtype=torch.long, device=labels.device)
    sizes.index_add_(0, labels[clustered], torch.ones_like(labels[clustered]))
    seg = segment_ids.to(torch.long)
    # Every cluster lies in one segment: record it, then the biggest cluster size per segment.
    cluster_seg = torch.zeros(n_labels, dtype=torch.long, device=labels.device)
    cluster_seg[labels[clustered]] = seg[clustered]
    seg_max = torch.zeros(int(seg.max()) + 1, dtype=torch.long, device=labels.device)
    seg_max.scatter_reduce_(0, cluster_seg, sizes, reduce="amax")
    good = sizes.to(torch.float64) >= min_ratio * seg_max[cluster_seg].to(torch.float64)
    good &= sizes > 0
    keep = torch.zeros(n, dtype=torch.bool, device=labels.device)
    keep[clustered] = good[labels[clustered]]
    return keep
