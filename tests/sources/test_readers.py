"""One reader test per format on a fixture the test writes itself, and the readers' errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.errors import InvalidInput
from service.sources import FrameSource, detect_format, open_source

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"
H, W = 24, 32


def _scene(n: int, seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Smooth colour images (resampling stays comparable), depth in metres, rigid camera-to-world poses."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rgbs, depths, poses = [], [], []
    for i in range(n):
        rgb = (
            np.stack([u * 6 + 10 * i, v * 8, np.full_like(u, 40 + 20 * i)], -1).clip(0, 255).astype(np.uint8)
        )
        depth = (0.5 + 0.05 * u + 0.02 * v + 0.1 * i).astype(np.float32)
        depth[0, 0] = 0.0  # one invalid pixel
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
        T[:3, 3] = rng.normal(0, 1, 3)
        rgbs.append(rgb)
        depths.append(depth)
        poses.append(T)
    return rgbs, depths, poses


def _png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img[:, :, ::-1] if img.ndim == 3 else img)


def _quat(T: np.ndarray) -> str:
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x y z w
    return " ".join(f"{x:.9f}" for x in [*T[:3, 3], *q])


def _mat_txt(T: np.ndarray) -> str:
    return "\n".join(" ".join(f"{x:.9f}" for x in row) for row in T) + "\n"


def _inspect_json(spec: str, *args: str) -> list[dict]:
    """``ssg inspect SPEC --json``: one JSON object per frame with exactly the documented keys."""
    import json

    from typer.testing import CliRunner

    from service.cli import app

    result = CliRunner().invoke(app, ["inspect", spec, "--json", *args])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in result.stdout.splitlines() if line.strip()]
    for r in rows:
        assert set(r) == {"frame_idx", "timestamp", "width", "height", "depth_range", "pose"}
        assert len(r["pose"]) == 4 and all(len(row) == 4 for row in r["pose"])
    return rows


def _check_inspect(spec: str, frames, *args: str) -> None:
    rows = _inspect_json(spec, *args)
    assert [r["frame_idx"] for r in rows] == [f.frame_idx for f in frames]
    for r, f in zip(rows, frames, strict=True):
        assert (r["width"], r["height"]) == (f.width, f.height)
        valid = f.depth[f.depth > 0]
        assert r["depth_range"] == pytest.approx([float(valid.min()), float(valid.max())], abs=1e-4)
        np.testing.assert_allclose(r["pose"], f.T_world_cam, atol=1e-6)
        assert r["timestamp"] == pytest.approx(f.timestamp)


def _check(frames, rgbs, depths, poses, idx, *, scale: float, rgb_tol: float = 0.0) -> None:
    assert [f.frame_idx for f in frames] == idx
    for f in frames:
        assert f.rgb.dtype == np.uint8 and f.rgb.shape == (H, W, 3)
        assert f.depth.dtype == np.float32
        assert np.abs(f.depth - depths[f.frame_idx]).max() <= 1.0 / scale + 1e-6
        assert f.depth[0, 0] == 0.0
        np.testing.assert_allclose(f.T_world_cam, poses[f.frame_idx], atol=1e-6)
        assert np.abs(f.rgb.astype(int) - rgbs[f.frame_idx]).mean() <= rgb_tol


# ----------------------------------------------------------------------------------------------- formats


def test_sim_sample_with_stride_keeps_original_indices() -> None:
    src = open_source(f"sim:{SAMPLE}", stride=5)
    assert isinstance(src, FrameSource)
    frames = list(src)
    assert len(src) == 2 and [f.frame_idx for f in frames] == [0, 5]
    assert frames[1].timestamp == pytest.approx(0.5)
    assert frames[0].depth.shape == (240, 320) and frames[0].instances is not None
    assert detect_format(SAMPLE) == "sim"
    assert [f.frame_idx for f in open_source(str(SAMPLE), start=2, end=5)] == [2, 3, 4]
    _check_inspect(f"sim:{SAMPLE}", frames, "--stride", "5")


def test_tum_associates_by_timestamp(tmp_path: Path) -> None:
    rgbs, depths, poses = _scene(4)
    root = tmp_path / "rgbd_dataset_freiburg1_desk"
    rgb_lines, depth_lines, gt_lines = ["# colour images"], ["# depth"], ["# timestamp tx ty tz qx qy qz qw"]
    for i in range(4):
        t = 1305031100.0 + i * 0.1
        _png(root / f"rgb/{t:.6f}.png", rgbs[i])
        _png(root / f"depth/{t + 0.004:.6f}.png", np.round(depths[i] * 5000).astype(np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
        gt_lines.append(f"{t - 0.003:.4f} {_quat(poses[i])}")
        gt_lines.append(f"{t + 0.05:.4f} {_quat(np.eye(4))}")  # a pose between frames, not the nearest
    # A colour frame far from every depth frame is dropped by the association.
    _png(root / "rgb/orphan.png", rgbs[0])
    rgb_lines.append("1305031200.000000 rgb/orphan.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    src = open_source(f"tum:{root}")
    assert len(src) == 4 and detect_format(root) == "tum"
    frames = list(src)
    _check(frames, rgbs, depths, poses, [0, 1, 2, 3], scale=5000)
    np.testing.assert_allclose(frames[0].K, [[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])
    assert frames[1].timestamp == pytest.approx(1305031100.1)
    (root / "calibration.txt").write_text("100 101 15.5 11.5\n")
    assert next(iter(open_source(str(root), stride=2))).K[1, 1] == 101
    assert [f.frame_idx for f in open_source(str(root), stride=2)] == [0, 2]
    _check_inspect(f"tum:{root}", list(open_source(str(root), stride=2)), "--stride", "2")


def test_replica_nice_slam_layout(tmp_path: Path) -> None:
    rgbs, depths, poses = _scene(3)
    root = tmp_path / "room0"
    for i in range(3):
        _png(root / f"results/frame{i:06d}.jpg", rgbs[i])
        _png(root / f"results/depth{i:06d}.png", np.round(depths[i] * 6553.5).astype(np.uint16))
    (root / "traj.txt").write_text("".join(" ".join(f"{x:.9f}" for x in T.reshape(-1)) + "\n" for T in poses))
    frames = list(open_source(f"replica:{root}"))
    _check(frames, rgbs, depths, poses, [0, 1, 2], scale=6553.5, rgb_tol=6.0)
    np.testing.assert_allclose(frames[0].K, [[600, 0, 599.5], [0, 600, 339.5], [0, 0, 1]])
    custom = open_source(f"replica:{root}", intrinsics=(30.0, 30.0, 15.5, 11.5), depth_scale=1000.0)
    f0 = next(iter(custom))
    assert f0.K[0, 0] == 30.0 and f0.depth[5, 5] == pytest.approx(depths[0][5, 5] * 6.5535, abs=1e-3)
    assert detect_format(root) == "replica"
    _check_inspect(str(root), frames)


def test_scannet_registers_larger_colour_onto_depth(tmp_path: Path) -> None:
    rgbs, depths, poses = _scene(3)
    root = tmp_path / "scene0000_00"
    for i in range(3):
        big = cv2.resize(rgbs[i], (2 * W, 2 * H), interpolation=cv2.INTER_LINEAR)
        _png(root / f"color/{i}.png", big)
        _png(root / f"depth/{i}.png", np.round(depths[i] * 1000).astype(np.uint16))
        (root / "pose").mkdir(parents=True, exist_ok=True)
        (root / f"pose/{i}.txt").write_text(_mat_txt(poses[i]))
    k_d = np.array([[30.0, 0, (W - 1) / 2, 0], [0, 30.0, (H - 1) / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    k_c = k_d.copy()
    k_c[:2] *= 2
    k_c[0, 2], k_c[1, 2] = (2 * W - 1) / 2, (2 * H - 1) / 2
    (root / "intrinsic").mkdir()
    (root / "intrinsic/intrinsic_depth.txt").write_text(_mat_txt(k_d))
    (root / "intrinsic/intrinsic_color.txt").write_text(_mat_txt(k_c))
    frames = list(open_source(f"scannet:{root}"))
    _check(frames, rgbs, depths, poses, [0, 1, 2], scale=1000, rgb_tol=6.0)
    np.testing.assert_allclose(frames[0].K, k_d[:3, :3])
    assert detect_format(root) == "scannet"
    _check_inspect(f"scannet:{root}", frames)


def test_3rscan_sequence(tmp_path: Path) -> None:
    rgbs, depths, poses = _scene(2)
    root = tmp_path / "0cac7578-8d6f-2d13-8c2d-bfa7a04f8af3"
    seq = root / "sequence"
    for i in range(2):
        _png(seq / f"frame-{i:06d}.color.jpg", rgbs[i])
        _png(seq / f"frame-{i:06d}.depth.pgm", np.round(depths[i] * 1000).astype(np.uint16))
        (seq / f"frame-{i:06d}.pose.txt").write_text(_mat_txt(poses[i]))
    k = f"30 0 {(W - 1) / 2} 0 0 30 {(H - 1) / 2} 0 0 0 1 0 0 0 0 1"
    (seq / "_info.txt").write_text(
        "m_versionNumber = 4\nm_sensorName = StructureSDK\n"
        f"m_colorWidth = {W}\nm_colorHeight = {H}\nm_depthWidth = {W}\nm_depthHeight = {H}\nm_depthShift = 1000\n"
        f"m_calibrationColorIntrinsic = {k}\nm_calibrationDepthIntrinsic = {k}\nm_frames.size = 2\n"
    )
    frames = list(open_source(f"3rscan:{root}"))
    _check(frames, rgbs, depths, poses, [0, 1], scale=1000, rgb_tol=6.0)
    assert detect_format(root) == "3rscan"
    _check_inspect(f"3rscan:{root}", frames)


def _ros_messages(ts, rgbs, depths, *, colour_enc: str, depth_enc: str, frame_id: str):
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    Image = ts.types["sensor_msgs/msg/Image"]
    out = []
    for i in range(len(rgbs)):
        sec, nsec = 100 + i, 0
        extra = {"seq": i} if "seq" in Header.__dataclass_fields__ else {}
        hdr = Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame_id, **extra)
        rgb = rgbs[i][:, :, ::-1] if colour_enc == "bgr8" else rgbs[i]
        if depth_enc == "16UC1":
            draw = np.round(depths[i] * 1000).astype(np.uint16)
        else:
            draw = depths[i].astype(np.float32)
        img = Image(
            header=hdr,
            height=H,
            width=W,
            encoding=colour_enc,
            is_bigendian=0,
            step=W * 3,
            data=np.ascontiguousarray(rgb).reshape(-1),
        )
        dep_hdr = Header(stamp=Time(sec=sec, nanosec=5_000_000), frame_id=frame_id, **extra)
        dep = Image(
            header=dep_hdr,
            height=H,
            width=W,
            encoding=depth_enc,
            is_bigendian=0,
            step=W * draw.itemsize,
            data=np.frombuffer(draw.tobytes(), np.uint8),
        )
        out.append((sec * 10**9 + nsec, img, dep, hdr))
    return out


def _camera_info(ts, hdr):
    Info = ts.types["sensor_msgs/msg/CameraInfo"]
    Roi = ts.types["sensor_msgs/msg/RegionOfInterest"]
    k = np.array([30.0, 0, 15.5, 0, 30.0, 11.5, 0, 0, 1])
    # ROS 1 spells the matrices in upper case (K, D, R, P), ROS 2 in lower case.
    up = "K" in Info.__dataclass_fields__
    mats = {"d": np.zeros(5), "k": k, "r": np.eye(3).reshape(-1), "p": np.zeros(12)}
    mats = {(n.upper() if up else n): v for n, v in mats.items()}
    return Info(
        header=hdr,
        height=H,
        width=W,
        distortion_model="plumb_bob",
        binning_x=0,
        binning_y=0,
        roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        **mats,
    )


def _tf(ts, hdr_stamp, parent: str, child: str, T: np.ndarray):
    TS = ts.types["geometry_msgs/msg/TransformStamped"]
    Tr = ts.types["geometry_msgs/msg/Transform"]
    V = ts.types["geometry_msgs/msg/Vector3"]
    Q = ts.types["geometry_msgs/msg/Quaternion"]
    Header = ts.types["std_msgs/msg/Header"]
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return TS(
        header=Header(stamp=hdr_stamp, frame_id=parent),
        child_frame_id=child,
        transform=Tr(
            translation=V(x=T[0, 3], y=T[1, 3], z=T[2, 3]), rotation=Q(x=q[0], y=q[1], z=q[2], w=q[3])
        ),
    )


def test_rosbag2_with_tf_tree(tmp_path: Path) -> None:
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    rgbs, depths, poses = _scene(3)
    world_odom = np.eye(4)
    world_odom[:3, 3] = [1.0, 2.0, 0.0]
    TFMessage = ts.types["tf2_msgs/msg/TFMessage"]
    bag = tmp_path / "bag2"
    with Writer(bag, version=9) as w:
        c_rgb = w.add_connection("/camera/color/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        c_dep = w.add_connection(
            "/camera/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image", typestore=ts
        )
        c_info = w.add_connection(
            "/camera/aligned_depth_to_color/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts
        )
        c_tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ts)
        c_static = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=ts)
        msgs = _ros_messages(
            ts, rgbs, depths, colour_enc="rgb8", depth_enc="16UC1", frame_id="camera_optical"
        )
        t0 = msgs[0][3]
        w.write(
            c_static,
            msgs[0][0],
            ts.serialize_cdr(
                TFMessage(transforms=[_tf(ts, t0.stamp, "map", "odom", world_odom)]), "tf2_msgs/msg/TFMessage"
            ),
        )
        w.write(c_info, msgs[0][0], ts.serialize_cdr(_camera_info(ts, t0), "sensor_msgs/msg/CameraInfo"))
        for i, (t, img, dep, hdr) in enumerate(msgs):
            odom_cam = np.linalg.inv(world_odom) @ poses[i]
            tf = TFMessage(transforms=[_tf(ts, hdr.stamp, "odom", "camera_optical", odom_cam)])
            w.write(c_tf, t, ts.serialize_cdr(tf, "tf2_msgs/msg/TFMessage"))
            w.write(c_rgb, t, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))
            w.write(c_dep, t + 5_000_000, ts.serialize_cdr(dep, "sensor_msgs/msg/Image"))
    assert detect_format(bag) == "rosbag"
    src = open_source(f"rosbag:{bag}")
    frames = list(src)
    _check(frames, rgbs, depths, poses, [0, 1, 2], scale=1000)
    np.testing.assert_allclose(frames[0].K, [[30, 0, 15.5], [0, 30, 11.5], [0, 0, 1]])
    assert [f.timestamp for f in frames] == [100.0, 101.0, 102.0]
    assert src.calibration.describe() == [
        "intrinsics fx=30 fy=30 cx=15.5 cy=11.5 (CameraInfo on /camera/aligned_depth_to_color/camera_info)",
        "depth scale 1000 raw units per metre (encoding 16UC1 on /camera/aligned_depth_to_color/image_raw)",
    ]
    assert [f.frame_idx for f in open_source(f"rosbag:{bag}", start=1)] == [1, 2]
    _check_inspect(f"rosbag:{bag}", frames[1:], "--start", "1", "-o", "world_frame=map")


def test_rosbag1_with_pose_topic_and_float_depth(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    rgbs, depths, poses = _scene(2, seed=3)
    Pose = ts.types["geometry_msgs/msg/Pose"]
    PoseStamped = ts.types["geometry_msgs/msg/PoseStamped"]
    P = ts.types["geometry_msgs/msg/Point"]
    Q = ts.types["geometry_msgs/msg/Quaternion"]
    bag = tmp_path / "rec.bag"
    with Writer(bag) as w:
        c_rgb = w.add_connection("/rgb/image", "sensor_msgs/msg/Image", typestore=ts)
        c_dep = w.add_connection("/depth/image", "sensor_msgs/msg/Image", typestore=ts)
        c_info = w.add_connection("/depth/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        c_pose = w.add_connection("/camera_pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        msgs = _ros_messages(ts, rgbs, depths, colour_enc="bgr8", depth_enc="32FC1", frame_id="cam")
        w.write(
            c_info, msgs[0][0], ts.serialize_ros1(_camera_info(ts, msgs[0][3]), "sensor_msgs/msg/CameraInfo")
        )
        for i, (t, img, dep, hdr) in enumerate(msgs):
            q = Rotation.from_matrix(poses[i][:3, :3]).as_quat()
            x, y, z = poses[i][:3, 3]
            ps = PoseStamped(
                header=hdr,
                pose=Pose(position=P(x=x, y=y, z=z), orientation=Q(x=q[0], y=q[1], z=q[2], w=q[3])),
            )
            w.write(c_pose, t, ts.serialize_ros1(ps, "geometry_msgs/msg/PoseStamped"))
            w.write(c_rgb, t, ts.serialize_ros1(img, "sensor_msgs/msg/Image"))
            w.write(c_dep, t, ts.serialize_ros1(dep, "sensor_msgs/msg/Image"))
    src = open_source(str(bag))
    frames = list(src)
    assert src.calibration.depth_scale == 1.0
    assert src.calibration.depth_scale_from == "encoding 32FC1 on /depth/image"
    assert open_source(str(bag), depth_scale=2.0).calibration.depth_scale_from == "--depth-scale"
    _check(frames, rgbs, depths, poses, [0, 1], scale=1e6)
    _check_inspect(str(bag), frames, "-o", "pose_topic=/camera_pose")
    # camera_convention="ros" rotates a body-frame pose (x forward) into the optical convention.
    f_ros = next(iter(open_source(f"rosbag:{bag}", camera_convention="ros")))
    np.testing.assert_allclose(f_ros.T_world_cam[:3, 2], poses[0][:3, 0], atol=1e-6)


# ----------------------------------------------------------------------------------------------- errors


def test_unknown_format_and_missing_path() -> None:
    with pytest.raises(InvalidInput, match="unknown source format 'kinect'"):
        open_source("kinect:/tmp/x")
    with pytest.raises(InvalidInput, match="no such file"):
        open_source("tum:/nonexistent/seq")
    with pytest.raises(InvalidInput, match="no such file"):
        open_source("/nonexistent/seq")
    with pytest.raises(InvalidInput, match="no option"):
        open_source(f"sim:{SAMPLE}", color_topic="/x")
    with pytest.raises(InvalidInput, match="stride"):
        open_source(f"sim:{SAMPLE}", stride=0)


def test_inspect_reports_a_bad_source_without_a_traceback() -> None:
    from typer.testing import CliRunner

    from service.cli import app

    result = CliRunner().invoke(app, ["inspect", "kinect:/tmp/x"])
    assert isinstance(result.exception, InvalidInput)
    assert "unknown source format 'kinect'" in str(result.exception)


def test_unrecognised_directory(tmp_path: Path) -> None:
    with pytest.raises(InvalidInput, match="matches no known layout"):
        open_source(str(tmp_path))


def test_tum_missing_depth_list(tmp_path: Path) -> None:
    (tmp_path / "rgb.txt").write_text("1.0 rgb/1.png\n")
    (tmp_path / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0 1\n")
    with pytest.raises(InvalidInput, match=r"depth\.txt: file is missing"):
        open_source(f"tum:{tmp_path}")


def test_tum_missing_image_file_is_named(tmp_path: Path) -> None:
    (tmp_path / "rgb.txt").write_text("1.0 rgb/1.png\n")
    (tmp_path / "depth.txt").write_text("1.0 depth/1.png\n")
    (tmp_path / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0 1\n")
    src = open_source(f"tum:{tmp_path}")
    with pytest.raises(InvalidInput, match=r"rgb/1\.png: file is missing"):
        list(src)


def test_tum_non_unit_quaternion(tmp_path: Path) -> None:
    (tmp_path / "rgb.txt").write_text("1.0 rgb/1.png\n")
    (tmp_path / "depth.txt").write_text("1.0 depth/1.png\n")
    (tmp_path / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0 2\n")
    with pytest.raises(InvalidInput, match="not rigid"):
        open_source(f"tum:{tmp_path}")


def _replica(root: Path, n_rgb: int, n_depth: int, n_pose: int, depth_shape=(H, W)) -> None:
    rgbs, _depths, poses = _scene(max(n_rgb, n_depth, n_pose, 1))
    for i in range(n_rgb):
        _png(root / f"results/frame{i:06d}.jpg", rgbs[i])
    for i in range(n_depth):
        _png(root / f"results/depth{i:06d}.png", np.zeros(depth_shape, np.uint16))
    (root / "traj.txt").write_text("".join(" ".join(map(str, T.reshape(-1))) + "\n" for T in poses[:n_pose]))


def test_replica_mismatched_counts(tmp_path: Path) -> None:
    _replica(tmp_path, 3, 2, 3)
    with pytest.raises(InvalidInput, match="mismatched counts: 3 colour images, 2 depth images"):
        open_source(f"replica:{tmp_path}")


def test_replica_depth_and_colour_sizes_differ(tmp_path: Path) -> None:
    _replica(tmp_path, 1, 1, 1, depth_shape=(H // 2, W // 2))
    with pytest.raises(InvalidInput, match=r"depth000000\.png.*depth is 16x12 but colour is 32x24"):
        list(open_source(f"replica:{tmp_path}"))


def _scannet(root: Path, pose: np.ndarray) -> None:
    _png(root / "color/0.png", np.zeros((H, W, 3), np.uint8))
    _png(root / "depth/0.png", np.zeros((H, W), np.uint16))
    (root / "pose").mkdir(parents=True)
    (root / "pose/0.txt").write_text(_mat_txt(pose))
    (root / "intrinsic").mkdir()
    (root / "intrinsic/intrinsic_depth.txt").write_text(_mat_txt(np.diag([30.0, 30.0, 1.0, 1.0])))


def test_scannet_non_finite_pose_names_the_file(tmp_path: Path) -> None:
    _scannet(tmp_path, np.full((4, 4), -np.inf))
    with pytest.raises(InvalidInput, match=r"pose/0\.txt: pose has non-finite values"):
        open_source(f"scannet:{tmp_path}")


def test_scannet_can_skip_lost_tracking_frames(tmp_path: Path) -> None:
    _scannet(tmp_path, np.eye(4))
    _png(tmp_path / "color/1.png", np.zeros((H, W, 3), np.uint8))
    _png(tmp_path / "depth/1.png", np.full((H, W), 1000, np.uint16))
    (tmp_path / "pose/1.txt").write_text(_mat_txt(np.full((4, 4), -np.inf)))
    _png(tmp_path / "color/2.png", np.zeros((H, W, 3), np.uint8))
    _png(tmp_path / "depth/2.png", np.full((H, W), 2000, np.uint16))
    (tmp_path / "pose/2.txt").write_text(_mat_txt(np.eye(4)))
    frames = list(open_source(f"scannet:{tmp_path}", skip_invalid_poses=True))
    assert [f.frame_idx for f in frames] == [0, 2]
    assert [
        r["frame_idx"] for r in _inspect_json(f"scannet:{tmp_path}", "-o", "skip_invalid_poses=true")
    ] == [
        0,
        2,
    ]
    assert frames[1].depth[3, 3] == pytest.approx(2.0)
    with pytest.raises(InvalidInput, match=r"pose/1\.txt: pose has non-finite values"):
        open_source(f"scannet:{tmp_path}")


def test_scannet_non_rigid_pose(tmp_path: Path) -> None:
    _scannet(tmp_path, np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(InvalidInput, match=r"pose/0\.txt: pose is not rigid"):
        open_source(f"scannet:{tmp_path}")


def test_unreadable_image_encoding(tmp_path: Path) -> None:
    _scannet(tmp_path, np.eye(4))
    (tmp_path / "depth/0.png").write_bytes(b"not a png")
    with pytest.raises(InvalidInput, match=r"depth/0\.png: cannot decode image"):
        list(open_source(f"scannet:{tmp_path}"))
    _png(tmp_path / "depth/0.png", np.zeros((H, W, 3), np.uint8))
    with pytest.raises(InvalidInput, match=r"depth image must have one channel"):
        list(open_source(f"scannet:{tmp_path}"))


def test_rosbag_unknown_encoding(tmp_path: Path) -> None:
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    rgbs, depths, _poses = _scene(1)
    bag = tmp_path / "bad"
    msgs = _ros_messages(ts, rgbs, depths, colour_enc="yuv422", depth_enc="16UC1", frame_id="cam")
    t, img, dep, hdr = msgs[0]
    Pose = ts.types["geometry_msgs/msg/Pose"]
    PoseStamped = ts.types["geometry_msgs/msg/PoseStamped"]
    P, Q = ts.types["geometry_msgs/msg/Point"], ts.types["geometry_msgs/msg/Quaternion"]
    with Writer(bag, version=9) as w:
        c_rgb = w.add_connection("/color", "sensor_msgs/msg/Image", typestore=ts)
        c_dep = w.add_connection("/depth", "sensor_msgs/msg/Image", typestore=ts)
        c_info = w.add_connection("/info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        c_pose = w.add_connection("/pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        w.write(c_info, t, ts.serialize_cdr(_camera_info(ts, hdr), "sensor_msgs/msg/CameraInfo"))
        ps = PoseStamped(
            header=hdr, pose=Pose(position=P(x=0.0, y=0.0, z=0.0), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0))
        )
        w.write(c_pose, t, ts.serialize_cdr(ps, "geometry_msgs/msg/PoseStamped"))
        w.write(c_rgb, t, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))
        w.write(c_dep, t, ts.serialize_cdr(dep, "sensor_msgs/msg/Image"))
    src = open_source(f"rosbag:{bag}")
    with pytest.raises(InvalidInput, match="unknown colour encoding 'yuv422'"):
        list(src)
    with pytest.raises(InvalidInput, match="no topic '/nothere'"):
        open_source(f"rosbag:{bag}", color_topic="/nothere")
