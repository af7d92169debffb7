"""Support splitting: things standing on a support that the segmenter left inside the support's mask.

A weights-free segmenter cuts objects from their support at concave folds, but a small object (a few pixels
wide at a few metres, or under depth noise) often keeps no closed fold around it and stays part of the table,
shelf board, tray or floor it stands on; the mapper then grows the support over it. Gravity tells them apart:

1. the pixels of a mask are lifted to the world frame and their height ``up . p`` is histogrammed (1 cm
   bins); a mask whose most common height holds at least ``min_plane_fraction`` of its pixels (within
   ``plane_tol``) contains a horizontal support at that height;
2. the mask's pixels more than ``min_height`` above it form connected components in the image;
3. a component becomes a mask of its own when it is large enough, not taller than ``max_height``, and
   *surrounded* by the support: at least ``surround`` of the pixels in a ring around it are the support
   itself (the mask's pixels at the support's height) or no mask's (the unassigned fold pixels between
   object and support), and at least ``min_plane_ring`` are the support. The side panels and upper boards
   of a shelf rise above its bottom board too, but they meet other masks, the image border or the mask's
   non-horizontal parts, so they stay.

World up is ``up``: by default the map's (``mapping.up``, which ``ssg map`` resolves from the source: +z for
the generated sequences, ScanNet and Replica, ``auto`` for TUM and KinectFusion-style recordings; +z where
nothing sets it); ``"auto"`` estimates it per frame from this frame's masks (``service.mapping.up_axis``: the
normal of the largest near-horizontal planar mask, else the camera's up), so it needs no state across frames.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
from jaxtyping import Bool, Float, Int
from pydantic import BaseModel, ConfigDict, Field


class SupportSplitConfig(BaseModel):
    """Options of the support split (``PipelineConfig.support_split``)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = True
    up: tuple[float, float, float] | Literal["auto"] | None = None
    """World up direction (unit after normalisation), ``"auto"`` (estimated per frame), or ``None``: the map's
    ``mapping.up`` where the worker sets it (``service.worker.build_pipeline``), else +z."""
    min_support_pixels: int = Field(default=300, ge=1)
    """Masks smaller than this are not searched for supports."""
    min_plane_fraction: float = Field(default=0.3, gt=0, le=1)
    """Share of a mask's pixels at its most common height that makes that height a horizontal support."""
    plane_tol: float = Field(default=0.015, gt=0)
    """Half-width (metres) of the support's height band."""
    min_height: float = Field(default=0.02, gt=0)
    """Pixels this far (metres) above the support can belong to an object standing on it."""
    max_height: float = Field(default=0.5, gt=0)
    """Components taller than this (metres) above the support are structure, not objects on it."""
    min_pixels: int = Field(default=20, ge=1)
    """Smallest component that becomes a mask."""
    surround: float = Field(default=0.9, ge=0, le=1)
    """Share of the ring around a component that must be the support's mask or unassigned pixels."""
    surround_by: Literal["plane", "mask"] = "plane"
    """What counts as the support in the ring: its horizontal pixels only, or any pixel of its mask (also the
    back panel of a shelf behind an object in a compartment)."""
    min_plane_ring: float = Field(default=0.1, ge=0, le=1)
    """Share of that ring that must be the support itself (pixels at its height): the upper boards of a
    shelf are surrounded by its side panels and fold pixels, an object on a table by the table top."""
    ring: int = Field(default=3, ge=1)
    """Width (pixels) of that ring."""


def split_supports(
    masks: Bool[np.ndarray, "N H W"],
    depth: Float[np.ndarray, "H W"],
    K: Float[np.ndarray, "3 3"],
    T_world_cam: Float[np.ndarray, "4 4"],
    config: SupportSplitConfig,
) -> tuple[Bool[np.ndarray, "M H W"], Int[np.ndarray, "M"]]:  # noqa: F821 (jaxtyping name)
    """The masks with every object found standing inside a support's mask moved to a mask of its own.

    Returns the masks and, for each, the index of the input mask it comes from. New masks follow their
    support's mask, in image order; a frame with nothing to split comes back as is.

    Shapes:
        masks: (N, H, W) bool; depth: (H, W) metres, 0 = no measurement -> (M, H, W) bool, (M,) int64; M >= N
    """
    same = np.arange(masks.shape[0], dtype=np.int64)
    if not config.enabled or masks.shape[0] == 0:
        return masks, same
    height = _pixel_heights(depth, K, T_world_cam, _up(masks, depth, K, T_world_cam, config))
    valid = depth > 0
    assigned: np.ndarray = np.asarray(masks.any(axis=0))
    out: list[np.ndarray] = []
    parent: list[int] = []
    for i, m in enumerate(masks):
        parts = _split_one(m, height, valid, assigned, config)
        out.extend(parts)
        parent.extend([i] * len(parts))
    if len(out) == masks.shape[0]:
        return masks, same
    return np.stack(out), np.asarray(parent, dtype=np.int64)


def _up(
    masks: Bool[np.ndarray, "N H W"],
    depth: Float[np.ndarray, "H W"],
    K: Float[np.ndarray, "3 3"],
    T_world_cam: Float[np.ndarray, "4 4"],
    config: SupportSplitConfig,
) -> tuple[float, float, float]:
    """The configured up, or with ``"auto"`` this frame's: the largest near-horizontal planar mask's normal."""
    from service.mapping.up_axis import Z_UP, camera_up, estimate_up

    if config.up is None:
        return Z_UP
    if config.up != "auto":
        return config.up
    cam = camera_up(T_world_cam)
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    Kinv = np.linalg.inv(K.astype(np.float64))
    rays = np.stack([u, v, np.ones_like(u)], axis=1).astype(np.float64) @ Kinv.T
    pts = (rays * z[:, None]) @ T_world_cam[:3, :3].astype(np.float64).T + T_world_cam[:3, 3]
    big = [m[v, u] for m in masks if int(m.sum()) >= config.min_support_pixels]
    est = estimate_up((pts[sel] for sel in big), cam)
    up = cam if est is None else est
    return (float(up[0]), float(up[1]), float(up[2]))


def _pixel_heights(
    depth: Float[np.ndarray, "H W"],
    K: Float[np.ndarray, "3 3"],
    T_world_cam: Float[np.ndarray, "4 4"],
    up_axis: tuple[float, float, float],
) -> Float[np.ndarray, "H W"]:
    """Height of every pixel in the world along ``up_axis``: up . (R @ (z * K^-1 [u v 1]) + t)."""
    h, w = depth.shape
    up = np.asarray(up_axis, np.float64)
    up = up / max(float(np.linalg.norm(up)), 1e-12)
    R, t = T_world_cam[:3, :3].astype(np.float64), T_world_cam[:3, 3].astype(np.float64)
    ray_up = np.linalg.inv(K.astype(np.float64)).T @ (R.T @ up)  # up . R K^-1 [u v 1] = [u v 1] . ray_up
    u = np.arange(w, dtype=np.float64)[None, :]
    v = np.arange(h, dtype=np.float64)[:, None]
    return np.asarray(depth * (u * ray_up[0] + v * ray_up[1] + ray_up[2]) + float(up @ t))


def _split_one(
    m: Bool[np.ndarray, "H W"],
    height: Float[np.ndarray, "H W"],
    valid: Bool[np.ndarray, "H W"],
    assigned: Bool[np.ndarray, "H W"],
    config: SupportSplitConfig,
) -> list[np.ndarray]:
    """``[m]`` when ``m`` is no support with objects on it, else ``[support, object, ...]``: the mask less
    the objects found standing inside it, then one mask per object."""
    h, w = m.shape
    r = config.ring
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    if not rows.size:
        return [m]
    # Everything below works in the mask's bounding box plus the ring (masks are small next to a frame).
    Y0, Y1 = max(int(rows[0]) - r, 0), min(int(rows[-1]) + r + 1, h)
    X0, X1 = max(int(cols[0]) - r, 0), min(int(cols[-1]) + r + 1, w)
    mc, hc, ac = m[Y0:Y1, X0:X1], height[Y0:Y1, X0:X1], assigned[Y0:Y1, X0:X1]
    pix = mc & valid[Y0:Y1, X0:X1]
    if int(pix.sum()) < config.min_support_pixels:
        return [m]
    z = hc[pix]
    lo = float(z.min())
    bins = np.floor((z - lo) / 0.01).astype(np.int64)
    mode = int(np.argmax(np.bincount(bins)))
    level = lo + (mode + 0.5) * 0.01
    on_plane = np.abs(z - level) <= config.plane_tol
    if on_plane.mean() < config.min_plane_fraction:
        return [m]
    level = float(np.median(z[on_plane]))
    above = pix & (hc > level + config.min_height)
    plane = pix & (np.abs(hc - level) <= config.plane_tol)
    if not above.any():
        return [m]
    kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    n_comp, comp, stats, _ = cv2.connectedComponentsWithStats(above.astype(np.uint8), connectivity=8)
    support = m.copy()
    found: list[np.ndarray] = []
    for c in range(1, n_comp):
        if stats[c, cv2.CC_STAT_AREA] < config.min_pixels:
            continue
        x0, y0 = int(stats[c, cv2.CC_STAT_LEFT]), int(stats[c, cv2.CC_STAT_TOP])
        x1, y1 = x0 + int(stats[c, cv2.CC_STAT_WIDTH]), y0 + int(stats[c, cv2.CC_STAT_HEIGHT])
        if X0 + x0 < r or Y0 + y0 < r or X0 + x1 > w - r or Y0 + y1 > h - r:
            continue  # cut by the image border: what surrounds it is unknown
        # The component's bounding box plus the ring (inside the crop: the crop has the ring too).
        ys, xs = slice(max(y0 - r, 0), y1 + r), slice(max(x0 - r, 0), x1 + r)
        part = comp[ys, xs] == c
        if float(hc[ys, xs][part].max()) - level > config.max_height:
            continue
        ring = (cv2.dilate(part.astype(np.uint8), kernel) > 0) & ~part
        flat = plane[ys, xs][ring]
        around = mc[ys, xs][ring] if config.surround_by == "mask" else flat
        if flat.mean() < config.min_plane_ring or (around | ~ac[ys, xs][ring]).mean() < config.surround:
            continue
        obj = np.zeros_like(m)
        obj[Y0:Y1, X0:X1][ys, xs] = part
        support &= ~obj
        found.append(obj)
    return [support, *found]
