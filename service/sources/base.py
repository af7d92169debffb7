"""The ``FrameSource`` protocol every reader implements, and the checks every reader shares.

A reader is built from a path and options, checks its files up front where that is cheap (lists, counts,
poses) and per frame where it is not (image sizes, encodings), and always fails with
``service.errors.InvalidInput`` naming the file and the problem.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
from jaxtyping import Float

from service.errors import InvalidInput
from service.records import Frame


@runtime_checkable
class FrameSource(Protocol):
    """A finite sequence of frames, in increasing ``index`` order."""

    name: str
    """``FORMAT:PATH`` of the source, for logs and errors."""

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Frame]: ...


@dataclass(frozen=True, eq=False)
class Calibration:
    """The intrinsics and depth scale a reader chose, and where each came from (shown by ``ssg inspect``)."""

    K: Float[np.ndarray, "3 3"]
    """Pinhole intrinsics of the (depth) camera, pixels."""
    K_from: str
    """Where ``K`` came from (an option, a file, a published calibration)."""
    depth_scale: float | None
    """Raw depth units per metre; ``None``: decided per image by its encoding (ROS messages)."""
    depth_scale_from: str
    """Where ``depth_scale`` came from."""

    def describe(self) -> list[str]:
        """Two lines for people: the intrinsics and the depth scale, each with its origin."""
        K = self.K
        scale = f"{self.depth_scale:g} raw units per metre" if self.depth_scale is not None else "per image"
        return [
            f"intrinsics fx={K[0, 0]:g} fy={K[1, 1]:g} cx={K[0, 2]:g} cy={K[1, 2]:g} ({self.K_from})",
            f"depth scale {scale} ({self.depth_scale_from})",
        ]


@runtime_checkable
class Calibrated(Protocol):
    """A reader that says which intrinsics and depth scale it chose (every reader of ``open_source``)."""

    calibration: Calibration


@dataclass(frozen=True)
class FrameSelection:
    """Which frames of the original sequence a reader yields: ``range(start, end, stride)``."""

    stride: int = 1
    start: int = 0
    end: int | None = None

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise InvalidInput(f"stride must be >= 1, got {self.stride}")
        if self.start < 0:
            raise InvalidInput(f"start must be >= 0, got {self.start}")
        if self.end is not None and self.end < self.start:
            raise InvalidInput(f"end ({self.end}) must not be before start ({self.start})")

    def indices(self, n: int) -> list[int]:
        """Positions in a sequence of ``n`` frames, in increasing order."""
        end = n if self.end is None else min(self.end, n)
        return list(range(self.start, end, self.stride))


MAX_TRANSLATION_M = 1.0e4
"""Largest plausible camera position coordinate, metres (10 km): beyond it voxel keys overflow and clustering fails."""
FOCAL_RANGE_PX = (1.0, 1.0e5)
"""Plausible focal lengths fx, fy, pixels (a 1-pixel focal length is a 180-degree view; 1e5 a 0.4-degree one)."""


def check_pose(T: np.ndarray, where: str) -> Float[np.ndarray, "4 4"]:
    """A camera-to-world pose as float64, or ``InvalidInput`` when it is not a finite rigid transform.

    Args:
        T: the candidate pose.
        where: file (and line or message) the pose came from, for the error.

    Shapes:
        T: (4, 4)
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise InvalidInput(f"{where}: pose must be a 4x4 matrix, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise InvalidInput(f"{where}: pose has non-finite values (NaN or inf); expected a finite 4x4 matrix")
    R = T[:3, :3]
    # Exported poses are often written with 6-7 digits, so allow 1e-3 of drift from orthonormality.
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or abs(np.linalg.det(R) - 1.0) > 1e-3:
        raise InvalidInput(f"{where}: pose is not rigid (rotation part not orthonormal with det 1)")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise InvalidInput(f"{where}: pose's last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    t_max = float(np.abs(T[:3, 3]).max())
    if t_max > MAX_TRANSLATION_M:
        raise InvalidInput(
            f"{where}: pose translation {T[:3, 3].tolist()} is beyond {MAX_TRANSLATION_M:g} m; "
            "expected metres of a room- or building-scale scene"
        )
    return T


def check_intrinsics(K: np.ndarray, where: str) -> Float[np.ndarray, "3 3"]:
    """A 3x3 pinhole matrix as float64, or ``InvalidInput``.

    Shapes:
        K: (3, 3)
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InvalidInput(
            f"{where}: intrinsics must be a finite 3x3 matrix with fx, fy > 0, got {K.tolist()}"
        )
    lo, hi = FOCAL_RANGE_PX
    if not (lo <= K[0, 0] <= hi and lo <= K[1, 1] <= hi):
        raise InvalidInput(
            f"{where}: focal lengths fx={K[0, 0]:g}, fy={K[1, 1]:g} px are outside the plausible {lo:g}..{hi:g} px"
        )
    return K


def pose_from_quaternion(t: Sequence[float], q_xyzw: Sequence[float], where: str) -> Float[np.ndarray, "4 4"]:
    """4x4 camera-to-world pose from a translation and a unit quaternion (x, y, z, w), checked.

    Shapes:
        t: (3,)
        q_xyzw: (4,)
    """
    q = np.asarray(q_xyzw, dtype=np.float64)
    t_arr = np.asarray(t, dtype=np.float64)
    if not (np.isfinite(q).all() and np.isfinite(t_arr).all()):
        raise InvalidInput(f"{where}: pose has non-finite values")
    norm = np.linalg.norm(q)
    if abs(norm - 1.0) > 1e-2:
        raise InvalidInput(f"{where}: quaternion is not unit length (norm {norm:.4f}); the pose is not rigid")
    x, y, z, w = q / norm
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t_arr
    return T


def read_image(path: Path, *, depth: bool = False) -> np.ndarray:
    """An RGB uint8 image, or a raw single-channel depth image (uint16 or float), checked.

    Raises:
        InvalidInput: the file is missing, unreadable, or has an unexpected encoding.
    """
    import cv2

    if not path.is_file():
        raise InvalidInput(f"{path}: file is missing")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InvalidInput(f"{path}: cannot decode image (expected PNG, JPEG or PGM)")
    if depth:
        if img.ndim != 2:
            raise InvalidInput(f"{path}: depth image must have one channel, got shape {img.shape}")
        if img.dtype not in (np.uint16, np.float32):
            raise InvalidInput(f"{path}: depth image must be 16-bit or float32, got {img.dtype}")
        return img
    if img.dtype != np.uint8:
        raise InvalidInput(f"{path}: colour image must be 8-bit, got {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    if img.ndim != 3 or img.shape[2] != 3:
        raise InvalidInput(f"{path}: colour image must have 3 channels, got shape {img.shape}")
    return np.ascontiguousarray(img[:, :, ::-1])


def metric_depth(
    raw: np.ndarray, scale: float, where: str, shape: tuple[int, int]
) -> Float[np.ndarray, "H W"]:
    """Raw depth divided by ``scale`` (units per metre) as float32 with 0 where invalid, size-checked.

    Shapes:
        raw: (H, W)
    """
    if raw.shape[:2] != shape:
        raise InvalidInput(
            f"{where}: depth is {raw.shape[1]}x{raw.shape[0]} but colour is {shape[1]}x{shape[0]}; "
            "expected registered images of the same size"
        )
    d = raw.astype(np.float32) / np.float32(scale)
    d[~np.isfinite(d) | (d < 0)] = 0.0
    return d


COMMON_DEPTH_SCALES: dict[float, str] = {
    1000.0: "millimetres: ScanNet, 3RScan, RealSense, 16-bit ROS depth",
    5000.0: "TUM RGB-D",
    6553.5: "Replica as rendered for NICE-SLAM",
    1.0: "metres: float depth",
}
"""Depth scales of common recordings, raw units per metre, offered as the likely fix of an implausible depth."""
PLAUSIBLE_MEDIAN_DEPTH_M = (0.2, 20.0)
"""Median depth of an indoor RGB-D recording, metres; outside it the depth scale is most likely wrong."""
ROOM_SCALE_FAR_M = 1.5
"""The 99th percentile of depth of a room-scale recording is beyond this (metres); below it everything seen
lies within arm's reach, as when millimetre depth is read at TUM's 5000 units per metre."""


def depth_warnings(depth_m: np.ndarray, depth_scale: float | None) -> list[str]:
    """Warnings when valid depth samples look read at a wrong scale, each with the likely fix.

    Args:
        depth_m: valid (finite, > 0) depth samples of the frames looked at, metres.
        depth_scale: the raw units per metre they were read at (``None``: unknown, no fix is suggested).

    Shapes:
        depth_m: (N,)
    """
    d = np.asarray(depth_m, dtype=np.float64)
    d = d[np.isfinite(d) & (d > 0)]
    if d.size == 0:
        return ["no valid depth in the frames looked at (every pixel is 0, negative or not finite)"]
    median, far = float(np.median(d)), float(np.percentile(d, 99))
    lo, hi = PLAUSIBLE_MEDIAN_DEPTH_M
    problems = []
    if median < lo:
        problems.append(f"median depth {median:.3f} m is below {lo:g} m")
    elif median > hi:
        problems.append(f"median depth {median:.1f} m is beyond {hi:g} m")
    elif far < ROOM_SCALE_FAR_M:
        problems.append(
            f"99% of the depth is within {far:.3f} m (median {median:.3f} m), unlikely for a room-scale recording"
        )
    if not problems:
        return []
    fixes = []
    if depth_scale is not None:
        for scale, what in COMMON_DEPTH_SCALES.items():
            if scale == depth_scale:
                continue
            r = d * (depth_scale / scale)
            r_median, r_far = float(np.median(r)), float(np.percentile(r, 99))
            if 0.5 <= r_median <= 8.0 and r_far >= ROOM_SCALE_FAR_M:
                fixes.append(
                    f"--depth-scale {scale:g} ({what}) would give median {r_median:.2f} m, "
                    f"depth {float(r.min()):.3f}-{float(r.max()):.3f} m"
                )
    at = f" at {depth_scale:g} raw units per metre" if depth_scale is not None else ""
    fix = "; ".join(fixes) if fixes else "check the recording's depth unit and pass it with --depth-scale"
    return [f"depth looks implausible{at}: {problems[0]}; likely fix: {fix}"]


@contextmanager
def frame_errors(frame_idx: int) -> Iterator[None]:
    """Prefix the ``InvalidInput`` raised while reading one frame with that frame's index."""
    try:
        yield
    except InvalidInput as exc:
        raise InvalidInput(f"frame {frame_idx}: {exc}") from exc
