"""Pooling of cell features inside masks, shared by every encoder.

A mask of the image covers each cell of a coarser feature grid by some fraction; that fraction is the
cell's weight in the mask's descriptor, so a small mask still gets a feature from the cells it touches
and a large one is dominated by the cells it fills.
"""

from __future__ import annotations

import threading

import numpy as np
from jaxtyping import Bool, Float

from service.errors import InvalidInput

# Masks are converted to float in chunks so that 100 full-resolution masks never need 100 x H x W floats.
_CHUNK = 16

# The dense and the vision-language encoder pool the same masks of a frame, usually on the same grid: the
# last coverage is kept, keyed by the identity of the masks array (held, so the identity cannot be reused).
_last_lock = threading.Lock()
_last: tuple[np.ndarray, tuple[int, int], np.ndarray] | None = None


def cell_coverage(masks: Bool[np.ndarray, "N H W"], grid: tuple[int, int]) -> Float[np.ndarray, "N h w"]:
    """Fraction of each feature cell covered by each mask.

    The feature grid is taken to span the whole image; when H (or W) is a multiple of h (or w) the result
    is exact, otherwise cells are the adaptive-average-pooling bins of torch (overlapping by one pixel).

    The result for the last masks array is kept and returned again for the same array and grid (so do not
    modify a masks array in place between pooling calls); it is read-only.

    Args:
        masks: Boolean masks at image resolution.
        grid: (h, w) of the feature map.

    Returns:
        Coverage in [0, 1] per mask and cell (float32).

    Shapes:
        masks: (N, H, W) -> (N, h, w)
    """
    global _last
    if masks.ndim != 3:
        raise InvalidInput(f"masks must have shape (N, H, W), got {masks.shape}")
    with _last_lock:
        if _last is not None and _last[0] is masks and _last[1] == tuple(grid):
            return _last[2]
    coverage = _coverage(masks, (int(grid[0]), int(grid[1])))
    coverage.flags.writeable = False  # shared between callers through the cache
    with _last_lock:
        _last = (masks, (int(grid[0]), int(grid[1])), coverage)
    return coverage


def _coverage(masks: Bool[np.ndarray, "N H W"], grid: tuple[int, int]) -> Float[np.ndarray, "N h w"]:
    n, height, width = masks.shape
    h, w = grid
    if h < 1 or w < 1:
        raise InvalidInput(f"feature grid must be at least 1x1, got {grid}")
    if n == 0:
        return np.zeros((0, h, w), np.float32)
    if height % h == 0 and width % w == 0:
        sy, sx = height // h, width // w
        # Counting with a reshape is exact and several times faster than a float resize.
        counts = masks.reshape(n, h, sy, w, sx).sum(axis=(2, 4), dtype=np.int32)
        return (counts / float(sy * sx)).astype(np.float32)
    import torch
    import torch.nn.functional as F

    out = np.empty((n, h, w), np.float32)
    for start in range(0, n, _CHUNK):
        chunk = torch.from_numpy(np.ascontiguousarray(masks[start : start + _CHUNK])).float()
        out[start : start + _CHUNK] = F.adaptive_avg_pool2d(chunk[:, None], (h, w))[:, 0].numpy()
    return out


def pool_cells(
    features: Float[np.ndarray, "h w C"], coverage: Float[np.ndarray, "N h w"]
) -> tuple[Float[np.ndarray, "N C"], Float[np.ndarray, " N"]]:
    """Coverage-weighted mean of cell features per mask, not normalised.

    Returns:
        (means, total coverage per mask); a mask that covers no cell gets a zero row and total 0.

    Shapes:
        features: (h, w, C), coverage: (N, h, w) -> (N, C), (N,)
    """
    if features.shape[:2] != coverage.shape[1:]:
        raise InvalidInput(
            f"feature grid {features.shape[:2]} does not match coverage grid {coverage.shape[1:]}"
        )
    flat = coverage.reshape(coverage.shape[0], features.shape[0] * features.shape[1]).astype(np.float32)
    total = flat.sum(axis=1)
    sums = flat @ features.reshape(-1, features.shape[-1]).astype(np.float32)
    means = np.divide(sums, total[:, None], out=np.zeros_like(sums), where=total[:, None] > 0)
    return means, total


def l2_normalise(x: Float[np.ndarray, "N C"]) -> Float[np.ndarray, "N C"]:
    """Rows divided by their norm; zero rows stay zero (float32).

    Shapes:
        x: (N, C) -> (N, C)
    """
    norms = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.divide(x, norms, out=np.zeros_like(x, dtype=np.float32), where=norms > 0).astype(np.float32)


def pool_masks(
    features: Float[np.ndarray, "h w C"], masks: Bool[np.ndarray, "N H W"]
) -> Float[np.ndarray, "N C"]:
    """One L2-normalised descriptor per mask: the coverage-weighted mean of the cells it covers.

    This is how the pipeline turns a ``DenseEncoder``'s ``FeatureMap`` into per-segment dense features.
    A mask that covers nothing (all ``False``) gets a zero row.

    Shapes:
        features: (h, w, C), masks: (N, H, W) -> (N, C)
    """
    coverage = cell_coverage(masks, (features.shape[0], features.shape[1]))
    means, _ = pool_cells(features, coverage)
    return l2_normalise(means)


def check_mask_weights(weights: Float[np.ndarray, " N"] | None, n: int) -> None:
    """Validates the optional per-mask weights of ``VisionLanguageEncoder.pool``.

    A positive scale per mask cannot change an L2-normalised per-mask embedding, so the weights (view
    scores) only matter to the caller that accumulates embeddings over frames; they are checked, not used.
    """
    if weights is None:
        return
    w = np.asarray(weights)
    if w.shape != (n,):
        raise InvalidInput(f"weights must have shape ({n},) (one per mask), got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise InvalidInput("weights must be finite and non-negative")
