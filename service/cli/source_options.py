"""The source options every command that reads a source takes (``ssg inspect``, ``ssg map``).

Each is a typer parameter type declared once here; a command lists them in its signature and builds one
``service.sources.SourceOptions`` from them with ``SourceOptions.from_cli``, so that what ``ssg inspect``
reads is exactly what ``ssg map`` maps.
"""

from __future__ import annotations

from typing import Annotated

import typer

PANEL = "Source options"

Stride = Annotated[
    int,
    typer.Option(
        "--stride", min=1, help="Every n-th frame (indices stay the original ones).", rich_help_panel=PANEL
    ),
]
Start = Annotated[
    int, typer.Option("--start", min=0, help="First frame (position in the sequence).", rich_help_panel=PANEL)
]
End = Annotated[
    int | None, typer.Option("--end", min=0, help="Stop before this frame.", rich_help_panel=PANEL)
]
DepthScale = Annotated[
    float | None,
    typer.Option(
        "--depth-scale",
        help="Raw depth units per metre (TUM 5000, ScanNet and 16-bit ROS depth 1000, Replica 6553.5); "
        "default: the format's.",
        rich_help_panel=PANEL,
    ),
]
FormatOption = Annotated[
    list[str] | None,
    typer.Option(
        "--option",
        "-o",
        help="Format option KEY=VALUE, repeatable: intrinsics=fx,fy,cx,cy (tum, replica), "
        "color_intrinsics=fx,fy,cx,cy and color_baseline=m (tum, colour not registered with depth), "
        "skip_invalid_poses=true (scannet), color_topic=/c, depth_topic=/d, info_topic=/i, pose_topic=/p, "
        "world_frame=map, camera_frame=cam (rosbag).",
        rich_help_panel=PANEL,
    ),
]
