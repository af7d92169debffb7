"""The geometric segmenter on real-sensor depth and colour, from hand-made frames: Kinect-style quantised,
noisy depth (disparity steps of ``Q`` in 1/z, the 7-Scenes frames' 0.0029 per metre), textured, JPEG-compressed
colour; the noise estimate, the region merge, and colour registered onto depth through the depth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from service.pipeline.segmenters import GeometricConfig, GeometricSegmenter
from service.pipeline.segmenters.geometric import noise_coefficient
from service.pipeline.segmenters.region_merge import adjacent_pairs, merge_similar
from service.records import Frame
from service.sources import open_source
from service.sources.files import register_colour_by_depth

Q = 0.0029
"""Kinect v1 disparity quantum in inverse depth (1/m): a step of Q * z**2 metres at depth z."""
H, W, F = 480, 640, 585.0
K = np.array([[F, 0, 320.0], [0, F, 240.0], [0, 0, 1]])


AUTO = GeometricConfig(depth_noise="auto")
"""Normals smoothed over a width set by the depth noise measured on each frame."""


def kinect(z: np.ndarray, rng: np.random.Generator, sigma: float = 1.4e-3) -> np.ndarray:
    """Depth as a Kinect v1 measures it: quantised in inverse depth, with axial noise ``sigma * z**2``."""
    ok = np.isfinite(z) & (z > 0)
    out = np.zeros_like(z, dtype=np.float32)
    noisy = z[ok] + rng.normal(0.0, 1.0, int(ok.sum())) * sigma * z[ok] ** 2
    out[ok] = 1.0 / (np.round(1.0 / (noisy * Q)) * Q)
    return out


def jpeg(rgb: np.ndarray, rng: np.random.Generator, texture: float = 6.0) -> np.ndarray:
    """Colour with pixel noise (sensor, texture) and JPEG blocks at quality 75."""
    noisy = np.clip(rgb.astype(np.float32) + rng.normal(0.0, texture, rgb.shape), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", noisy[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 75])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1].copy()


def render(boxes: list[tuple[float, float, float, float, float]], height: float, pitch_deg: float):
    """Ray-cast a plane z_w = 0 and axis-aligned boxes (x0, x1, y0, y1, top) standing on it, seen from a
    camera ``height`` m above the plane looking along +y_w, pitched down by ``pitch_deg``.

    Returns:
        (depth (H, W) metres, instance ids (H, W): 1 plane, 2.. the boxes, normals (H, W, 3) world)
    """
    t = np.deg2rad(pitch_deg)
    right, fwd, down = (
        np.array([1.0, 0, 0]),
        np.array([0, np.cos(t), -np.sin(t)]),
        np.array([0, -np.sin(t), -np.cos(t)]),
    )
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d = ((u - 320) / F)[..., None] * right + ((v - 240) / F)[..., None] * down + fwd  # z_cam = 1 per unit t
    o = np.array([0.0, 0.0, height])
    depth = np.full((H, W), np.inf)
    inst = np.zeros((H, W), np.int32)
    normal = np.zeros((H, W, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        tp = -o[2] / d[..., 2]
    hit = (tp > 0) & np.isfinite(tp)
    depth[hit], inst[hit], normal[hit] = tp[hit], 1, (0, 0, 1)
    for i, (x0, x1, y0, y1, top) in enumerate(boxes):
        lo, hi = np.array([x0, y0, 0.0]), np.array([x1, y1, top])
        with np.errstate(divide="ignore", invalid="ignore"):
            ta, tb = (lo - o) / d, (hi - o) / d
        tmin, tmax = np.minimum(ta, tb), np.maximum(ta, tb)
        near, far = tmin.max(axis=-1), tmax.min(axis=-1)
        face = tmin.argmax(axis=-1)
        take = (near <= far) & (near > 0) & (near < depth)
        depth[take], inst[take] = near[take], i + 2
        n = np.zeros((H, W, 3))
        n[np.arange(H)[:, None], np.arange(W)[None, :], face] = -np.sign(
            d[np.arange(H)[:, None], np.arange(W)[None, :], face]
        )
        normal[take] = n[take]
    depth[~np.isfinite(depth) | (depth > 8)] = 0.0
    return depth, inst, normal


def shade(inst: np.ndarray, normal: np.ndarray, colours: dict[int, tuple[int, int, int]]) -> np.ndarray:
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    lam = 0.55 + 0.45 * np.clip(normal @ light, 0, 1)
    rgb = np.zeros((H, W, 3))
    for i, c in colours.items():
        rgb[inst == i] = np.array(c, float)
    return np.clip(rgb * lam[..., None], 0, 255).astype(np.uint8)


def frame(depth: np.ndarray, rgb: np.ndarray, inst: np.ndarray | None = None) -> Frame:
    return Frame(0, 0.0, rgb, depth.astype(np.float32), K, np.eye(4), inst)


def best_iou(masks: np.ndarray, gt: np.ndarray) -> float:
    if len(masks) == 0:
        return 0.0
    inter = (masks & gt[None]).sum(axis=(1, 2))
    return float((inter / (masks | gt[None]).sum(axis=(1, 2))).max())


def wall(distance: float, yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """Depth of a plane ``distance`` m in front of the camera, turned by yaw and pitch (H, W)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    a, b = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    n = np.array([np.sin(a) * np.cos(b), np.sin(b), np.cos(a) * np.cos(b)])
    ray = np.stack([(u - 320) / F, (v - 240) / F, np.ones_like(u)], axis=-1)
    return (distance / (ray @ n)).astype(np.float32)


def test_a_noisy_plane_at_three_metres_stays_one_segment() -> None:
    rng = np.random.default_rng(0)
    z = wall(3.0, 20.0, 10.0)
    f = frame(kinect(z, rng, sigma=0.5e-3), jpeg(np.full((H, W, 3), (180, 170, 150), np.uint8), rng))
    masks = GeometricSegmenter(AUTO).segment(f).masks
    assert len(masks) == 1
    assert best_iou(masks, z > 0) >= 0.95
    # Normals at one fixed scale (no noise estimate) fold at the disparity steps: the wall falls apart.
    fixed = GeometricSegmenter(GeometricConfig(depth_noise=0.0)).segment(f).masks
    assert GeometricConfig().depth_noise == 0.0  # the default, for now (README: Segmentation)
    assert len(fixed) >= 5 and best_iou(fixed, z > 0) < 0.7


def test_two_boxes_on_a_table_stay_two() -> None:
    rng = np.random.default_rng(1)
    boxes = [(-0.35, -0.1, 1.7, 1.95, 0.22), (0.1, 0.32, 1.75, 1.97, 0.18)]
    depth, inst, normal = render(boxes, height=1.1, pitch_deg=30.0)
    assert 1.8 < float(np.median(depth[inst >= 2])) < 2.4
    colours = {1: (150, 112, 74), 2: (200, 200, 190), 3: (60, 90, 160)}
    f = frame(kinect(depth, rng), jpeg(shade(inst, normal, colours), rng), inst)
    for cfg in (GeometricConfig(), AUTO, AUTO.model_copy(update={"merge_delta": 8.0})):
        masks = GeometricSegmenter(cfg).segment(f).masks
        for i in (2, 3):
            assert best_iou(masks, inst == i) >= 0.6, f"box {i}, {cfg}"
        assert best_iou(masks, inst == 1) >= 0.8
        b1 = np.argmax((masks & (inst == 2)[None]).sum(axis=(1, 2)))
        b2 = np.argmax((masks & (inst == 3)[None]).sum(axis=(1, 2)))
        assert b1 != b2


def test_noise_coefficient_tells_quantised_depth_from_smooth() -> None:
    rng = np.random.default_rng(2)
    depth, _, _ = render([], height=1.2, pitch_deg=35.0)
    valid = depth > 0
    c_kinect = noise_coefficient(kinect(depth, rng, sigma=0.0), valid)
    assert c_kinect == pytest.approx(Q, rel=0.15)
    # Millimetre depth (a renderer's, a generated sequence's): a tenth of that.
    c_mm = noise_coefficient((np.round(depth * 1000) / 1000).astype(np.float32), valid)
    assert c_mm < 0.5 * Q
    assert noise_coefficient(np.zeros((8, 8), np.float32), np.zeros((8, 8), bool)) == 0.0


def test_region_merge_joins_one_colour_across_a_colour_band_only() -> None:
    comp = np.zeros((10, 12), np.int32)
    comp[:, :5] = 1
    comp[:, 7:] = 2  # columns 5 and 6: a 2-pixel band between 1 and 2
    colour = np.zeros((10, 12, 3), np.float32)
    hard = np.zeros((10, 12), bool)
    pairs, contacts = adjacent_pairs(comp, hard, gap=3)
    assert pairs.tolist() == [[1, 2]] and contacts.tolist() == [10]
    merged = merge_similar(comp, hard, colour, gap=3, max_delta=5.0, min_contact=3)
    assert set(np.unique(merged[comp > 0]).tolist()) == {1}
    # A band wider than the gap, a hard pixel on the way, or a different colour keep them apart.
    assert len(adjacent_pairs(comp, hard, gap=1)[0]) == 0
    hard[:, 6] = True
    assert len(adjacent_pairs(comp, hard, gap=3)[0]) == 0
    hard[:] = False
    colour[:, 7:] = (40.0, 0.0, 0.0)
    np.testing.assert_array_equal(
        merge_similar(comp, hard, colour, gap=3, max_delta=5.0, min_contact=3), comp
    )


def test_colour_is_registered_onto_depth_through_the_depth(tmp_path: Path) -> None:
    """A colour camera with another focal length, 3 cm to the side: a vertical line at depth z appears at
    u_c = fx_c * ((u - cx) / fx + b / z) + cx_c; registered, it is back at u on the depth grid."""
    h, w = 48, 64
    Kd = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    Kc = np.array([[54.0, 0, 31], [0, 54.0, 23], [0, 0, 1]])
    b, z = -0.03, 1.5
    depth = np.full((h, w), z, np.float32)
    u_line = 40
    u_c = Kc[0, 0] * ((u_line - Kd[0, 2]) / Kd[0, 0] + b / z) + Kc[0, 2]
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:, round(u_c)] = 255
    out = register_colour_by_depth(rgb, depth, Kd, Kc, b)
    assert out.shape == (h, w, 3)
    cols = np.nonzero(out[24, :, 0] > 100)[0]
    assert len(cols) and abs(float(cols.mean()) - u_line) <= 1.0
    # The TUM reader does it when given the colour camera (options), and not otherwise.
    root = tmp_path / "kitchen"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    cv2.imwrite(str(root / "rgb/0.png"), rgb[:, :, ::-1])
    cv2.imwrite(str(root / "depth/0.png"), np.round(depth * 5000).astype(np.uint16))
    (root / "rgb.txt").write_text("0.0 rgb/0.png\n")
    (root / "depth.txt").write_text("0.0 depth/0.png\n")
    (root / "groundtruth.txt").write_text("0.0 0 0 0 0 0 0 1\n")
    (root / "calibration.txt").write_text("60 60 32 24\n")
    plain = next(iter(open_source(f"tum:{root}")))
    np.testing.assert_array_equal(plain.rgb, rgb)
    reg = next(iter(open_source(f"tum:{root}", color_intrinsics=(54.0, 54.0, 31.0, 23.0), color_baseline=b)))
    np.testing.assert_array_equal(reg.rgb, out)
