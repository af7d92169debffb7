"""The filter bank of the paper (Section 3.1): masks with low confidence, extreme aspect ratio or too few
pixels are discarded before anything else is computed for them."""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Float, Int
from pydantic import BaseModel, ConfigDict, Field

from service.pipeline.protocols import Masks


class FilterConfig(BaseModel):
    """Thresholds of the filter bank."""

    model_config = ConfigDict(extra="forbid")

    min_confidence: float = Field(default=0.3, ge=0, le=1)
    """Masks scored below this by the segmenter are dropped."""
    min_area: float = Field(default=0.0008, ge=0, le=1)
    """Smallest mask, as a fraction of the image area (0.0008: 61 px at 320x240, 246 px at 640x480)."""
    max_aspect: float = Field(default=12.0, ge=1)
    """Largest ratio of the long to the short side of a mask's pixel box."""
    max_area: float = Field(default=1.0, gt=0, le=1)
    """Largest mask, as a fraction of the image area (1: no limit)."""


def pixel_boxes(masks: Bool[np.ndarray, "N H W"]) -> Int[np.ndarray, "N 4"]:
    """(u_min, v_min, u_max, v_max), inclusive, per mask; ``(0, 0, -1, -1)`` for an empty mask.

    Shapes:
        masks: (N, H, W) -> (N, 4) int64
    """
    n = masks.shape[0]
    out = np.tile(np.array([0, 0, -1, -1], dtype=np.int64), (n, 1))
    if n == 0:
        return out
    cols: np.ndarray = np.any(masks, axis=1)
    rows: np.ndarray = np.any(masks, axis=2)
    has: np.ndarray = np.any(cols, axis=1)
    w, h = masks.shape[2], masks.shape[1]
    out[has, 0] = np.argmax(cols[has], axis=1)
    out[has, 2] = w - 1 - np.argmax(cols[has, ::-1], axis=1)
    out[has, 1] = np.argmax(rows[has], axis=1)
    out[has, 3] = h - 1 - np.argmax(rows[has, ::-1], axis=1)
    return out


def filter_bank(masks: Masks, config: FilterConfig) -> Int[np.ndarray, " K"]:
    """Indices of the masks that pass every filter, in their original order.

    Shapes:
        returns (K,) int64
    """
    m = masks.masks
    n = m.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    area = float(m.shape[1] * m.shape[2])
    n_pix = m.reshape(n, -1).sum(axis=1)
    boxes = pixel_boxes(m)
    bw = (boxes[:, 2] - boxes[:, 0] + 1).astype(np.float64)
    bh = (boxes[:, 3] - boxes[:, 1] + 1).astype(np.float64)
    aspect = np.maximum(bw, bh) / np.maximum(np.minimum(bw, bh), 1.0)
    scores: Float[np.ndarray, " N"] = np.asarray(masks.scores, dtype=np.float64)
    ok = (
        (scores >= config.min_confidence)
        & (n_pix > 0)
        & (n_pix >= config.min_area * area)
        & (n_pix <= config.max_area * area)
        & (aspect <= config.max_aspect)
    )
    return np.nonzero(ok)[0].astype(np.int64)
