"""The weights-free ``geometric`` segmenter: depth discontinuities, concave surface-normal edges, colour edges.

The InSeg / Voxblox++ family of depth segmentation (Tateno et al. 2015, Furrer et al. 2018), on one image:

1. the depth is median-filtered (noise) on a working image at most ``max_width`` wide (speed);
2. **depth edges**: 4-neighbours whose depths differ by more than ``depth_abs + depth_rel * z**2`` (the
   threshold follows the quadratic axial noise of structured-light sensors) or where one has no depth;
3. **concave normal edges**: normals from the smoothed point map; a neighbour pair is an edge when the
   surface folds *inwards* there, ``(n_q - n_p) . (P_q - P_p) < 0``, by more than ``concave_deg``.
   With ``depth_noise`` (``auto``: the step of the depth's noise measured on the frame), the smoothing
   widens with depth where the sensor's steps would fold the normals (a Kinect's disparity quantisation),
   and the folds seen through the wider filter are thinned to their crest.
   Convex folds (box edges, the rim of a table) stay connected, concave ones (an object standing on a table,
   the floor meeting a wall) separate, so objects come apart from their support and planar supports
   (floor, table tops, walls) become segments of their own;
4. **colour edges**: Canny on each channel of the blurred CIELAB image (or on grey) with high thresholds
   (flat things on flat supports: pictures on walls, a tray on the floor; touching objects of one
   brightness and different hue), ignored on the large-gradient texture of nothing else;
5. connected components of the non-edge pixels; optionally (``merge_delta``) components that only colour
   edges separate and whose mean colours agree are merged (``region_merge``: texture, not a boundary);
   components under ``min_pixels`` are dropped; optionally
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
from service.pipeline.segmenters.region_merge import merge_similar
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
    depth_noise: float | Literal["auto"] = 0.0
    """Step of the depth's noise after the median filter, as c in ``c * z**2`` metres, or ``auto``: measured
    on each frame (``noise_coefficient``). Normals of a pixel at depth z come from the depth box-filtered
    over ``noise_gain * c * z * f / tan(concave_deg)`` pixels (at least ``normal_smooth``, at most
    ``normal_smooth_max``): the width over which one such step tilts the normal by ``1 / noise_gain`` of the
    fold angle. A Kinect's depth is quantised in disparity (7-Scenes: c = 0.0029, a 1.2 cm step at 2 m), and
    normals over 3 pixels fold at every step; generated and millimetre depth measure c = 0.001 or less and
    keep the 3 pixels up to 6 m. 0: always ``normal_smooth``."""
    noise_gain: float = Field(default=1.0, gt=0)
    normal_smooth_max: int = Field(default=9, ge=1)
    fold_thin: bool = True
    """Where normals are smoothed over more than 3 pixels, keep a fold only where its bend peaks across it
    (non-maximum suppression), widened to 3 pixels: a fold seen through a wide filter is a band that wide."""
    colour_blur: int = Field(default=3, ge=1)
    """Gaussian blur (pixels, odd) of the image before colour edges are found."""
    colour_min_length: int = Field(default=0, ge=0)
    """Colour-edge pieces (8-connected) shorter than this many pixels are dropped (0: keep all)."""
    merge_delta: float = Field(default=0.0, ge=0)
    """Merge adjacent components that only a thin band of colour-edge pixels separates (no missing depth,
    depth discontinuity or concave fold between them) while their mean CIELAB colours differ by less than
    this (CIE76 Delta E; ``region_merge``). 0: off."""
    merge_gap: int = Field(default=3, ge=1)
    """Widest band of edge pixels (working pixels) across which components are adjacent for the merge."""
    merge_contact: int = Field(default=3, ge=1)
    """Fewest pixel pairs facing each other across the band for two components to be adjacent."""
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
        edges, hard = self.edges(smooth, valid, rgb, K)
        lab = self._components(edges, hard, rgb, smooth, valid)
        if f > 1:
            lab = np.repeat(np.repeat(lab, f, axis=0), f, axis=1)[:h_full, :w_full]
            if lab.shape != (h_full, w_full):
                lab = np.pad(lab, ((0, h_full - lab.shape[0]), (0, w_full - lab.shape[1])), mode="edge")
        return np.ascontiguousarray(lab)

    def edges(
        self,
        smooth: Float[np.ndarray, "h w"],
        valid: Bool[np.ndarray, "h w"],
        rgb: np.ndarray,
        K: Float[np.ndarray, "3 3"],
    ) -> tuple[Bool[np.ndarray, "h w"], Bool[np.ndarray, "h w"]]:
        """(the cut set, its geometric part) at working resolution: the cut set is no depth, depth
        discontinuities, concave folds and colour edges; the geometric part all but the colour edges. The
        share of the valid pixels each covers is kept in ``self.debug``."""
        cfg = self.config
        dep = _depth_edges(smooth, valid, cfg.depth_abs, cfg.depth_rel)
        concave, folded = _folds(smooth, valid, K, cfg)
        edges = ~valid | dep | concave
        hard = edges.copy()
        colour = np.zeros_like(valid)
        if cfg.colour_edges:
            colour = _colour_edges(rgb, cfg)
            # Shading changes at a convex fold (two faces of a box) are not object boundaries.
            folded = cv2.dilate(folded.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            colour &= ~folded
            edges |= colour
        n_valid = max(int(valid.sum()), 1)
        self.debug = {
            "depth": float((dep & valid).sum() / n_valid),
            "fold": float((concave & valid).sum() / n_valid),
            "colour": float((colour & valid).sum() / n_valid),
        }
        return edges, hard

    def _components(
        self,
        edges: Bool[np.ndarray, "h w"],
        hard: Bool[np.ndarray, "h w"],
        rgb: np.ndarray,
        smooth: Float[np.ndarray, "h w"],
        valid: Bool[np.ndarray, "h w"],
    ) -> Int[np.ndarray, "h w"]:
        """Connected components of the non-edge pixels, over-segments of one surface merged (``merge_delta``),
        those under ``min_pixels`` dropped, numbered 1..K."""
        cfg = self.config
        n, comp = cv2.connectedComponents((~edges).astype(np.uint8), connectivity=4)
        if cfg.merge_delta > 0 and n > 2:
            lab_f = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
            b = cfg.colour_blur | 1
            lab_f = cv2.GaussianBlur(lab_f, (b, b), 0)
            comp = merge_similar(
                comp, hard, lab_f, gap=cfg.merge_gap, max_delta=cfg.merge_delta, min_contact=cfg.merge_contact
            )
        area = np.bincount(comp.ravel(), minlength=n)
        keep = area >= cfg.min_pixels
        keep[0] = False
        # Label 0 is the edge set; re-index kept components as 1..K.
        remap = np.zeros(n, dtype=np.int32)
        remap[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
        lab = remap[np.asarray(comp, dtype=np.int32)]
        return _grow(lab, smooth, valid, cfg.grow_steps, cfg.depth_abs, cfg.depth_rel)


def _colour_edges(rgb: np.ndarray, cfg: GeometricConfig) -> Bool[np.ndarray, "h w"]:
    """Canny edges of the blurred CIELAB channels (OR-ed) or of grey; pieces shorter than
    ``colour_min_length`` pixels (texture, JPEG blocks) dropped."""
    h, w = rgb.shape[:2]
    b = cfg.colour_blur | 1
    if cfg.colour_space == "lab":
        lab_img = cv2.GaussianBlur(cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB), (b, b), 0)
        colour = np.zeros((h, w), bool)
        for c in range(3):
            colour |= cv2.Canny(np.ascontiguousarray(lab_img[:, :, c]), cfg.canny_low, cfg.canny_high) > 0
    else:
        grey = cv2.GaussianBlur(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), (b, b), 0)
        colour = cv2.Canny(grey, cfg.canny_low, cfg.canny_high) > 0
    if cfg.colour_min_length > 0:
        n, comp, stats, _ = cv2.connectedComponentsWithStats(colour.astype(np.uint8), connectivity=8)
        long = np.zeros(n, bool)
        long[1:] = stats[1:, cv2.CC_STAT_AREA] >= cfg.colour_min_length
        colour = long[np.asarray(comp, dtype=np.int32)]
    return colour


def _folds(
    smooth: Float[np.ndarray, "h w"], valid: Bool[np.ndarray, "h w"], K: np.ndarray, cfg: GeometricConfig
) -> tuple[Bool[np.ndarray, "h w"], Bool[np.ndarray, "h w"]]:
    """(concave folds, all folds sharper than ``fold_deg``), with depth-dependent smoothing when
    ``depth_noise`` > 0: a pixel at depth z takes its normals from depth box-filtered over
    k(z) = noise_gain * c z f / tan(concave_deg) pixels (odd, ``normal_smooth`` .. ``normal_smooth_max``), the
    width over which a quantisation step of c z**2 tilts the normal by 1 / noise_gain of the fold angle."""
    pts = _point_map(smooth, K)
    k0 = cfg.normal_smooth | 1
    c = noise_coefficient(smooth, valid) if cfg.depth_noise == "auto" else float(cfg.depth_noise)
    if c <= 0:
        sizes = [k0]
        which = np.zeros(smooth.shape, np.int32)
    else:
        want = cfg.noise_gain * c * np.maximum(smooth, 1e-3) * K[0, 0] / np.tan(np.deg2rad(cfg.concave_deg))
        top = max(k0, cfg.normal_smooth_max | 1)
        sizes = list(range(k0, top + 1, 2))
        which = np.clip(np.ceil((want - k0) / 2.0), 0, len(sizes) - 1).astype(np.int32)
    concave = np.zeros_like(valid)
    folded = np.zeros_like(valid)
    for i, k in enumerate(sizes):
        sel = which == i
        if not sel.any():
            continue
        blurred = cv2.blur(smooth, (k, k))
        normals = _normals(_point_map(blurred, K), valid, cfg.normal_step)
        half = max(1, k // 2)
        thin = cfg.fold_thin and half > 1
        cc, _ = _fold_edges(pts, normals, valid, np.cos(np.deg2rad(cfg.concave_deg)), half, thin)
        _, ff = _fold_edges(pts, normals, valid, np.cos(np.deg2rad(cfg.fold_deg)), half, thin)
        concave |= cc & sel
        folded |= ff & sel
    return concave, folded


def noise_coefficient(smooth: Float[np.ndarray, "h w"], valid: Bool[np.ndarray, "h w"]) -> float:
    """c of the depth noise left after the median filter, ``|dz| ~ c z**2``: the median over 4-neighbour
    pairs on one surface (valid, |dz| under 2 % of z) with |dz| > 0 of |dz| / z**2. On quantised Kinect
    depth this is the disparity step (about 0.003 per metre); on i.i.d. noise it shrinks with the filter."""
    parts = []
    for dy, dx in ((0, 1), (1, 0)):
        p = smooth[: smooth.shape[0] - dy, : smooth.shape[1] - dx]
        q = smooth[dy:, dx:]
        ok = valid[: smooth.shape[0] - dy, : smooth.shape[1] - dx] & valid[dy:, dx:]
        d = np.abs(p - q)[ok]
        z = np.maximum(p, q)[ok]
        on = (d > 0) & (d < 0.02 * z)
        parts.append(d[on] / (z[on] ** 2))
    allv = np.concatenate(parts)
    return float(np.median(allv)) if allv.size > 100 else 0.0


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
    thin: bool = False,
) -> tuple[Bool[np.ndarray, "h w"], Bool[np.ndarray, "h w"]]:
    """(concave folds, all folds) sharper than ``acos(cos_min)`` at each pixel.

    The normals of pixels ``half`` steps before and after a pixel are compared (in four directions):
    smoothed normals turn gradually over a fold, so adjacent pixels would never look folded. With ``thin``
    a fold is kept only where its bend is largest along the direction compared (Canny's non-maximum
    suppression), then widened to 3 pixels: a fold seen over ``2 * half`` pixels is a band that wide.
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
        cos = (na * nb).sum(axis=-1)
        bent = (cos < cos_min) & vv[a] & vv[b]
        if thin:
            c = cv2.copyMakeBorder(cos, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
            before = c[1 - dy : 1 - dy + h, 1 - dx : 1 - dx + w]
            after = c[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
            bent &= (cos <= before) & (cos <= after)
        concave = ((nb - na) * (pp[b] - pp[a])).sum(axis=-1) < 0
        folds |= bent
        edges |= bent & concave
    if thin:
        kernel = np.ones((3, 3), np.uint8)
        edges = cv2.dilate(edges.astype(np.uint8), kernel) > 0
        folds = cv2.dilate(folds.astype(np.uint8), kernel) > 0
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
