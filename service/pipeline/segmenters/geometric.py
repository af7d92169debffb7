"""The weights-free ``geometric`` segmenter: depth discontinuities, concave surface-normal edges, colour edges.

The InSeg / Voxblox++ family of depth segmentation (Tateno et al. 2015, Furrer et al. 2018), on one image:

1. the depth is median-filtered (noise) on a working image at most ``max_width`` wide (speed);
2. **depth edges**: 4-neighbours whose depths differ by more than ``depth_abs + depth_rel * z**2`` (the
   threshold follows the quadratic axial noise of structured-light sensors) or where one has no depth;
3. **concave normal edges**: normals from the smoothed point map; a neighbour pair is an edge when the
   surface folds *inwards* there, ``(n_q - n_p) . (P_q - P_p) < 0``, by more than ``concave_deg``.
   Convex folds (box edges, the rim of a table) stay connected, concave ones (an object standing on a table,
   the floor meeting a wall) separate, so objects come apart from their support and planar supports
   (floor, table tops, walls) become segments of their own;
4. **colour edges**: Canny on each channel of the blurred CIELAB image (or on grey) with high thresholds
   (flat things on flat supports: pictures on walls, a tray on the floor; touching objects of one
   brightness and different hue), ignored on the large-gradient texture of nothing else;
5. connected components of the non-edge pixels; components under ``min_pixels`` are dropped; optionally
   (``grow_steps``, off by default) edge pixels are given to a neighbouring component of similar depth by
   a few steps of region growing.

Masks are returned at full resolution (nearest-neighbour up-sampling of the labels); the score of a mask is
the fraction of its pixels with valid depth.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
from jaxtyping import Bool, Float, Int
from pydantic import BaseModel, ConfigDict, Field

from service.errors import InvalidInput
from service.pipeline.protocols import Masks
from service.records import Frame


class GeometricConfig(BaseModel):
    """Options of the geometric segmenter (``type: geometric``)."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["geometric"] = "geometric"
    max_width: int = Field(default=320, ge=16)
    """Work on an image at most this wide (integer down-sampling); masks are returned at full size."""
    max_depth: float = Field(default=8.0, gt=0)
    """Depths beyond this (metres) count as invalid."""
    depth_abs: float = Field(default=0.02, ge=0)
    """Constant part of the depth-discontinuity threshold (metres)."""
    depth_rel: float = Field(default=0.01, ge=0)
    """Quadratic part of the depth-discontinuity threshold (metres per square metre of depth)."""
    concave_deg: float = Field(default=25.0, gt=0, lt=180)
    """Minimum angle between the normals of a concave fold that cuts segments (degrees)."""
    fold_deg: float = Field(default=45.0, gt=0, lt=180)
    """Folds sharper than this (convex or concave) suppress colour edges: shading, not a boundary."""
    normal_smooth: int = Field(default=3, ge=1)
    """Box filter (pixels, odd) applied to the depth before normals are taken (noise). 3 rather than 5: a
    10 cm object 2 m away is 10-15 working pixels wide, and a wider filter blurs its concave contact with
    the support away."""
    normal_step: int = Field(default=2, ge=1)
    """Pixel step of the finite differences for normals (working resolution)."""
    colour_edges: bool = True
    """Cut at strong colour edges too."""
    colour_space: Literal["grey", "lab"] = "lab"
    """Where colour edges are found: ``grey`` (luminance only) or ``lab`` (Canny on each CIELAB channel,
    OR-ed: two touching objects of equal brightness but different hue still separate)."""
    canny_low: float = Field(default=30.0, ge=0)
    canny_high: float = Field(default=60.0, ge=0)
    min_pixels: int = Field(default=40, ge=1)
    """Smallest component kept, in working-resolution pixels."""
    grow_steps: int = Field(default=0, ge=0)
    """Region-growing steps that give edge pixels back to a neighbouring component. Off by default: across
    a concave contact the depth is continuous, so every step hands a band of the support to the object
    standing on it (5 steps are 5 cm at 2 m, half of a small object) and the mapper then chains objects to
    their supports; a mask that stops short of its boundary only loses what other views see."""

    def build(self) -> GeometricSegmenter:
        return GeometricSegmenter(self)


class GeometricSegmenter:
    """Segments a frame from its depth and colour alone; see the module docstring."""

    def __init__(self, config: GeometricConfig | None = None) -> None:
        self.config = config or GeometricConfig()

    def segment(self, frame: Frame) -> Masks:
        labels = self.labels(frame)
        n = int(labels.max())
        if n == 0:
            return Masks(masks=np.zeros((0, *labels.shape), dtype=bool), scores=np.zeros(0, np.float32))
        masks = labels[None, :, :] == np.arange(1, n + 1, dtype=labels.dtype)[:, None, None]
        depth = frame.depth
        valid = np.isfinite(depth) & (depth > 0) & (depth <= self.config.max_depth)
        n_pix = masks.sum(axis=(1, 2))
        n_valid = (masks & valid[None]).sum(axis=(1, 2))
        scores = (n_valid / np.maximum(n_pix, 1)).astype(np.float32)
        return Masks(masks=masks, scores=scores)

    def labels(self, frame: Frame) -> Int[np.ndarray, "H W"]:
        """Segment label per full-resolution pixel, 0 = unassigned, 1..N consecutive.

        Shapes:
            returns (H, W) int32.
        """
        cfg = self.config
        h_full, w_full = frame.depth.shape
        if frame.rgb.shape[:2] != (h_full, w_full):
            raise InvalidInput(f"rgb {frame.rgb.shape[:2]} and depth {(h_full, w_full)} sizes differ")
        f = max(1, int(np.ceil(w_full / cfg.max_width)))
        depth = np.nan_to_num(frame.depth[::f, ::f].astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        rgb = np.ascontiguousarray(frame.rgb[::f, ::f])
        h, w = depth.shape
        if h < 3 or w < 3:
            return np.zeros((h_full, w_full), np.int32)
        depth[(depth < 0) | (depth > cfg.max_depth)] = 0.0
        valid = depth > 0
        smooth = _median_depth(depth)
        valid &= smooth > 0
        K = frame.K.astype(np.float64).copy()
        K[:2] /= f
        # The principal point moves with the pixel grid: pixel i of the working image is pixel i*f.
        K[0, 2] = frame.K[0, 2] / f
        K[1, 2] = frame.K[1, 2] / f

        edges = ~valid
        edges |= _depth_edges(smooth, valid, cfg.depth_abs, cfg.depth_rel)
        pts = _point_map(smooth, K)
        k = cfg.normal_smooth | 1
        normals = _normals(_point_map(cv2.blur(smooth, (k, k)), K), valid, cfg.normal_step)
        half = max(1, k // 2)
        concave, _ = _fold_edges(pts, normals, valid, np.cos(np.deg2rad(cfg.concave_deg)), half)
        _, folded = _fold_edges(pts, normals, valid, np.cos(np.deg2rad(cfg.fold_deg)), half)
        edges |= concave
        if cfg.colour_edges:
            if cfg.colour_space == "lab":
                lab_img = cv2.GaussianBlur(cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB), (3, 3), 0)
                colour = np.zeros((h, w), bool)
                for c in range(3):
                    colour |= (
                        cv2.Canny(np.ascontiguousarray(lab_img[:, :, c]), cfg.canny_low, cfg.canny_high) > 0
                    )
            else:
                grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
                grey = cv2.GaussianBlur(grey, (3, 3), 0)
                colour = cv2.Canny(grey, cfg.canny_low, cfg.canny_high) > 0
            # Shading changes at a convex fold (two faces of a box) are not object boundaries.
            folded = cv2.dilate(folded.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            edges |= colour & ~folded

        n, comp, stats, _ = cv2.connectedComponentsWithStats((~edges).astype(np.uint8), connectivity=4)
        keep = np.zeros(n, dtype=bool)
        keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= cfg.min_pixels
        # Label 0 of OpenCV is the edge set; re-index kept components as 1..K.
        remap = np.zeros(n, dtype=np.int32)
        remap[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
        lab = remap[comp]
        lab = _grow(lab, smooth, valid, cfg.grow_steps, cfg.depth_abs, cfg.depth_rel)
        if f > 1:
            lab = np.repeat(np.repeat(lab, f, axis=0), f, axis=1)[:h_full, :w_full]
            if lab.shape != (h_full, w_full):
                lab = np.pad(lab, ((0, h_full - lab.shape[0]), (0, w_full - lab.shape[1])), mode="edge")
        return np.ascontiguousarray(lab)


def _median_depth(depth: Float[np.ndarray, "h w"]) -> Float[np.ndarray, "h w"]:
    """5x5 median of the depth that ignores holes: holes are filled from the median of their neighbours."""
    med = cv2.medianBlur(depth, 5)
    out = depth.copy()
    hole = depth <= 0
    out[hole] = med[hole]
    med2 = cv2.medianBlur(out, 5)
    # Keep measured pixels measured and far from a hole's fill: use the median only where depth exists.
    res = np.where(depth > 0, med2, out)
    # A median that jumped over an edge (more than 10 % away) would invent geometry: keep the raw value.
    jump = (depth > 0) & (np.abs(res - depth) > 0.1 * depth)
    res[jump] = depth[jump]
    return res


def _depth_edges(
    z: Float[np.ndarray, "h w"], valid: Bool[np.ndarray, "h w"], a: float, b: float
) -> Bool[np.ndarray, "h w"]:
    edges = np.zeros_like(valid)
    for dy, dx in ((0, 1), (1, 0)):
        p = z[: z.shape[0] - dy, : z.shape[1] - dx]
        q = z[dy:, dx:]
        zz = np.maximum(p, q)
        cut = np.abs(p - q) > a + b * zz * zz
        cut &= valid[: z.shape[0] - dy, : z.shape[1] - dx] & valid[dy:, dx:]
        edges[: z.shape[0] - dy, : z.shape[1] - dx] |= cut
        edges[dy:, dx:] |= cut
    return edges


def _point_map(z: Float[np.ndarray, "h w"], K: Float[np.ndarray, "3 3"]) -> Float[np.ndarray, "h w 3"]:
    h, w = z.shape
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    x = (u - np.float32(K[0, 2])) * z / np.float32(K[0, 0])
    y = (v - np.float32(K[1, 2])) * z / np.float32(K[1, 1])
    return np.stack([x, y, z], axis=-1)


def _normals(
    pts: Float[np.ndarray, "h w 3"], valid: Bool[np.ndarray, "h w"], k: int
) -> Float[np.ndarray, "h w 3"]:
    """Unit normals facing the camera, from central differences ``k`` pixels apart (zero where undefined)."""
    p = cv2.copyMakeBorder(pts, k, k, k, k, cv2.BORDER_REPLICATE)
    h, w = valid.shape
    du = p[k : k + h, 2 * k :] - p[k : k + h, :w]
    dv = p[2 * k :, k : k + w] - p[:h, k : k + w]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(norm > 0, n / np.maximum(norm, 1e-12), 0.0).astype(np.float32)
    flip = (n * pts).sum(axis=-1) > 0
    n[flip] = -n[flip]
    n[~valid] = 0.0
    return n


def _fold_edges(
    pts: Float[np.ndarray, "h w 3"],
    n: Float[np.ndarray, "h w 3"],
    valid: Bool[np.ndarray, "h w"],
    cos_min: float,
    half: int,
) -> tuple[Bool[np.ndarray, "h w"], Bool[np.ndarray, "h w"]]:
    """(concave folds, all folds) sharper than ``acos(cos_min)`` at each pixel.

    The normals of pixels ``half`` steps before and after a pixel are compared (in four directions):
    smoothed normals turn gradually over a fold, so adjacent pixels would never look folded.
    """
    h, w = valid.shape
    k = half
    pp = cv2.copyMakeBorder(pts, k, k, k, k, cv2.BORDER_REPLICATE)
    nn = cv2.copyMakeBorder(n, k, k, k, k, cv2.BORDER_CONSTANT, value=0)
    vv = cv2.copyMakeBorder(valid.astype(np.uint8), k, k, k, k, cv2.BORDER_CONSTANT, value=0) > 0
    edges = np.zeros_like(valid)
    folds = np.zeros_like(valid)
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = (slice(k - k * dy, k - k * dy + h), slice(k - k * dx, k - k * dx + w))
        b = (slice(k + k * dy, k + k * dy + h), slice(k + k * dx, k + k * dx + w))
        na, nb = nn[a], nn[b]
        bent = ((na * nb).sum(axis=-1) < cos_min) & vv[a] & vv[b]
        concave = ((nb - na) * (pp[b] - pp[a])).sum(axis=-1) < 0
        folds |= bent
        edges |= bent & concave
    return edges & valid, folds & valid


def _grow(
    lab: Int[np.ndarray, "h w"],
    z: Float[np.ndarray, "h w"],
    valid: Bool[np.ndarray, "h w"],
    steps: int,
    a: float,
    b: float,
) -> Int[np.ndarray, "h w"]:
    """Give unlabelled pixels the label of a 4-neighbour of similar depth (or any, for pixels without depth)."""
    lab = lab.copy()
    h, w = lab.shape
    for _ in range(steps):
        free = lab == 0
        if not free.any():
            break
        new = lab.copy()
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            src_y = slice(max(0, dy), h + min(0, dy))
            dst_y = slice(max(0, -dy), h + min(0, -dy))
            src_x = slice(max(0, dx), w + min(0, dx))
            dst_x = slice(max(0, -dx), w + min(0, -dx))
            cand = lab[src_y, src_x]
            zs, zd = z[src_y, src_x], z[dst_y, dst_x]
            zz = np.maximum(zs, zd)
            close = (np.abs(zs - zd) <= a + b * zz * zz) | ~valid[dst_y, dst_x]
            take = (new[dst_y, dst_x] == 0) & free[dst_y, dst_x] & (cand > 0) & close
            new[dst_y, dst_x] = np.where(take, cand, new[dst_y, dst_x])
        lab = new
    return lab
