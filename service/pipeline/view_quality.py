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
    z = np.nan_to_num(depth, nan=0.0)
    half_diag = 0.5 * np.hypot(h - 1, w - 1) if (h > 1 or w > 1) else 1.0
    for i in range(n):
        m = masks[i]
        vs, us = np.nonzero(m)
        if vs.size == 0:
            continue
        s_size = min(1.0, vs.size / (h * w) / cfg.area_ref) ** 0.5
        r = np.hypot(us.mean() - (w - 1) / 2.0, vs.mean() - (h - 1) / 2.0) / half_diag
        s_centre = 1.0 - 0.5 * min(1.0, r)
        zs = z[vs, us]
        zs = zs[zs > 0]
        zm = float(np.median(zs)) if zs.size else cfg.max_depth
        s_depth = 1.0 / (1.0 + max(0.0, zm - cfg.depth_ref) / cfg.depth_scale)
        k = int(vs.min() == 0) + int(vs.max() == h - 1) + int(us.min() == 0) + int(us.max() == w - 1)
        s_border = 1.0 - cfg.border_penalty * k
        out[i] = s_size * s_centre * s_depth * s_border
    return out
