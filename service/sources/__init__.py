"""RGB-D frame sources: generated sequences and readers for the formats users have.

``open_source("FORMAT:PATH")`` (or a bare path whose format is detected) returns a ``FrameSource``.
Formats: ``sim`` (``service.sources.sim``), ``tum``, ``replica``, ``scannet``, ``3rscan``, ``rosbag``.
Frame ``index`` is the position in the original sequence, so a stride of 5 yields 0, 5, 10, ...
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from service.errors import InvalidInput
from service.sources.base import FrameSelection, FrameSource

FORMATS: tuple[str, ...] = ("sim", "tum", "replica", "scannet", "3rscan", "rosbag")

__all__ = [
    "FORMATS",
    "FrameSelection",
    "FrameSource",
    "SourceOptions",
    "detect_format",
    "open_source",
    "parse_options",
]


def parse_options(items: list[str] | tuple[str, ...]) -> dict[str, object]:
    """``KEY=VALUE`` pairs: true/false become booleans, comma-separated numbers tuples, numbers floats, the rest strings.

    Raises:
        InvalidInput: an item is not ``KEY=VALUE``.
    """
    out: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise InvalidInput(f"option {item!r} must be KEY=VALUE, e.g. color_topic=/camera/color/image_raw")
        if value.lower() in ("true", "false"):
            out[key] = value.lower() == "true"
            continue
        try:
            out[key] = tuple(float(v) for v in value.split(",")) if "," in value else float(value)
        except ValueError:
            out[key] = value
    return out


@dataclass(frozen=True)
class SourceOptions:
    """How to read a source: which frames, the depth scale and the format's own options.

    One set for every command that reads a source (``ssg inspect``, ``ssg map``), so that what inspects
    can be mapped.
    """

    stride: int = 1
    """Every n-th frame of the original sequence."""
    start: int = 0
    """First position in the original sequence."""
    end: int | None = None
    """Position to stop before (``None``: to the end)."""
    depth_scale: float | None = None
    """Raw depth units per metre, overriding the format's default."""
    options: Mapping[str, object] = field(default_factory=dict)
    """Format-specific options (rosbag topics, intrinsics, ScanNet's ``skip_invalid_poses``, ...)."""

    @classmethod
    def from_cli(
        cls,
        *,
        stride: int = 1,
        start: int = 0,
        end: int | None = None,
        depth_scale: float | None = None,
        option: list[str] | None = None,
    ) -> SourceOptions:
        """From the command line's values (``-o KEY=VALUE`` items parsed by ``parse_options``)."""
        return cls(stride, start, end, depth_scale, parse_options(option or []))

    def is_default(self) -> bool:
        """True when these options read every frame as the format reads it by default."""
        return self == SourceOptions()

    def open(self, spec: str) -> FrameSource:
        """``open_source(spec)`` with these options."""
        return open_source(
            spec,
            stride=self.stride,
            start=self.start,
            end=self.end,
            depth_scale=self.depth_scale,
            **dict(self.options),
        )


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
