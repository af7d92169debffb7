"""``ssg inspect SOURCE``: the intrinsics and depth scale chosen, then per frame index, timestamp, size, depth
range and pose; a first check of a dataset, warning when its depth looks read at a wrong scale."""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer

from service.cli.source_options import DepthScale, End, FormatOption, Start, Stride

DEPTH_SAMPLES_PER_FRAME = 4096
"""Valid depth pixels kept per frame for the plausibility check (evenly spaced), bounding its memory."""


def frame_summary(frame: Any) -> dict[str, Any]:
    """The JSON record of one frame (keys ``frame_idx``, ``timestamp``, ``width``, ``height``, ``depth_range``, ``pose``)."""
    import numpy as np

    valid = frame.depth[np.isfinite(frame.depth) & (frame.depth > 0)]
    rng = [round(float(valid.min()), 4), round(float(valid.max()), 4)] if valid.size else None
    return {
        "frame_idx": int(frame.frame_idx),
        "timestamp": float(frame.timestamp),
        "width": frame.width,
        "height": frame.height,
        "depth_range": rng,
        "pose": [[round(float(v), 6) + 0.0 for v in row] for row in frame.T_world_cam],
    }


def _depth_sample(frame: Any) -> Any:
    import numpy as np

    valid = frame.depth[np.isfinite(frame.depth) & (frame.depth > 0)]
    return valid[:: max(1, valid.size // DEPTH_SAMPLES_PER_FRAME)]


def inspect(
    source: Annotated[
        str, typer.Argument(help="FORMAT:PATH (sim, tum, replica, scannet, 3rscan, rosbag) or a path.")
    ],
    as_json: Annotated[
        bool,
        typer.Option(
            "--json", help="One JSON object per frame and line (the calibration and warnings go to stderr)."
        ),
    ] = False,
    stride: Stride = 1,
    start: Start = 0,
    end: End = None,
    depth_scale: DepthScale = None,
    option: FormatOption = None,
) -> None:
    """Print the intrinsics and depth scale chosen, then each frame's index, timestamp, image size, depth range
    and camera-to-world pose; warn when the depth looks implausible."""
    import numpy as np

    from service.sources import SourceOptions
    from service.sources.base import Calibrated, depth_warnings

    opts = SourceOptions.from_cli(stride=stride, start=start, end=end, depth_scale=depth_scale, option=option)
    src = opts.open(source)
    calibration = src.calibration if isinstance(src, Calibrated) else None
    from service.mapping.up_axis import describe_up, resolve_up

    up = describe_up(resolve_up(None, src), src)
    for line in [f"{src.name}: {len(src)} frames", *(calibration.describe() if calibration else []), up]:
        typer.echo(line, err=as_json)
    samples = []
    for frame in src:
        rec = frame_summary(frame)
        samples.append(_depth_sample(frame))
        if as_json:
            typer.echo(json.dumps(rec))
            continue
        T = frame.T_world_cam
        dr = rec["depth_range"]
        drs = f"{dr[0]:.3f}-{dr[1]:.3f} m" if dr else "no valid depth"
        typer.echo(
            f"#{rec['frame_idx']:<6d} t={rec['timestamp']:.3f}  {rec['width']}x{rec['height']}  depth {drs}  "
            f"position ({T[0, 3]:+.3f}, {T[1, 3]:+.3f}, {T[2, 3]:+.3f})  "
            f"view dir ({T[0, 2]:+.2f}, {T[1, 2]:+.2f}, {T[2, 2]:+.2f})"
        )
    if samples:
        scale = calibration.depth_scale if calibration else None
        for warning in depth_warnings(np.concatenate(samples), scale):
            typer.echo(f"warning: {warning}", err=True)
