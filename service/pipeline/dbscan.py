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

The pipeline's flying-pixel filter uses ``cell_dbscan`` instead: the same steps on the occupied cells of side
``eps`` (weighted by their points, 26-neighbourhood), whose neighbours are integer offsets found by one
``searchsorted`` per offset (``lattice_dbscan``, exactly sklearn's DBSCAN of integer points with
``sample_weight``). It never splits what point DBSCAN at ``eps`` joins and is ~7x cheaper than open3d's
``cluster_dbscan`` on the 113k pre-voxelized points of a 640x480 frame (``ssg bench pipeline``).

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


def _check_points(caller: str, points: torch.Tensor) -> None:
    if points.ndim != 2 or points.shape[1] != 3:
        raise InvalidInput(f"{caller} expects points of shape (N, 3), got {tuple(points.shape)}")


def _checked_segment_ids(caller: str, points: torch.Tensor, segment_ids: torch.Tensor | None) -> torch.Tensor:
    """Finite, non-empty ``points`` and their segment ids as int64 on their device (all zeros when ``None``).

    Raises:
        InvalidInput: non-finite coordinates, or segment ids not of shape (N,) or negative.
    """
    n = points.shape[0]
    if not torch.isfinite(points).all():
        raise InvalidInput(f"{caller} expects finite coordinates; drop NaN/inf points first")
    if segment_ids is None:
        return torch.zeros(n, dtype=torch.long, device=points.device)
    if segment_ids.shape != (n,):
        raise InvalidInput(f"segment_ids must have shape ({n},), got {tuple(segment_ids.shape)}")
    seg = segment_ids.to(device=points.device, dtype=torch.long)
    if seg.min() < 0:
        raise InvalidInput("segment_ids must be non-negative")
    return seg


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
    _check_points("dbscan", points)
    if not eps > 0:
        raise InvalidInput(f"dbscan eps must be > 0, got {eps}")
    if min_points < 1:
        raise InvalidInput(f"dbscan min_points must be >= 1, got {min_points}")
    n = points.shape[0]
    device = points.device
    if n == 0:
        return torch.empty(0, dtype=torch.long, device=device)
    segment_ids = _checked_segment_ids("dbscan", points, segment_ids)

    if neighbours == "auto":
        neighbours = "kdtree" if device.type == "cpu" else "grid"
    if neighbours == "kdtree":
        src, dst = radius_pairs_kdtree(points, eps, segment_ids)
    elif neighbours == "grid":
        src, dst = radius_pairs(points, eps, segment_ids, chunk_pairs)
    else:
        raise InvalidInput(f"dbscan neighbours must be auto, grid or kdtree, got {neighbours!r}")
    return _labels_from_pairs(n, src, dst, min_points, None)


def _labels_from_pairs(
    n: int, src: Tensor, dst: Tensor, min_points: float, weights: Tensor | None
) -> Int[Tensor, " N"]:
    """DBSCAN labels from the radius graph (each unordered pair once): cores, union-find, borders."""
    device = src.device
    if weights is None:
        counts = torch.ones(n, dtype=torch.long, device=device)
        counts.index_add_(0, src, torch.ones_like(src))
        counts.index_add_(0, dst, torch.ones_like(dst))
    else:
        # sklearn's sample_weight: a point is core when the weights in its neighbourhood (itself included)
        # sum to at least min_samples.
        counts = weights.clone()
        counts.index_add_(0, src, weights[dst])
        counts.index_add_(0, dst, weights[src])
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


def lattice_offsets(radius: float) -> list[tuple[int, int, int]]:
    """The forward half (lexicographically positive) of the integer offsets ``d`` with ``|d| <= radius``."""
    r = int(radius)
    r2 = radius * radius
    return [
        (dx, dy, dz)
        for dx in range(-r, r + 1)
        for dy in range(-r, r + 1)
        for dz in range(-r, r + 1)
        if (dx, dy, dz) > (0, 0, 0) and dx * dx + dy * dy + dz * dz <= r2
    ]


def lattice_dbscan(
    cells: Int[Tensor, "N 3"],
    radius: float,
    min_points: float,
    segment_ids: Int[Tensor, " N"] | None = None,
    weights: Float[Tensor, " N"] | None = None,
) -> Int[Tensor, " N"]:
    """DBSCAN of distinct integer lattice points (voxel cells), independently per segment, without a tree.

    Because the points are integers, the ``radius``-neighbours of a cell are the cell plus one of the few
    integer offsets inside the ball (``lattice_offsets``: 3 forward offsets for radius 1, 13 for sqrt(3), 16
    for 2, 40 for 2.5). Cells are keyed by ``(segment, x, y, z)`` as one int64, sorted once, and each forward
    offset is one vectorised ``searchsorted`` over all cells of all segments; the pairs then go through the
    same core / union-find / border steps as ``dbscan``. The result is exactly scikit-learn's
    ``DBSCAN(eps=radius, min_samples=min_points).fit(cells, sample_weight=weights)`` per segment, labels
    numbered as in ``dbscan``.

    Args:
        cells: Distinct integer cells within each segment (a duplicate ``(segment, cell)`` is an error).
        radius: Neighbourhood radius in cells (``<= radius`` is a neighbour).
        min_points: Weight (the point's own included) that makes a core point.
        segment_ids: Segment of each cell; ``None`` means one segment.
        weights: Weight of each cell (e.g. the number of points it stands for); ``None`` means 1 each.

    Shapes:
        cells: (N, 3) integer; segment_ids, weights: (N,); returns (N,) int64 on the device of ``cells``.
    """
    if cells.ndim != 2 or cells.shape[1] != 3:
        raise InvalidInput(f"lattice_dbscan expects cells of shape (N, 3), got {tuple(cells.shape)}")
    if cells.dtype.is_floating_point or cells.dtype == torch.bool:
        raise InvalidInput(f"lattice_dbscan expects integer cells, got {cells.dtype}")
    if not radius >= 1:
        raise InvalidInput(f"lattice_dbscan radius must be >= 1 cell, got {radius}")
    if not min_points > 0:
        raise InvalidInput(f"lattice_dbscan min_points must be > 0, got {min_points}")
    n = cells.shape[0]
    device = cells.device
    if n == 0:
        return torch.empty(0, dtype=torch.long, device=device)
    if segment_ids is None:
        segment_ids = torch.zeros(n, dtype=torch.long, device=device)
    elif segment_ids.shape != (n,):
        raise InvalidInput(f"segment_ids must have shape ({n},), got {tuple(segment_ids.shape)}")
    seg = segment_ids.to(device=device, dtype=torch.long)
    if seg.min() < 0:
        raise InvalidInput("segment_ids must be non-negative")
    if weights is not None:
        if weights.shape != (n,):
            raise InvalidInput(f"weights must have shape ({n},), got {tuple(weights.shape)}")
        weights = weights.to(device=device, dtype=torch.float64)
        if not bool((weights > 0).all()):
            raise InvalidInput("lattice_dbscan weights must be positive")
    r = int(radius)
    c = cells.to(torch.long)
    c = c - c.min(dim=0).values + r  # room for the negative offsets
    dims = c.max(dim=0).values + r + 1
    sx, sy, sz = int(dims[0]), int(dims[1]), int(dims[2])
    if float(int(seg.max()) + 1) * sx * sy * sz >= 2**62:
        raise InvalidInput("lattice_dbscan grid too large for int64 keys; the cells span too far")
    keys = ((seg * sx + c[:, 0]) * sy + c[:, 1]) * sz + c[:, 2]
    deltas = [(dx * sy + dy) * sz + dz for dx, dy, dz in lattice_offsets(radius)]
    if device.type == "cpu":
        src, dst = _lattice_pairs_numpy(keys, deltas)
    else:
        src, dst = _lattice_pairs_torch(keys, deltas)
    return _labels_from_pairs(n, src, dst, min_points, weights)


NEIGHBOURHOOD_26 = 1.75
"""A lattice radius whose ball holds exactly the 26-neighbourhood (sqrt(3) <= 1.75 < 2)."""


def cell_dbscan(
    points: Float[Tensor, "N 3"],
    cell: float,
    min_points: int,
    segment_ids: Int[Tensor, " N"] | None = None,
    radius: float = NEIGHBOURHOOD_26,
) -> Int[Tensor, " N"]:
    """DBSCAN of the occupied cells of side ``cell`` (weighted by their points), labels given back per point.

    The flying-pixel filter of the pipeline at a fraction of the cost of point DBSCAN: points are binned into
    cells of side ``cell`` (the DBSCAN ``eps``), each occupied ``(segment, cell)`` becomes one lattice point
    weighing its number of points, and ``lattice_dbscan`` clusters those with the 26-neighbourhood. A cell is
    core when it and its 26 neighbours hold at least ``min_points`` points. Two points closer than ``cell``
    lie in the same or adjacent cells, so whatever chain of core points point DBSCAN at ``eps = cell`` joins,
    this joins too (it never splits a surface that point DBSCAN keeps whole); a gap of more than two cells
    always separates.

    Shapes:
        points: (N, 3); segment_ids: (N,); returns (N,) int64, -1 for noise.
    """
    _check_points("cell_dbscan", points)
    if not cell > 0:
        raise InvalidInput(f"cell_dbscan cell must be > 0, got {cell}")
    n = points.shape[0]
    device = points.device
    if n == 0:
        return torch.empty(0, dtype=torch.long, device=device)
    seg = _checked_segment_ids("cell_dbscan", points, segment_ids)
    c = torch.floor(points / cell).to(torch.long)
    c = c - c.min(dim=0).values
    dims = c.max(dim=0).values + 1
    sx, sy, sz = int(dims[0]), int(dims[1]), int(dims[2])
    if float(int(seg.max()) + 1) * sx * sy * sz >= 2**62:
        raise InvalidInput(f"cell_dbscan grid too large for cell={cell} over these points")
    key = ((seg * sx + c[:, 0]) * sy + c[:, 1]) * sz + c[:, 2]
    uniq, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
    cz = uniq % sz
    cy = torch.div(uniq, sz, rounding_mode="floor") % sy
    cx = torch.div(uniq, sz * sy, rounding_mode="floor") % sx
    useg = torch.div(uniq, sz * sy * sx, rounding_mode="floor")
    labels = lattice_dbscan(
        torch.stack([cx, cy, cz], dim=1), radius, min_points, useg, weights=counts.to(torch.float64)
    )
    return labels[inverse]


def _lattice_pairs_torch(keys: Tensor, deltas: list[int]) -> tuple[Tensor, Tensor]:
    sorted_keys, order = torch.sort(keys)
    n = keys.numel()
    if n > 1 and bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
        raise InvalidInput("lattice_dbscan expects distinct cells per segment; merge duplicates into weights")
    src_out: list[Tensor] = []
    dst_out: list[Tensor] = []
    for delta in deltas:
        target = sorted_keys + delta
        pos = torch.searchsorted(sorted_keys, target).clamp_max_(n - 1)
        hit = sorted_keys[pos] == target
        src_out.append(order[hit])
        dst_out.append(order[pos[hit]])
    empty = torch.empty(0, dtype=torch.long, device=keys.device)
    return (torch.cat(src_out) if src_out else empty), (torch.cat(dst_out) if dst_out else empty)


def _lattice_pairs_numpy(keys: Tensor, deltas: list[int]) -> tuple[Tensor, Tensor]:
    """The CPU path of the lattice lookups: numpy's sort and searchsorted of sorted queries are about twice
    as fast as torch's on CPU (SIMD sort, cache-friendly binary search)."""
    import numpy as np

    k = keys.numpy()
    order = np.argsort(k)
    sk = k[order]
    n = sk.size
    if n > 1 and bool((sk[1:] == sk[:-1]).any()):
        raise InvalidInput("lattice_dbscan expects distinct cells per segment; merge duplicates into weights")
    src_out = []
    dst_out = []
    for delta in deltas:
        target = sk + delta
        pos = np.searchsorted(sk, target)
        np.minimum(pos, n - 1, out=pos)
        hit = np.flatnonzero(sk[pos] == target)
        src_out.append(order[hit])
        dst_out.append(order[pos[hit]])
    if not src_out:
        empty = torch.empty(0, dtype=torch.long)
        return empty, empty
    return torch.from_numpy(np.concatenate(src_out)), torch.from_numpy(np.concatenate(dst_out))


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
