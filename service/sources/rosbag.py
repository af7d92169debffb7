"""ROS 1 (``.bag``) and ROS 2 (directory with ``metadata.yaml``) recordings, read with the pure-Python ``rosbags``.

Topics (each an option, else found by message type and name):

- colour: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or ``CompressedImage`` (jpeg, png) whose
  topic does not contain "depth";
- depth: ``sensor_msgs/Image`` with "depth" in the topic, 16UC1/mono16 in millimetres or 32FC1 in metres,
  registered to colour (same size, e.g. RealSense ``aligned_depth_to_color``);
- camera info: ``sensor_msgs/CameraInfo``, the one in the depth topic's namespace when there are several;
- poses: ``geometry_msgs/PoseStamped`` or ``nav_msgs/Odometry`` on ``pose_topic``, else ``/tf`` and
  ``/tf_static`` from ``world_frame`` (default: the root of the tree) to ``camera_frame`` (default: the
  depth image's ``frame_id``). Poses are those of an optical frame (x right, y down, z forward) unless
  ``camera_convention="ros"`` (x forward, y left, z up), which is rotated into the optical convention.

Colour frames are the clock: each gets the depth image and the pose nearest in time (header stamps),
and frames without both within ``max_dt`` seconds are dropped.
"""

from __future__ import annotations

from collections import defaultdict, deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.errors import InvalidInput
from service.records import Frame
from service.sources.base import (
    Calibration,
    FrameSelection,
    check_intrinsics,
    check_pose,
    pose_from_quaternion,
)

_IMAGE = ("sensor_msgs/msg/Image", "sensor_msgs/Image")
_COMPRESSED = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/CompressedImage")
_INFO = ("sensor_msgs/msg/CameraInfo", "sensor_msgs/CameraInfo")
_POSE = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/PoseStamped")
_ODOM = ("nav_msgs/msg/Odometry", "nav_msgs/Odometry")
_TF = ("tf2_msgs/msg/TFMessage", "tf2_msgs/TFMessage")
# Optical frame expressed in a ROS body frame (x forward, y left, z up): columns are the optical axes.
_R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _stamp(msg) -> float:
    s = msg.header.stamp
    return float(s.sec) + 1e-9 * float(s.nanosec)


def _transform(tr, where: str) -> np.ndarray:
    t, q = tr.translation, tr.rotation
    return pose_from_quaternion((t.x, t.y, t.z), (q.x, q.y, q.z, q.w), where)


@dataclass
class _Messages:
    """What one pass over a bag's messages collects (``RosbagSource._read``)."""

    color_t: list[float] = field(default_factory=list)
    depth_t: list[float] = field(default_factory=list)
    depth_frame: str | None = None
    depth_encoding: str | None = None
    K: np.ndarray | None = None
    pose_samples: list[tuple[float, np.ndarray]] = field(default_factory=list)
    edges: dict[tuple[str, str], list[tuple[float, np.ndarray]]] = field(
        default_factory=lambda: defaultdict(list)
    )
    static_edges: set[tuple[str, str]] = field(default_factory=set)


class RosbagSource:
    """Frames from a ROS bag (see the module docstring for the topics and conventions)."""

    def __init__(
        self,
        root: str | Path,
        *,
        selection: FrameSelection | None = None,
        depth_scale: float | None = None,
        color_topic: str | None = None,
        depth_topic: str | None = None,
        info_topic: str | None = None,
        pose_topic: str | None = None,
        world_frame: str | None = None,
        camera_frame: str | None = None,
        camera_convention: str = "optical",
        max_dt: float = 0.02,
    ) -> None:
        from rosbags.highlevel import AnyReader, AnyReaderError

        path = Path(root)
        if path.is_file() and path.suffix in (".db3", ".mcap"):
            path = path.parent
        self.path = path
        self.name = f"rosbag:{path}"
        if camera_convention not in ("optical", "ros"):
            raise InvalidInput(f"camera_convention must be 'optical' or 'ros', got {camera_convention!r}")
        self._depth_scale = depth_scale
        self._max_dt = max_dt
        try:
            reader = AnyReader([path])
            reader.open()
        except (AnyReaderError, Exception) as exc:  # rosbags raises several error types for unreadable bags
            raise InvalidInput(f"{path}: cannot open as a ROS 1 or ROS 2 bag ({exc})") from exc
        try:
            topics = {c.topic: c.msgtype for c in reader.connections}
            self.color_topic = color_topic or self._pick(
                topics,
                [t for t, m in topics.items() if (m in _IMAGE or m in _COMPRESSED) and "depth" not in t],
                "colour",
                "color_topic",
            )
            self.depth_topic = depth_topic or self._pick(
                topics, [t for t, m in topics.items() if m in _IMAGE and "depth" in t], "depth", "depth_topic"
            )
            infos = [t for t, m in topics.items() if m in _INFO]
            ns = self.depth_topic.rsplit("/", 1)[0]
            near = [t for t in infos if t.rsplit("/", 1)[0] == ns]
            self.info_topic = info_topic or self._pick(
                topics, near if len(near) == 1 else infos, "camera info", "info_topic"
            )
            poses = [t for t, m in topics.items() if m in _POSE or m in _ODOM]
            if pose_topic is None and len(poses) == 1 and not any(m in _TF for m in topics.values()):
                pose_topic = poses[0]
            for t in (self.color_topic, self.depth_topic, self.info_topic, pose_topic):
                if t is not None and t not in topics:
                    raise InvalidInput(f"{path}: no topic {t!r}; the bag has {sorted(topics)}")
            self.pose_topic = pose_topic
            self._scan(reader, topics, world_frame, camera_frame, camera_convention)
        finally:
            reader.close()
        self._selected = (selection or FrameSelection()).indices(len(self._matches))

    def _pick(self, topics: dict[str, str], candidates: list[str], what: str, option: str) -> str:
        if len(candidates) == 1:
            return candidates[0]
        listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items()))
        if not candidates:
            raise InvalidInput(
                f"{self.path}: no {what} topic found (name it with -o {option}=TOPIC); topics: {listing}"
            )
        raise InvalidInput(
            f"{self.path}: several {what} topics {sorted(candidates)}; choose one with -o {option}=TOPIC "
            "(the same option for ssg inspect and ssg map)"
        )

    def _read(self, reader: Any, conns: list[Any], tf_topics: set[str]) -> _Messages:
        """One pass over the bag: image stamps, the first camera info, pose samples and /tf edges."""
        out = _Messages()
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            where = f"{self.path} topic {conn.topic}"
            if conn.topic == self.color_topic:
                out.color_t.append(_stamp(msg))
            elif conn.topic == self.depth_topic:
                out.depth_t.append(_stamp(msg))
                out.depth_frame = out.depth_frame or msg.header.frame_id
                out.depth_encoding = out.depth_encoding or str(msg.encoding)
            elif conn.topic == self.info_topic:
                if out.K is None:
                    k = getattr(msg, "k", None)
                    k = getattr(msg, "K", None) if k is None else k
                    out.K = check_intrinsics(np.asarray(k, dtype=np.float64).reshape(3, 3), where)
            elif conn.topic == self.pose_topic:
                pose = msg.pose.pose if conn.msgtype in _ODOM else msg.pose
                p, q = pose.position, pose.orientation
                out.pose_samples.append(
                    (_stamp(msg), pose_from_quaternion((p.x, p.y, p.z), (q.x, q.y, q.z, q.w), where))
                )
            elif conn.topic in tf_topics:
                for tr in msg.transforms:
                    key = (tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/"))
                    out.edges[key].append(
                        (_stamp(tr), _transform(tr.transform, f"{where} {key[0]}->{key[1]}"))
                    )
                    if "static" in conn.topic:
                        out.static_edges.add(key)
        return out

    def _scan(self, reader, topics: dict[str, str], world_frame, camera_frame, convention: str) -> None:
        """Read stamps of all images, the camera info and all poses; associate colour with depth and pose."""
        wanted = {self.color_topic, self.depth_topic, self.info_topic}
        tf_topics = {t for t, m in topics.items() if m in _TF}
        if self.pose_topic:
            wanted.add(self.pose_topic)
        else:
            wanted |= tf_topics
        conns = [c for c in reader.connections if c.topic in wanted]
        msgs = self._read(reader, conns, tf_topics)
        color_t, depth_t, depth_frame, K = msgs.color_t, msgs.depth_t, msgs.depth_frame, msgs.K
        pose_samples, edges, static_edges = msgs.pose_samples, msgs.edges, msgs.static_edges
        if K is None:
            raise InvalidInput(f"{self.path}: topic {self.info_topic} has no CameraInfo message")
        if not color_t or not depth_t:
            raise InvalidInput(f"{self.path}: no messages on {self.color_topic} or {self.depth_topic}")
        self.K = K
        self.calibration = self._calibration(K, str(msgs.depth_encoding))
        self._color_order = np.argsort(np.asarray(color_t), kind="stable")
        color_sorted = np.asarray(color_t)[self._color_order]
        d_arr = np.asarray(depth_t)
        d_order = np.argsort(d_arr, kind="stable")
        d_sorted = d_arr[d_order]
        R_fix = np.eye(4)
        if convention == "ros":
            R_fix[:3, :3] = _R_BODY_OPTICAL
        if self.pose_topic:
            pose_samples.sort(key=lambda s: s[0])
            p_times = np.asarray([t for t, _ in pose_samples])

            def pose_at(t: float) -> np.ndarray | None:
                if not len(p_times):
                    return None
                j = _nearest(p_times, t)
                return pose_samples[j][1] if abs(p_times[j] - t) <= max(self._max_dt, 0.05) else None
        else:
            cam = (camera_frame or depth_frame or "").lstrip("/")
            pose_at = _tf_lookup(edges, static_edges, world_frame, cam, max(self._max_dt, 0.05), self.path)
        self._matches: list[tuple[int, int, float, np.ndarray]] = []  # colour ordinal, depth ordinal, t, pose
        for k, t in enumerate(color_sorted):
            jd = _nearest(d_sorted, float(t))
            if abs(d_sorted[jd] - t) > self._max_dt:
                continue
            T = pose_at(float(t))
            if T is None:
                continue
            T = check_pose(T @ R_fix, f"{self.path} pose at t={t:.6f}")
            self._matches.append((int(self._color_order[k]), int(d_order[jd]), float(t), T))
        if not self._matches:
            raise InvalidInput(
                f"{self.path}: no colour message on {self.color_topic} has a depth image and a pose within "
                f"{self._max_dt} s (pose source: {self.pose_topic or '/tf'})"
            )

    def _calibration(self, K: np.ndarray, encoding: str) -> Calibration:
        K_from = f"CameraInfo on {self.info_topic}"
        if self._depth_scale is not None:
            return Calibration(K, K_from, self._depth_scale, "--depth-scale")
        scale = _ENCODING_SCALE.get(encoding.lower())
        where = f"encoding {encoding} on {self.depth_topic}"
        return Calibration(K, K_from, scale, where if scale is not None else f"{where}, decided per image")

    def __len__(self) -> int:
        return len(self._selected)

    def __iter__(self) -> Iterator[Frame]:
        from rosbags.highlevel import AnyReader

        chosen = [self._matches[i] for i in self._selected]
        need_c = {m[0]: k for k, m in enumerate(chosen)}
        need_d: dict[int, list[int]] = defaultdict(list)
        for k, m in enumerate(chosen):
            need_d[m[1]].append(k)
        colours: dict[int, np.ndarray] = {}
        depths: dict[int, np.ndarray] = {}
        next_out = 0
        with AnyReader([self.path]) as reader:
            conns = [c for c in reader.connections if c.topic in (self.color_topic, self.depth_topic)]
            ci = di = 0
            for conn, _, raw in reader.messages(connections=conns):
                if conn.topic == self.color_topic:
                    if ci in need_c:
                        msg = reader.deserialize(raw, conn.msgtype)
                        colours[need_c[ci]] = _decode_colour(
                            msg, conn.msgtype, f"{self.path} {conn.topic} #{ci}"
                        )
                    ci += 1
                else:
                    if di in need_d:
                        msg = reader.deserialize(raw, conn.msgtype)
                        d = _decode_depth(msg, self._depth_scale, f"{self.path} {conn.topic} #{di}")
                        for k in need_d[di]:
                            depths[k] = d
                    di += 1
                # Yield in order as soon as both images of the next frame are in, so memory stays bounded.
                while next_out < len(chosen) and next_out in colours and next_out in depths:
                    pos = self._selected[next_out]
                    yield self._frame(pos, chosen[next_out], colours.pop(next_out), depths.pop(next_out))
                    next_out += 1
        if next_out < len(chosen):
            raise InvalidInput(
                f"{self.path}: bag ended before frame {self._selected[next_out]} could be read"
            )

    def _frame(self, pos: int, match, rgb: np.ndarray, depth: np.ndarray) -> Frame:
        if rgb.shape[:2] != depth.shape:
            raise InvalidInput(
                f"{self.path}: frame {pos}: depth on {self.depth_topic} is {depth.shape[1]}x{depth.shape[0]} but "
                f"colour on {self.color_topic} is {rgb.shape[1]}x{rgb.shape[0]}; expected depth registered to colour"
            )
        return Frame(
            frame_idx=pos, timestamp=match[2], rgb=rgb, depth=depth, K=self.K.copy(), T_world_cam=match[3]
        )


def _nearest(times: np.ndarray, t: float) -> int:
    j = int(np.searchsorted(times, t))
    cands = [k for k in (j - 1, j) if 0 <= k < len(times)]
    return min(cands, key=lambda k: abs(times[k] - t))


def _tf_lookup(edges, static_edges, world_frame: str | None, camera: str, max_dt: float, path: Path):
    """A function t -> T_world_camera composed along the /tf tree, or ``InvalidInput`` when unreachable."""
    if not camera:
        raise InvalidInput(f"{path}: depth images have no frame_id; give camera_frame")
    series = {
        k: (
            np.asarray([t for t, _ in sorted(v, key=lambda s: s[0])]),
            [T for _, T in sorted(v, key=lambda s: s[0])],
        )
        for k, v in edges.items()
    }
    adj: dict[str, list[tuple[str, tuple[str, str], bool]]] = defaultdict(list)
    children = set()
    for parent, child in series:
        adj[parent].append((child, (parent, child), False))
        adj[child].append((parent, (parent, child), True))
        children.add(child)
    if camera not in adj:
        raise InvalidInput(f"{path}: frame {camera!r} is not in /tf; frames: {sorted(adj)}")
    if world_frame is None:
        # The root of the camera's tree: walk up parents.
        world_frame, seen = camera, {camera}
        while True:
            ups = [p for (p, c) in series if c == world_frame and p not in seen]
            if not ups:
                break
            world_frame = ups[0]
            seen.add(world_frame)
    world_frame = world_frame.lstrip("/")
    prev: dict[str, tuple[str, tuple[str, str], bool] | None] = {world_frame: None}
    queue = deque([world_frame])
    while queue:
        f = queue.popleft()
        for nxt, key, inv in adj[f]:
            if nxt not in prev:
                prev[nxt] = (f, key, inv)
                queue.append(nxt)
    if camera not in prev:
        raise InvalidInput(f"{path}: no /tf path from {world_frame!r} to {camera!r}")
    chain = []
    f = camera
    while prev[f] is not None:
        parent, key, inv = prev[f]  # type: ignore[misc]
        chain.append((key, inv))
        f = parent
    chain.reverse()

    def at(t: float) -> np.ndarray | None:
        T = np.eye(4)
        for key, inv in chain:
            times, mats = series[key]
            j = _nearest(times, t)
            if key not in static_edges and abs(times[j] - t) > max_dt:
                return None
            step = mats[j]
            T = T @ (np.linalg.inv(step) if inv else step)
        return T

    return at


def _decode_colour(msg, msgtype: str, where: str) -> np.ndarray:
    import cv2

    if msgtype in _COMPRESSED:
        fmt = str(msg.format).lower()
        if "jpeg" not in fmt and "jpg" not in fmt and "png" not in fmt:
            raise InvalidInput(
                f"{where}: unknown compressed colour format {msg.format!r}; expected jpeg or png"
            )
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise InvalidInput(f"{where}: cannot decode the compressed colour image")
        return np.ascontiguousarray(img[:, :, ::-1])
    enc = str(msg.encoding).lower()
    h, w = int(msg.height), int(msg.width)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
    if enc not in channels:
        raise InvalidInput(
            f"{where}: unknown colour encoding {msg.encoding!r}; expected one of {sorted(channels)}"
        )
    c = channels[enc]
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if data.size < h * int(msg.step) or int(msg.step) < w * c:
        raise InvalidInput(f"{where}: image data is {data.size} bytes, expected {h} rows of {msg.step} bytes")
    img = data[: h * int(msg.step)].reshape(h, int(msg.step))[:, : w * c].reshape(h, w, c)
    if c == 1:
        img = np.repeat(img, 3, axis=2)
    elif enc.startswith("bgr"):
        img = img[:, :, 2::-1]
    else:
        img = img[:, :, :3]
    return np.ascontiguousarray(img)


_ENCODING_SCALE = {"16uc1": 1000.0, "mono16": 1000.0, "32fc1": 1.0}
"""Raw depth units per metre of each depth encoding ROS defines (REP 118: millimetres or metres)."""


def _decode_depth(msg, depth_scale: float | None, where: str) -> np.ndarray:
    enc = str(msg.encoding).lower()
    h, w = int(msg.height), int(msg.width)
    if enc in ("16uc1", "mono16"):
        dtype: np.dtype[Any] = np.dtype(np.uint16)
        scale = _ENCODING_SCALE[enc]
    elif enc == "32fc1":
        dtype, scale = np.dtype(np.float32), _ENCODING_SCALE[enc]
    else:
        raise InvalidInput(
            f"{where}: unknown depth encoding {msg.encoding!r}; expected 16UC1 (mm), mono16 or 32FC1 (m)"
        )
    if msg.is_bigendian:
        dtype = dtype.newbyteorder(">")
    data = np.frombuffer(bytes(msg.data), np.uint8)
    row = w * dtype.itemsize
    if data.size < h * int(msg.step) or int(msg.step) < row:
        raise InvalidInput(f"{where}: depth data is {data.size} bytes, expected {h} rows of {msg.step} bytes")
    raw = data[: h * int(msg.step)].reshape(h, int(msg.step))[:, :row].copy().view(dtype).reshape(h, w)
    d = raw.astype(np.float32) / np.float32(depth_scale or scale)
    d[~np.isfinite(d) | (d < 0)] = 0.0
    return d
