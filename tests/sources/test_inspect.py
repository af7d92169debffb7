"""``ssg inspect`` says which intrinsics and depth scale it chose and warns when depth looks read at a wrong
scale; the depth check itself on fixed samples."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from service.cli import app
from service.sources.base import depth_warnings

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"


def _tum_millimetres(root: Path, n: int = 3) -> None:
    """A TUM-layout sequence whose depth PNGs hold millimetres (1.8-5.8 m), not TUM's 1/5000 m."""
    u, v = np.meshgrid(np.arange(32), np.arange(24))
    lines = {"rgb": [], "depth": [], "gt": []}
    for i in range(n):
        t = 100.0 + 0.1 * i
        depth_m = 1.8 + 4.0 * (u / 31.0) * (v / 23.0)
        (root / "rgb").mkdir(parents=True, exist_ok=True)
        (root / "depth").mkdir(exist_ok=True)
        assert cv2.imwrite(str(root / f"rgb/{i}.png"), np.full((24, 32, 3), 90, np.uint8))
        assert cv2.imwrite(str(root / f"depth/{i}.png"), np.round(depth_m * 1000).astype(np.uint16))
        lines["rgb"].append(f"{t:.3f} rgb/{i}.png")
        lines["depth"].append(f"{t:.3f} depth/{i}.png")
        lines["gt"].append(f"{t:.3f} 0 0 {0.1 * i} 0 0 0 1")
    for name, rows in (("rgb", lines["rgb"]), ("depth", lines["depth"]), ("groundtruth", lines["gt"])):
        (root / f"{name}.txt").write_text("\n".join(rows) + "\n")


def test_inspect_shows_the_calibration_it_chose(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg2_xyz"
    _tum_millimetres(root)
    out = CliRunner().invoke(app, ["inspect", f"tum:{root}", "--depth-scale", "1000"])
    assert out.exit_code == 0, out.output
    lines = out.stdout.splitlines()
    assert lines[1] == (
        "intrinsics fx=520.9 fy=521 cx=325.1 cy=249.7 (published freiburg2 calibration, picked by the folder name)"
    )
    assert lines[2] == "depth scale 1000 raw units per metre (--depth-scale)"
    assert lines[3].startswith("up axis: auto (estimated") and "the format's default" in lines[3]
    assert "warning" not in out.output
    sim = CliRunner().invoke(app, ["inspect", f"sim:{SAMPLE}", "--end", "1"])
    assert sim.exit_code == 0, sim.output
    assert (
        sim.stdout.splitlines()[2]
        == f"depth scale 1000 raw units per metre ({SAMPLE / 'meta.json'} depth_scale)"
    )
    assert sim.stdout.splitlines()[3].startswith("up axis: (+0.000, +0.000, +1.000): the source says so")
    assert sim.stdout.splitlines()[4].startswith("#0 ")
    assert "warning" not in sim.output


def test_inspect_warns_of_millimetre_depth_read_at_the_tum_scale(tmp_path: Path) -> None:
    root = tmp_path / "mine"
    _tum_millimetres(root)
    out = CliRunner().invoke(app, ["inspect", str(root), "--json"])
    assert out.exit_code == 0, out.output
    assert len(out.stdout.splitlines()) == 3  # the frames only; the rest went to stderr
    assert "depth scale 5000 raw units per metre (TUM's default)" in out.stderr
    assert "TUM's default: the folder name names no camera" in out.stderr
    (warning,) = [ln for ln in out.stderr.splitlines() if ln.startswith("warning:")]
    assert warning.startswith(
        "warning: depth looks implausible at 5000 raw units per metre: 99% of the depth is within 1.076 m (median 0.506 m), unlikely"
    )
    assert (
        "likely fix: --depth-scale 1000 (millimetres: ScanNet, 3RScan, RealSense, 16-bit ROS depth) would give"
        in warning
    )
    assert "depth 1.800-5.800 m" in warning


def test_depth_warnings_bounds() -> None:
    rng = np.random.default_rng(0)
    room = rng.uniform(0.8, 4.5, 5000)
    assert depth_warnings(room, 1000.0) == []
    (tiny,) = depth_warnings(room / 50, 1000.0)  # millimetres read as 1/50 mm
    assert "median depth 0.05" in tiny and "below 0.2 m" in tiny
    (huge,) = depth_warnings(room * 1000, 1.0)  # millimetres read as metres
    assert "beyond 20 m" in huge and "--depth-scale 1000 (millimetres" in huge
    (unknown,) = depth_warnings(room * 1000, None)
    assert unknown.endswith("likely fix: check the recording's depth unit and pass it with --depth-scale")
    assert depth_warnings(np.zeros(10), 1000.0) == [
        "no valid depth in the frames looked at (every pixel is 0, negative or not finite)"
    ]


@pytest.mark.parametrize("args", [["--stride", "0"], ["--start", "-1"], ["-o", "novalue"]])
def test_map_refuses_bad_source_options_like_inspect(args: list[str]) -> None:
    for cmd in (["inspect", f"sim:{SAMPLE}"], ["map", "--source", f"sim:{SAMPLE}", "--map-id", "m"]):
        out = CliRunner().invoke(app, [*cmd, *args])
        assert out.exit_code != 0
        assert (
            ("must be KEY=VALUE" in str(out.exception))
            if args[0] == "-o"
            else ("Invalid value" in out.output)
        )


def test_map_refuses_source_options_on_the_spool() -> None:
    out = CliRunner().invoke(app, ["map", "--source", "spool:m", "--map-id", "m", "--stride", "2"])
    assert out.exit_code != 0
    assert "spooled frames are mapped as they were ingested" in str(out.exception)


def test_a_bag_with_two_colour_topics_names_the_option_that_chooses(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore
    from scipy.spatial.transform import Rotation

    from service.errors import InvalidInput
    from service.sources import open_source
    from tests.sources.test_readers import _camera_info, _ros_messages, _scene

    ts = get_typestore(Stores.ROS1_NOETIC)
    rgbs, depths, poses = _scene(2, seed=4)
    Pose, PoseStamped = ts.types["geometry_msgs/msg/Pose"], ts.types["geometry_msgs/msg/PoseStamped"]
    P, Q = ts.types["geometry_msgs/msg/Point"], ts.types["geometry_msgs/msg/Quaternion"]
    bag = tmp_path / "two.bag"
    with Writer(bag) as w:
        c_rgb = w.add_connection("/front/image", "sensor_msgs/msg/Image", typestore=ts)
        c_rgb2 = w.add_connection("/rear/image", "sensor_msgs/msg/Image", typestore=ts)
        c_dep = w.add_connection("/depth/image", "sensor_msgs/msg/Image", typestore=ts)
        c_info = w.add_connection("/depth/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        c_pose = w.add_connection("/camera_pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        msgs = _ros_messages(ts, rgbs, depths, colour_enc="rgb8", depth_enc="16UC1", frame_id="cam")
        info = ts.serialize_ros1(_camera_info(ts, msgs[0][3]), "sensor_msgs/msg/CameraInfo")
        w.write(c_info, msgs[0][0], info)
        for i, (t, img, dep, hdr) in enumerate(msgs):
            q = Rotation.from_matrix(poses[i][:3, :3]).as_quat()
            x, y, z = poses[i][:3, 3]
            pose = Pose(position=P(x=x, y=y, z=z), orientation=Q(x=q[0], y=q[1], z=q[2], w=q[3]))
            w.write(
                c_pose,
                t,
                ts.serialize_ros1(PoseStamped(header=hdr, pose=pose), "geometry_msgs/msg/PoseStamped"),
            )
            w.write(c_rgb, t, ts.serialize_ros1(img, "sensor_msgs/msg/Image"))
            w.write(c_rgb2, t, ts.serialize_ros1(img, "sensor_msgs/msg/Image"))
            w.write(c_dep, t, ts.serialize_ros1(dep, "sensor_msgs/msg/Image"))
    with pytest.raises(
        InvalidInput,
        match=r"several colour topics \['/front/image', '/rear/image'\]; choose one with -o color_topic=TOPIC",
    ):
        open_source(str(bag))
    out = CliRunner().invoke(app, ["inspect", str(bag), "-o", "color_topic=/rear/image", "--json"])
    assert out.exit_code == 0, out.output
    assert len(out.stdout.splitlines()) == 2
