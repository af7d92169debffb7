"""Refinement of mask boundaries by depth discontinuities (Section 3.1): a segment must not bleed across a
physical edge, so mask pixels beyond a depth edge from the segment's dominant depth region are dropped.

Before that, *flying pixels* leave every mask: depth sensors mix the two sides of a depth edge into pixels
floating between them (a curtain attached to the object's silhouette that no later stage removes, since it
is connected to the object). A pixel is flying when the depth range of its 3x3 neighbourhood exceeds
``max(flying_abs, flying_rel * z)`` and its own depth is that far from both the nearest and the farthest
neighbour: the near and far sides of a true edge sit at one end of the range and are kept."""

from __future__ import annotations

import cv2
import numpy as np
from jaxtyping import Bool, Float
from pydantic import BaseModel, ConfigDict, Field


class RefineConfig(BaseModel):
    """Options of the depth-edge refinement."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = True
    depth_abs: float = Field(default=0.02, ge=0)
    """Constant part of the discontinuity threshold (metres)."""
    depth_rel: float = Field(default=0.01, ge=0)
    """Quadratic part (metres per square metre of depth): noise of depth sensors grows with depth squared."""
    flying: bool = False
    """Drop flying pixels (module docstring) from every mask before back-projection. Off by default: on
    generated noise-1 sequences (oracle preset, 40 frames, 320x240; voxel-IoU scores, measured before
    ``ssg eval`` scored the seen surface) it raises the perfect-association
    ceiling on seed 13 (F1@0.5 0.557 -> 0.590; seed 11 unchanged, 0.462) but lowers the mapped F1 on seed 13
    (active 0.475 -> 0.379, full 0.483 -> 0.448; seed 11 unchanged): surface thickening by depth noise and
    pose jitter, not the curtains, limits those maps."""
    flying_abs: float = Field(default=0.03, ge=0)
    """Constant floor of the flying-pixel threshold (metres)."""
    flying_rel: float = Field(default=0.03, ge=0)
    """Part of the flying-pixel threshold proportional to depth (3% of z)."""


def flying_pixels(
    depth: Float[np.ndarray, "H W"], flying_abs: float, flying_rel: float
) -> Bool[np.ndarray, "H W"]:
    """Pixels whose depth floats between the near and the far side of their 3x3 neighbourhood.

    With ``t = max(flying_abs, flying_rel * z)``: the neighbourhood's range exceeds ``t`` and the pixel is
    more than ``t`` from its nearest and from its farthest neighbour. Pixels without depth are never
    flying, and are ignored as neighbours.

    Shapes:
        depth: (H, W) -> (H, W) bool
    """
    z = np.nan_to_num(depth.astype(np.float32), nan=0.0)
    valid = z > 0
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(z, kernel, borderType=cv2.BORDER_REPLICATE)
    lo = cv2.erode(np.where(valid, z, np.float32(np.inf)), kernel, borderType=cv2.BORDER_REPLICATE)
    t = np.maximum(flying_abs, flying_rel * z)
    return valid & (hi - lo > t) & (z - lo > t) & (hi - z > t)


def depth_edges(
    depth: Float[np.ndarray, "H W"], depth_abs: float, depth_rel: float
) -> Bool[np.ndarray, "H W"]:
    """Pixels with a 4-neighbour across a depth discontinuity ``|dz| > depth_abs + depth_rel * z**2``.

    Pixels without depth are not edges (they carry no evidence either way).

    Shapes:
        depth: (H, W) -> (H, W) bool
    """
    z = np.nan_to_num(depth.astype(np.float32), nan=0.0)
    valid = z > 0
    edges = np.zeros(z.shape, dtype=bool)
    h, w = z.shape
    for dy, dx in ((0, 1), (1, 0)):
        p, q = z[: h - dy, : w - dx], z[dy:, dx:]
        zz = np.maximum(p, q)
        cut = (np.abs(p - q) > depth_abs + depth_rel * zz * zz) & valid[: h - dy, : w - dx] & valid[dy:, dx:]
        edges[: h - dy, : w - dx] |= cut
        edges[dy:, dx:] |= cut
    return edges


def refine_masks(
    masks: Bool[np.ndarray, "N H W"], depth: Float[np.ndarray, "H W"], config: RefineConfig
) -> Bool[np.ndarray, "N H W"]:
    """Each mask without flying pixels, cut at depth edges, keeping its largest piece (its dominant depth
    region).

    The edge pixels next to the kept piece are given back (a one-pixel dilation inside the original mask):
    an edge marks both sides of a discontinuity, and the near side belongs to the piece. A mask that is all
    edge is left as it is.

    Shapes:
        masks: (N, H, W), depth: (H, W) -> (N, H, W) bool
    """
    if masks.shape[0] == 0:
        return masks
    if config.flying:
        masks = masks & ~flying_pixels(depth, config.flying_abs, config.flying_rel)[None]
    if not config.enabled:
        return masks
    edges = depth_edges(depth, config.depth_abs, config.depth_rel)
    out = masks.copy()
    kernel = np.ones((3, 3), np.uint8)
    for i in range(masks.shape[0]):
        m = masks[i]
        ys, xs = np.nonzero(m.any(axis=1))[0], np.nonzero(m.any(axis=0))[0]
        if ys.size == 0:
            continue
        y0, y1, x0, x1 = ys[0], ys[-1] + 1, xs[0], xs[-1] + 1
        crop = m[y0:y1, x0:x1]
        cut = crop & ~edges[y0:y1, x0:x1]
        if not cut.any():
            continue
        n, lab, stats, _ = cv2.connectedComponentsWithStats(cut.astype(np.uint8), connectivity=4)
        piece = cut if n <= 2 else lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        grown = cv2.dilate(piece.astype(np.uint8), kernel) > 0
        out[i] = False
        out[i, y0:y1, x0:x1] = (grown & crop) | piece
    return out
