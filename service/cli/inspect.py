"""``ssg inspect SOURCE``: per-frame index, timestamp, size, depth range and pose; a first check of a dataset."""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer


def parse_options(items: list[str]) -> dict[str, object]:
    """``KEY=VALUE`` pairs: true/false become booleans, comma-separated numbers tuples, numbers floats, the rest strings."""
    from service.errors import InvalidInput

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


def frame_summary(frame: Any) -> dict[str, Any]:
    """The JSON record of one frame (keys ``index``, ``timestamp``, ``width``, ``height``, ``depth_range``, ``pose``)."""
    import numpy as np

    valid = frame.depth[np.isfinite(frame.depth) & (frame.depth > 0)]
    rng = [round(float(valid.min()), 4), round(float(valid.max()), 4)] if valid.size else None
    return {
        "index": int(frame.frame_idx),
        "timestamp": float(frame.timestamp),
        "width": frame.width,
        "height": frame.height,
        "depth_range": rng,
        "pose": [[round(float(v), 6) + 0.0 for v in row] for row in frame.T_world_cam],
    }


def inspect(
    source: Annotated[
        str, typer.Argument(help="FORMAT:PATH (sim, tum, replica, scannet, 3rscan, rosbag) or a path.")
    ],
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per frame and line.")] = False,
    stride: Annotated[int, typer.Option("--stride", help="Every n-th frame.")] = 1,
    start: Annotated[int, typer.Option("--start", help="First frame (position in the sequence).")] = 0,
    end: Annotated[int | None, typer.Option("--end", help="Stop before this frame.")] = None,
    depth_scale: Annotated[
        float | None, typer.Option("--depth-scale", help="Raw depth units per metre.")
    ] = None,
    option: Annotated[
        list[str] | None,
        typer.Option(
            "--option", "-o", help="Format option KEY=VALUE, e.g. depth_topic=/d or intrinsics=fx,fy,cx,cy."
        ),
    ] = None,
) -> None:
    """Print each frame's index, timestamp, image size, depth range and camera-to-world pose."""
    from service.sources import open_source

    src = open_source(
        source, stride=stride, start=start, end=end, depth_scale=depth_scale, **parse_options(option or [])
    )
    if not as_json:
        typer.echo(f"{src.name}: {len(src)} frames")
    for frame in src:
        rec = frame_summary(frame)
        if as_json:
            typer.echo(json.dumps(rec))
            continue
        T = frame.T_world_cam
        dr = rec["depth_range"]
        drs = f"{dr[0]:.3f}-{dr[1]:.3f} m" if dr else "no valid depth"
        typer.echo(
            f"#{rec['index']:<6d} t={rec['timestamp']:.3f}  {rec['width']}x{rec['height']}  depth {drs}  "
            f"position ({T[0, 3]:+.3f}, {T[1, 3]:+.3f}, {T[2, 3]:+.3f})  "
            f"view dir ({T[0, 2]:+.2f}, {T[1, 2]:+.2f}, {T[2, 2]:+.2f})"
        )
