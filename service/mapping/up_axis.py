"""The up axis (against gravity) of a map: given by the source, or estimated from its dominant horizontal plane.

Generated scenes and most robot maps have +z up; a KinectFusion-style world frame is the first camera's, with
up near -y. The predicate rules measure heights along the up axis (``PredicateContext.up``), so a map whose
world frame is rotated must say where up is:

- ``MappingConfig.up = [x, y, z]``: the source knows it (a format default, an option, a bag's IMU or tf);
- ``MappingConfig.up = "auto"``: :func:`estimate_up` finds it from the map itself, re-estimated every
  ``UP_REFRESH_FRAMES`` frames as the map grows: the normal of the largest planar object whose normal lies
  within ``max_tilt_deg`` of the camera's own up direction (``-y`` of the OpenCV camera: cameras are held
  roughly upright), oriented towards it. Walls are planar too, but their normals are horizontal; the floor
  (or a large table top) is the dominant horizontal plane. Until such a plane is seen the camera's up
  direction of the first frame stands in.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable
from typing import Any, Literal

import numpy as np

from service.errors import InvalidInput
from service.records import MapUp

log = logging.getLogger(__name__)

UP_REFRESH_FRAMES = 10
"""With ``up = "auto"``: frames between two estimates (the floor grows as the camera moves)."""


def camera_up(T_world_cam: np.ndarray) -> np.ndarray:
    """The camera's up direction in the world frame (``-y`` of an OpenCV camera: image rows grow downwards).

    Shapes:
        T_world_cam: (4, 4) -> (3,) unit vector.
    """
    v = -np.asarray(T_world_cam, np.float64)[:3, 1]
    return v / max(float(np.linalg.norm(v)), 1e-12)


def plane_normal(points: np.ndarray, *, min_side_m: float, max_thickness_ratio: float) -> np.ndarray | None:
    """The normal of a planar point set (smallest principal axis), or ``None`` when it is not a large plane.

    Planar: the thickness (std along the normal) is at most ``max_thickness_ratio`` of the second principal
    std, and that std is at least ``min_side_m / 4`` (a uniform side of length L has std L / sqrt(12)).

    Shapes:
        points: (N, 3) -> (3,) unit vector or None.
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) < 50:
        return None
    c = p - p.mean(axis=0)
    w, v = np.linalg.eigh(c.T @ c / len(p))
    s = np.sqrt(np.maximum(w, 0.0))
    if s[1] < min_side_m / math.sqrt(12.0) or s[0] > max_thickness_ratio * s[1]:
        return None
    n = v[:, 0]
    return n / np.linalg.norm(n)


def estimate_up(
    clouds: Iterable[np.ndarray],
    cam_up: np.ndarray,
    *,
    min_side_m: float = 1.0,
    max_thickness_ratio: float = 0.15,
    max_tilt_deg: float = 35.0,
) -> np.ndarray | None:
    """The normal of the largest planar cloud within ``max_tilt_deg`` of ``cam_up``, oriented along it.

    Args:
        clouds: one (N, 3) point array per object (voxel centres in the world frame).
        cam_up: the camera's up direction (:func:`camera_up`).

    Returns:
        (3,) unit vector, or ``None`` when no cloud is a large enough, near-horizontal plane.
    """
    u = np.asarray(cam_up, np.float64)
    u = u / max(float(np.linalg.norm(u)), 1e-12)
    cos_tilt = math.cos(math.radians(max_tilt_deg))
    best: tuple[int, np.ndarray] | None = None
    for pts in clouds:
        n = plane_normal(pts, min_side_m=min_side_m, max_thickness_ratio=max_thickness_ratio)
        if n is None:
            continue
        c = float(n @ u)
        if abs(c) < cos_tilt:
            continue
        n = n if c > 0 else -n
        if best is None or len(pts) > best[0]:
            best = (len(pts), n)
    return None if best is None else best[1]


Up = tuple[float, float, float]

Z_UP: Up = (0.0, 0.0, 1.0)
"""The up axis of a map whose configuration leaves it to a source that does not know it (and of a mapper
without a source): generated scenes, ScanNet, Replica and most robot maps are +z up."""


FORMAT_UP: dict[str, Up | Literal["auto"]] = {"tum": "auto"}
"""The up axis of a format whose reader does not say it (``FORMAT:PATH`` names the format): a TUM RGB-D or
other KinectFusion-style recording is posed in its first camera's (or a motion-capture) frame, up near ``-y``
of the first camera but not exactly, so it is estimated. ScanNet, Replica and the generated sequences are +z
up (a generated sequence says its own, ``SimSource.up``); a rosbag's or 3RScan's unknown one is taken as +z."""


def resolve_up(configured: Up | Literal["auto"] | None, source: object = None) -> Up | Literal["auto"]:
    """The up axis a map uses: the configured one, else the source's (its ``up`` attribute, else its format's in
    :data:`FORMAT_UP`), else :data:`Z_UP`.

    ``None`` (the default of ``mapping.up``) means "the source's": a generated sequence says its own (+z, or its
    rotated world's), a TUM recording ``"auto"``.
    """
    if configured is not None:
        return configured if configured == "auto" else _unit(configured)
    found = getattr(source, "up", None)
    if found is None:
        fmt = str(getattr(source, "name", "")).partition(":")[0].lower()
        found = FORMAT_UP.get(fmt)
    if found is None:
        return Z_UP
    if found == "auto":
        return "auto"
    return _unit(found)


def describe_up(up: Up | Literal["auto"], source: object = None) -> str:
    """One line for people: the up axis ``ssg map`` uses for ``source`` without ``mapping.up``, and why."""
    if getattr(source, "up", None) is not None:
        why = "the source says so"
    elif str(getattr(source, "name", "")).partition(":")[0].lower() in FORMAT_UP:
        why = "the format's default"
    else:
        why = "unknown for this source; the default"
    what = "auto (estimated from the map's dominant horizontal plane)" if up == "auto" else _fmt(up)
    return f"up axis: {what}: {why}; set mapping.up to override"


def _fmt(v: Up) -> str:
    return "(" + ", ".join(f"{x:+.3f}" for x in v) + ")"


def _unit(v: Iterable[float]) -> Up:
    a = np.asarray(tuple(v), np.float64).reshape(3)
    n = float(np.linalg.norm(a))
    if not n > 0:
        raise InvalidInput(f"up axis {tuple(a)} has no direction")
    a = a / n
    return (float(a[0]), float(a[1]), float(a[2]))


def object_clouds(
    objects: Iterable[Any], voxel_size: float, min_cells: int = 500
) -> Callable[[], Iterable[np.ndarray]]:
    """The voxel-centre clouds (world frame) of the objects of at least ``min_cells`` cells, computed when called
    (``UpTracker.at`` asks only when an estimate is due). ``objects``: the mapper's, with ``keys`` and
    ``voxels()``."""

    def clouds() -> Iterable[np.ndarray]:
        return ((o.voxels() + 0.5) * voxel_size for o in objects if len(o.keys) >= min_cells)

    return clouds


class UpTracker:
    """A map's up axis as the mapper uses it: the configured one, or with ``"auto"`` the estimate from the map's
    large objects (:func:`estimate_up`), refreshed every ``UP_REFRESH_FRAMES`` frames; and what of it the next
    frame's delta stores on the map (:meth:`take`).

    A resumed map continues from the axis stored on it (``stored``, ``MapState.up``): with ``"auto"`` a stored
    estimate is the current one and is refreshed on the same schedule (from its ``frame_idx``), so the resumed
    run measures along the axis an uninterrupted run would; a stored *given* axis stays (the map was made with a
    known up). A configured vector is used as it is; when it differs from the stored one, the next frame stores
    it (and a warning says so).
    """

    def __init__(self, configured: Up | Literal["auto"] | None, stored: MapUp | None = None) -> None:
        configured = resolve_up(configured)
        self.stored = stored
        """What the map holds: as loaded, then as the latest :meth:`take` returned."""
        self._frame: int | None = None
        self._due = False
        if configured == "auto" and stored is not None and stored.source == "given":
            configured = stored.axis
        self.configured = configured
        self.current: Up | None = None if configured == "auto" else configured
        """The configured axis, or the latest estimate (None before the first with ``"auto"``)."""
        if configured == "auto" and stored is not None:
            self.current, self._frame = stored.axis, stored.frame_idx
        elif configured != "auto":
            self._due = stored is None or stored.source != "given" or not np.allclose(stored.axis, configured)
            if stored is not None and self._due:
                log.warning(
                    "the map's stored up axis %s (%s) is replaced by the configured %s",
                    stored.axis,
                    stored.source,
                    configured,
                )

    def at(self, frame_idx: int, T_world_cam: np.ndarray, clouds: Callable[[], Iterable[np.ndarray]]) -> Up:
        """The axis for frame ``frame_idx``; ``clouds()`` gives the map's large objects' points when an
        estimate is due (the camera's up stands in until a plane is found)."""
        if self.configured != "auto":
            return self.configured
        if self._frame is None or frame_idx - self._frame >= UP_REFRESH_FRAMES:
            cam = camera_up(T_world_cam)
            est = estimate_up(clouds(), cam if self.current is None else np.asarray(self.current))
            if est is not None:
                self.current = (float(est[0]), float(est[1]), float(est[2]))
            elif self.current is None:
                self.current = (float(cam[0]), float(cam[1]), float(cam[2]))
            self._frame = frame_idx
            self._due = True
        assert self.current is not None
        return self.current

    def take(self, frame_idx: int) -> MapUp | None:
        """What frame ``frame_idx``'s delta stores on the map: the axis when it was set or re-estimated since
        the last delta, else ``None``. Call once per integrated frame."""
        if not self._due or self.current is None:
            return None
        self._due = False
        if self.configured == "auto":
            assert self._frame is not None
            self.stored = MapUp(self.current, "estimated", self._frame)
        else:
            self.stored = MapUp(self.current, "given", int(frame_idx))
        return self.stored

    def without_estimate(self, T_world_cam: np.ndarray) -> Up:
        """The axis without estimating: configured, else the latest estimate, else the camera's up."""
        if self.configured != "auto":
            return self.configured
        if self.current is not None:
            return self.current
        cam = camera_up(T_world_cam)
        return (float(cam[0]), float(cam[1]), float(cam[2]))
