"""View quality of a segment observation (after Kassab et al. 2024, Section 3.3 of the paper): the weight of
the observation whenever features are accumulated over frames.

    score = s_size * s_centre * s_depth * s_border, each factor in (0, 1]

- ``s_size   = min(1, a / a_ref) ** 0.5``, ``a`` the mask's fraction of the image: bigger is better, up to
  ``a_ref`` (default 5 % of the image);
- ``s_centre = 1 - 0.5 * min(1, r)``, ``r`` the distance of the mask centroid from the image centre over
  the half diagonal: lens distortion and partial views grow towards the border;
- ``s_depth  = 1 / (1 + max(0, z - z_ref) / z_scale)``, ``z`` the median valid depth of the mask: sensor
  noise grows with distance (no valid depth counts as ``max_depth``);
- ``s_border = 1 - 0.15 * k``, ``k`` the number of image borders (0 to 4) the mask touches: a truncated
  object is seen only in part.

The score is positive for any non-empty mask and 1 for a large, central, near, untruncated one.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Float
from pydantic import BaseModel, ConfigDict, Field


class ViewQualityConfig(BaseModel):
    """Constants of the view-quality score."""

    model_config = ConfigDict(extra="forbid")

    area_ref: float = Field(default=0.05, gt=0, le=1)
    depth_ref: float = Field(default=1.0, ge=0)
    depth_scale: float = Field(default=3.0, gt=0)
    max_depth: float = Field(default=10.0, gt=0)
    border_penalty: float = Field(default=0.15, ge=0, lt=0.25)


def view_scores(
    masks: Bool[np.ndarray, "N H W"], depth: Float[np.ndarray, "H W"], config: ViewQualityConfig | None = None
) -> Float[np.ndarray, " N"]:
    """View quality per mask in (0, 1] (formula in the module docstring); 0 for an empty mask.

    Shapes:
        masks: (N, H, W), depth: (H, W) -> (N,) float32
    """
    cfg = config or ViewQualityConfig()
    n, h, w = masks.shape
    out = np.zeros(n, dtype=np.float32)
    if n == 0:
        return out
    z = np.nan_to_num(depth, nan=0.0)
    half_diag = 0.5 * np.hypot(h - 1, w - 1) if (h > 1 or w > 1) else 1.0
    # All masks at once from row and column sums (no per-pixel index lists); only the depth median needs
    # each mask's pixels.
    rows = masks.sum(axis=2, dtype=np.int64)
    cols = masks.sum(axis=1, dtype=np.int64)
    count = rows.sum(axis=1)
    present = np.flatnonzero(count)
    if present.size == 0:
        return out
    rows, cols, c = rows[present], cols[present], count[present].astype(np.float64)
    s_size = np.minimum(1.0, c / (h * w) / cfg.area_ref) ** 0.5
    mv = rows @ np.arange(h, dtype=np.float64) / c
    mu = cols @ np.arange(w, dtype=np.float64) / c
    r = np.hypot(mu - (w - 1) / 2.0, mv - (h - 1) / 2.0) / half_diag
    s_centre = 1.0 - 0.5 * np.minimum(1.0, r)
    zm = np.full(present.size, float(cfg.max_depth))  # no valid depth counts as max_depth
    for j, i in enumerate(present.tolist()):
        zs = z[masks[i]]
        zs = zs[zs > 0]
        if zs.size:
            zm[j] = float(np.median(zs))
    s_depth = 1.0 / (1.0 + np.maximum(0.0, zm - cfg.depth_ref) / cfg.depth_scale)
    k = (rows[:, 0] > 0).astype(np.int64) + (rows[:, -1] > 0) + (cols[:, 0] > 0) + (cols[:, -1] > 0)
    s_border = 1.0 - cfg.border_penalty * k
    out[present] = (s_size * s_centre * s_depth * s_border).astype(np.float32)
    return out
