"""RGB-D frame sources: generated sequences and readers for the formats users have.

``open_source("FORMAT:PATH")`` (or a bare path whose format is detected) returns a ``FrameSource``.
Formats: ``sim`` (``service.sources.sim``), ``tum``, ``replica``, ``scannet``, ``3rscan``, ``rosbag``.
Frame ``index`` is the position in the original sequence, so a stride of 5 yields 0, 5, 10, ...
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Any

from service.errors import InvalidInput
from service.sources.base import FrameSelection, FrameSource

FORMATS: tuple[str, ...] = ("sim", "tum", "replica", "scannet", "3rscan", "rosbag")

__all__ = ["FORMATS", "FrameSelection", "FrameSource", "detect_format", "open_source"]


def detect_format(path: Path) -> str:
    """The format of a dataset directory or bag file, from the files it holds.

    Raises:
        InvalidInput: the path is missing or matches no known layout.
    """
    if not path.exists():
        raise InvalidInput(f"{path}: no such file or directory")
    if path.is_file():
        if path.suffix in (".bag", ".mcap", ".db3"):
            return "rosbag"
        raise InvalidInput(
            f"{path}: cannot tell the format of this file; write FORMAT:PATH with one of {FORMATS}"
        )
    if (path / "meta.json").is_file() and (path / "frames.json").is_file():
        return "sim"
    if (path / "metadata.yaml").is_file():
        return "rosbag"
    if (path / "rgb.txt").is_file() and (path / "depth.txt").is_file():
        return "tum"
    if (path / "results").is_dir() and (path / "traj.txt").is_file():
        return "replica"
    if (path / "color").is_dir() and (path / "pose").is_dir():
        return "scannet"
    if (path / "sequence").is_dir() or (path / "_info.txt").is_file():
        return "3rscan"
    raise InvalidInput(
        f"{path}: matches no known layout (sim, TUM, Replica/NICE-SLAM, ScanNet, 3RScan, ROS bag); "
        f"write FORMAT:PATH with one of {FORMATS}"
    )


def open_source(
    spec: str,
    *,
    stride: int = 1,
    start: int = 0,
    end: int | None = None,
    depth_scale: float | None = None,
    **options: object,
) -> FrameSource:
    """Open ``FORMAT:PATH`` (or a path whose format is detected) as a frame source.

    Args:
        spec: ``sim:DIR``, ``tum:DIR``, ``replica:DIR``, ``scannet:DIR``, ``3rscan:DIR``, ``rosbag:PATH``, or a path.
        stride: yield every ``stride``-th frame.
        start: first position in the original sequence.
        end: position to stop before (``None``: to the end).
        depth_scale: raw depth units per metre, overriding the format's default.
        **options: format-specific options (rosbag topics, Replica intrinsics).

    Raises:
        InvalidInput: unknown format, missing path, or invalid files.
    """
    fmt, sep, rest = spec.partition(":")
    if sep and fmt.lower() in FORMATS:
        fmt, path = fmt.lower(), Path(rest)
        if not path.exists():
            raise InvalidInput(f"{path}: no such file or directory (source {spec!r})")
    elif sep and len(fmt) > 1 and not Path(spec).exists():
        raise InvalidInput(f"unknown source format {fmt!r} in {spec!r}; expected one of {FORMATS} or a path")
    else:
        path = Path(spec)
        fmt = detect_format(path)
    sel = FrameSelection(stride=stride, start=start, end=end)
    if depth_scale is not None and not depth_scale > 0:
        raise InvalidInput(f"depth_scale must be > 0, got {depth_scale}")
    factory = _factory(fmt)
    allowed = set(inspect.signature(factory).parameters) - {"root", "selection", "depth_scale"}
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise InvalidInput(f"format {fmt!r} has no option(s) {unknown}; it takes {sorted(allowed) or 'none'}")
    return factory(path, selection=sel, depth_scale=depth_scale, **options)


def _factory(fmt: str) -> Callable[..., Any]:
    if fmt == "sim":
        from service.sources.sim import SimSource

        return SimSource
    if fmt == "rosbag":
        from service.sources.rosbag import RosbagSource

        return RosbagSource
    from service.sources import files

    readers: dict[str, Callable[..., Any]] = {
        "tum": files.tum_source,
        "replica": files.replica_source,
        "scannet": files.scannet_source,
        "3rscan": files.rscan_source,
    }
    return readers[fmt]
