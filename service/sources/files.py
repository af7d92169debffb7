"""Readers of image-file datasets: TUM RGB-D (and ICL-NUIM in TUM layout), Replica as rendered for NICE-SLAM,
ScanNet exported frames and 3RScan sequences. They share one frame loop (``FileSequenceSource``).

Where a format stores colour at another resolution than depth (ScanNet, 3RScan), colour is resampled onto
the depth image through both intrinsics (the cameras are treated as co-located, as the formats' own tools
do), and ``K`` is the depth camera's. Elsewhere colour and depth must have the same size.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.errors import InvalidInput
from service.records import Frame
from service.sources.base import (
    Calibration,
    FrameSelection,
    check_intrinsics,
    check_pose,
    frame_errors,
    metric_depth,
    pose_from_quaternion,
    read_image,
)


@dataclass(frozen=True, eq=False)
class FileFrame:
    """Where one frame's files are, and its pose (already checked)."""

    frame_idx: int
    timestamp: float
    rgb: Path
    depth: Path
    T_world_cam: np.ndarray


class FileSequenceSource:
    """Frames from image files; ``K_color`` set means colour is resampled onto the depth image."""

    def __init__(
        self,
        name: str,
        frames: list[FileFrame],
        K: np.ndarray,
        depth_scale: float,
        *,
        K_color: np.ndarray | None = None,
        colour_baseline: float | None = None,
        K_from: str,
        depth_scale_from: str,
    ) -> None:
        self.name = name
        self._frames = frames
        self.K = K
        self.K_color = K_color
        self.colour_baseline = colour_baseline
        self.depth_scale = depth_scale
        self.calibration = Calibration(K, K_from, depth_scale, depth_scale_from)

    def __len__(self) -> int:
        return len(self._frames)

    def __iter__(self) -> Iterator[Frame]:
        for ff in self._frames:
            with frame_errors(ff.frame_idx):
                rgb = read_image(ff.rgb)
                raw = read_image(ff.depth, depth=True)
                if self.K_color is not None and self.colour_baseline is not None:
                    depth = metric_depth(raw, self.depth_scale, f"{ff.depth}", raw.shape[:2])
                    rgb = register_colour_by_depth(rgb, depth, self.K, self.K_color, self.colour_baseline)
                else:
                    if self.K_color is not None and rgb.shape[:2] != raw.shape[:2]:
                        rgb = register_colour(rgb, self.K_color, self.K, raw.shape[:2])
                    depth = metric_depth(
                        raw, self.depth_scale, f"{ff.depth} (colour {ff.rgb})", rgb.shape[:2]
                    )
            yield Frame(
                frame_idx=ff.frame_idx,
                timestamp=ff.timestamp,
                rgb=rgb,
                depth=depth,
                K=self.K.copy(),
                T_world_cam=ff.T_world_cam,
            )


def register_colour(
    rgb: np.ndarray, K_color: np.ndarray, K_depth: np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    """Resample colour onto the depth image's pixel grid (co-located cameras, different intrinsics).

    Shapes:
        rgb: (Hc, Wc, 3) -> (H, W, 3) with (H, W) = ``shape``
    """
    import cv2

    h, w = shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    map_u = (K_color[0, 0] * (u - K_depth[0, 2]) / K_depth[0, 0] + K_color[0, 2]).astype(np.float32)
    map_v = (K_color[1, 1] * (v - K_depth[1, 2]) / K_depth[1, 1] + K_color[1, 2]).astype(np.float32)
    return cv2.remap(rgb, map_u, map_v, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def register_colour_by_depth(
    rgb: np.ndarray,
    depth: np.ndarray,
    K_depth: np.ndarray,
    K_color: np.ndarray,
    baseline: float,
    fallback_depth: float = 2.0,
) -> np.ndarray:
    """Resample colour onto the depth image's pixel grid through each pixel's depth: a depth pixel's point
    is seen by a colour camera with intrinsics ``K_color``, displaced by ``baseline`` metres along x from
    the depth camera (Kinect-style side by side, parallel axes), so the colour pixel is
    ``u_c = fx_c * ((u - cx) / fx + baseline / z) + cx_c``, ``v_c = fy_c * (v - cy) / fy + cy_c``. Pixels
    without depth use the median depth of the frame (``fallback_depth`` when it has none).

    Shapes:
        rgb: (Hc, Wc, 3), depth: (H, W) metres (0 or NaN: none) -> (H, W, 3)
    """
    import cv2

    h, w = depth.shape
    z = np.nan_to_num(depth.astype(np.float32), nan=0.0)
    valid = z > 0
    z = np.where(valid, z, np.float32(np.median(z[valid]) if valid.any() else fallback_depth))
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    map_u = K_color[0, 0] * ((u - K_depth[0, 2]) / K_depth[0, 0] + baseline / z) + K_color[0, 2]
    map_v = K_color[1, 1] * (v - K_depth[1, 2]) / K_depth[1, 1] + K_color[1, 2]
    return cv2.remap(
        rgb,
        map_u.astype(np.float32),
        map_v.astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )


def _require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise InvalidInput(f"{path}: file is missing ({what})")
    return path


def _require_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise InvalidInput(f"{path}: directory is missing ({what})")
    return path


def _numbers(text: str, where: str) -> list[float]:
    try:
        return [float(x) for x in text.split()]
    except ValueError as exc:
        raise InvalidInput(f"{where}: expected numbers, got {text.strip()[:80]!r}") from exc


def _matrix_file(path: Path, shape: tuple[int, int]) -> np.ndarray:
    vals = _numbers(_require_file(path, f"{shape[0]}x{shape[1]} matrix").read_text(), str(path))
    if len(vals) != shape[0] * shape[1]:
        raise InvalidInput(
            f"{path}: expected {shape[0] * shape[1]} numbers ({shape[0]}x{shape[1]}), got {len(vals)}"
        )
    return np.asarray(vals, dtype=np.float64).reshape(shape)


def _k_from(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _scale_and_origin(given: float | None, default: float, what: str) -> tuple[float, str]:
    """The depth scale to use and where it came from."""
    if given is not None:
        return given, "--depth-scale"
    return default, f"{what}'s default"


# ----------------------------------------------------------------------------------------------- TUM

# Calibrations published with the TUM RGB-D benchmark (depth-registered colour), and ICL-NUIM's.
TUM_INTRINSICS: dict[str, tuple[float, float, float, float]] = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
    "icl": (481.20, 480.00, 319.50, 239.50),
    "default": (525.0, 525.0, 319.5, 239.5),
}
TUM_DEPTH_SCALE = 5000.0


def _tum_list(path: Path, n_values: int) -> list[tuple[float, list[str]]]:
    rows = []
    for lineno, line in enumerate(_require_file(path, "TUM list").read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < 1 + n_values:
            raise InvalidInput(
                f"{path}:{lineno}: expected a timestamp and {n_values} value(s), got {line[:80]!r}"
            )
        try:
            t = float(parts[0])
        except ValueError as exc:
            raise InvalidInput(f"{path}:{lineno}: timestamp {parts[0]!r} is not a number") from exc
        rows.append((t, parts[1 : 1 + n_values]))
    if not rows:
        raise InvalidInput(f"{path}: no entries")
    return rows


def _nearest(times: np.ndarray, t: float) -> int:
    j = int(np.searchsorted(times, t))
    cands = [k for k in (j - 1, j) if 0 <= k < len(times)]
    return min(cands, key=lambda k: abs(times[k] - t))


def tum_source(
    root: Path,
    *,
    selection: FrameSelection,
    depth_scale: float | None = None,
    intrinsics: tuple[float, float, float, float] | None = None,
    color_intrinsics: tuple[float, float, float, float] | None = None,
    color_baseline: float = 0.0,
    max_dt: float = 0.02,
) -> FileSequenceSource:
    """TUM RGB-D layout: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` associated by nearest timestamp.

    Intrinsics: ``intrinsics`` (fx, fy, cx, cy), else ``calibration.txt`` (one line ``fx fy cx cy``), else
    the published calibration picked by the folder name (freiburg1/2/3, ICL), else TUM's default. TUM's own
    sequences are registered (colour and depth share one pixel grid). Where they are not (raw Kinect
    recordings such as 7-Scenes), ``color_intrinsics`` (fx, fy, cx, cy of the colour camera) and
    ``color_baseline`` (metres along x from the depth camera to the colour camera) resample colour onto the
    depth grid through each pixel's depth (``register_colour_by_depth``).
    """
    rgb = sorted(_tum_list(root / "rgb.txt", 1))
    depth = sorted(_tum_list(root / "depth.txt", 1))
    gt_path = root / "groundtruth.txt"
    if not gt_path.is_file():
        raise InvalidInput(f"{gt_path}: file is missing; a TUM sequence needs poses to be mapped")
    gt = sorted(_tum_list(gt_path, 7))
    d_times = np.array([t for t, _ in depth])
    g_times = np.array([t for t, _ in gt])
    matched: list[tuple[float, str, str, int]] = []
    for t, (rgb_file,) in rgb:
        jd, jg = _nearest(d_times, t), _nearest(g_times, t)
        if abs(d_times[jd] - t) <= max_dt and abs(g_times[jg] - t) <= max_dt:
            matched.append((t, rgb_file, depth[jd][1][0], jg))
    if not matched:
        raise InvalidInput(
            f"{root}: no colour frame of rgb.txt has a depth frame and a pose within {max_dt} s; "
            "check that depth.txt and groundtruth.txt use the same clock"
        )
    frames = []
    for i in selection.indices(len(matched)):
        t, rgb_file, depth_file, jg = matched[i]
        vals = _numbers(" ".join(gt[jg][1]), f"{gt_path} at t={gt[jg][0]}")
        T = pose_from_quaternion(vals[:3], vals[3:7], f"{gt_path} at t={gt[jg][0]}")
        frames.append(FileFrame(i, t, root / rgb_file, root / depth_file, T))
    K_from = "option intrinsics"
    if intrinsics is None:
        calib = root / "calibration.txt"
        if calib.is_file():
            vals = _numbers(calib.read_text(), str(calib))
            if len(vals) < 4:
                raise InvalidInput(f"{calib}: expected 'fx fy cx cy'")
            intrinsics = (vals[0], vals[1], vals[2], vals[3])
            K_from = str(calib)
        else:
            name = root.resolve().name.lower()
            key = next((k for k in ("freiburg1", "freiburg2", "freiburg3", "icl") if k in name), "default")
            intrinsics = TUM_INTRINSICS[key]
            K_from = (
                f"published {key} calibration, picked by the folder name"
                if key != "default"
                else "TUM's default: the folder name names no camera and there is no calibration.txt"
            )
    K = check_intrinsics(_k_from(*intrinsics), str(root))
    scale, scale_from = _scale_and_origin(depth_scale, TUM_DEPTH_SCALE, "TUM")
    K_color = None
    if color_intrinsics is not None:
        if len(color_intrinsics) != 4:
            raise InvalidInput(f"color_intrinsics: expected (fx, fy, cx, cy), got {color_intrinsics}")
        K_color = check_intrinsics(_k_from(*color_intrinsics), "option color_intrinsics")
    return FileSequenceSource(
        f"tum:{root}",
        frames,
        K,
        scale,
        K_color=K_color,
        colour_baseline=float(color_baseline) if K_color is not None else None,
        K_from=K_from,
        depth_scale_from=scale_from,
    )


# ----------------------------------------------------------------------------------------------- Replica

REPLICA_INTRINSICS = (600.0, 600.0, 599.5, 339.5)
"""NICE-SLAM's Replica renders: 1200x680, fx = fy = 600."""
REPLICA_DEPTH_SCALE = 6553.5


def _numbered(directory: Path, pattern: str) -> list[Path]:
    rx = re.compile(pattern)
    found = []
    for p in directory.iterdir():
        m = rx.fullmatch(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found)]


def replica_source(
    root: Path,
    *,
    selection: FrameSelection,
    depth_scale: float | None = None,
    intrinsics: tuple[float, float, float, float] | None = None,
    fps: float = 30.0,
) -> FileSequenceSource:
    """Replica as rendered for NICE-SLAM: ``results/frame*.jpg``, ``results/depth*.png``, ``traj.txt``."""
    results = _require_dir(root / "results", "Replica frames")
    colour = _numbered(results, r"frame(\d+)\.(?:jpg|jpeg|png)")
    depth = _numbered(results, r"depth(\d+)\.png")
    traj_path = _require_file(root / "traj.txt", "one 4x4 camera-to-world pose per line")
    lines = [ln for ln in traj_path.read_text().splitlines() if ln.strip()]
    if not colour:
        raise InvalidInput(f"{results}: no frame*.jpg colour images")
    if not (len(colour) == len(depth) == len(lines)):
        raise InvalidInput(
            f"{root}: mismatched counts: {len(colour)} colour images, {len(depth)} depth images in results/, "
            f"{len(lines)} poses in traj.txt; expected the same number of each"
        )
    frames = []
    for i in selection.indices(len(colour)):
        vals = _numbers(lines[i], f"{traj_path}:{i + 1}")
        if len(vals) != 16:
            raise InvalidInput(f"{traj_path}:{i + 1}: expected 16 numbers (a 4x4 pose), got {len(vals)}")
        T = check_pose(np.asarray(vals).reshape(4, 4), f"{traj_path}:{i + 1}")
        frames.append(FileFrame(i, i / fps, colour[i], depth[i], T))
    K = check_intrinsics(_k_from(*(intrinsics or REPLICA_INTRINSICS)), str(root))
    K_from = (
        "option intrinsics"
        if intrinsics
        else "NICE-SLAM's Replica renders (1200x680); set -o intrinsics=fx,fy,cx,cy for other sizes"
    )
    scale, scale_from = _scale_and_origin(depth_scale, REPLICA_DEPTH_SCALE, "Replica")
    return FileSequenceSource(f"replica:{root}", frames, K, scale, K_from=K_from, depth_scale_from=scale_from)


# ----------------------------------------------------------------------------------------------- ScanNet

SCANNET_DEPTH_SCALE = 1000.0


def scannet_source(
    root: Path,
    *,
    selection: FrameSelection,
    depth_scale: float | None = None,
    fps: float = 30.0,
    skip_invalid_poses: bool = False,
) -> FileSequenceSource:
    """ScanNet frames exported by its SensReader: ``color/N.jpg``, ``depth/N.png``, ``pose/N.txt``, ``intrinsic/``.

    Some ScanNet scenes have frames whose pose is ``-inf`` (tracking lost); they are an error unless
    ``skip_invalid_poses``, which drops them (the others keep their original index).
    """
    colour = _numbered(_require_dir(root / "color", "colour images"), r"(\d+)\.(?:jpg|jpeg|png)")
    depth = _numbered(_require_dir(root / "depth", "depth images"), r"(\d+)\.png")
    poses = _numbered(_require_dir(root / "pose", "camera-to-world poses"), r"(\d+)\.txt")
    if not colour:
        raise InvalidInput(f"{root / 'color'}: no colour images")
    if not (len(colour) == len(depth) == len(poses)):
        raise InvalidInput(
            f"{root}: mismatched counts: {len(colour)} in color/, {len(depth)} in depth/, {len(poses)} in pose/; "
            "expected one of each per frame"
        )
    intr = _require_dir(root / "intrinsic", "intrinsic_depth.txt and intrinsic_color.txt")
    K = check_intrinsics(
        _matrix_file(intr / "intrinsic_depth.txt", (4, 4))[:3, :3], str(intr / "intrinsic_depth.txt")
    )
    K_color = None
    if (intr / "intrinsic_color.txt").is_file():
        K_color = check_intrinsics(
            _matrix_file(intr / "intrinsic_color.txt", (4, 4))[:3, :3], str(intr / "intrinsic_color.txt")
        )
    frames = []
    for i in selection.indices(len(colour)):
        T = _matrix_file(poses[i], (4, 4))
        if skip_invalid_poses and not np.isfinite(T).all():
            continue
        T = check_pose(T, str(poses[i]))
        frames.append(FileFrame(i, i / fps, colour[i], depth[i], T))
    if not frames:
        raise InvalidInput(f"{root}: no frame with a valid pose in the selected range")
    scale, scale_from = _scale_and_origin(depth_scale, SCANNET_DEPTH_SCALE, "ScanNet")
    return FileSequenceSource(
        f"scannet:{root}",
        frames,
        K,
        scale,
        K_color=K_color,
        K_from=str(intr / "intrinsic_depth.txt"),
        depth_scale_from=scale_from,
    )


# ----------------------------------------------------------------------------------------------- 3RScan


def _rscan_info(path: Path) -> dict[str, str]:
    info = {}
    for lineno, line in enumerate(_require_file(path, "3RScan sequence info").read_text().splitlines(), 1):
        if not line.strip():
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise InvalidInput(f"{path}:{lineno}: expected 'key = value', got {line[:80]!r}")
        info[key.strip()] = value.strip()
    return info


def rscan_source(
    root: Path, *, selection: FrameSelection, depth_scale: float | None = None, fps: float = 10.0
) -> FileSequenceSource:
    """3RScan: ``sequence/_info.txt`` and ``sequence/frame-XXXXXX.{color.jpg,depth.pgm,pose.txt}``."""
    seq = root / "sequence" if (root / "sequence").is_dir() else root
    info_path = seq / "_info.txt"
    info = _rscan_info(info_path)

    def matrix(key: str) -> np.ndarray:
        if key not in info:
            raise InvalidInput(f"{info_path}: missing {key}")
        vals = _numbers(info[key], f"{info_path} {key}")
        if len(vals) != 16:
            raise InvalidInput(f"{info_path}: {key} must have 16 numbers (4x4), got {len(vals)}")
        return np.asarray(vals).reshape(4, 4)

    K = check_intrinsics(
        matrix("m_calibrationDepthIntrinsic")[:3, :3], f"{info_path} m_calibrationDepthIntrinsic"
    )
    K_color = check_intrinsics(
        matrix("m_calibrationColorIntrinsic")[:3, :3], f"{info_path} m_calibrationColorIntrinsic"
    )
    shift = float(_numbers(info.get("m_depthShift", "1000"), f"{info_path} m_depthShift")[0])
    colour = _numbered(seq, r"frame-(\d+)\.color\.(?:jpg|png)")
    depth = _numbered(seq, r"frame-(\d+)\.depth\.(?:pgm|png)")
    poses = _numbered(seq, r"frame-(\d+)\.pose\.txt")
    if not colour:
        raise InvalidInput(f"{seq}: no frame-XXXXXX.color.jpg images")
    expected = info.get("m_frames.size")
    if not (len(colour) == len(depth) == len(poses)) or (
        expected is not None and int(float(expected)) != len(colour)
    ):
        raise InvalidInput(
            f"{seq}: mismatched counts: {len(colour)} colour, {len(depth)} depth, {len(poses)} pose files"
            + (f", _info.txt says {expected} frames" if expected is not None else "")
        )
    frames = []
    for i in selection.indices(len(colour)):
        T = check_pose(_matrix_file(poses[i], (4, 4)), str(poses[i]))
        frames.append(FileFrame(i, i / fps, colour[i], depth[i], T))
    return FileSequenceSource(
        f"3rscan:{root}",
        frames,
        K,
        depth_scale or shift,
        K_color=K_color,
        K_from=f"{info_path} m_calibrationDepthIntrinsic",
        depth_scale_from="--depth-scale" if depth_scale else f"{info_path} m_depthShift",
    )
