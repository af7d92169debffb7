"""``ssg sim``: generate an indoor RGB-D sequence with ground truth (see ``service.sources.sim``)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer


def sim(
    out: Annotated[
        Path, typer.Option("--out", help="Directory to write the sequence into (created if missing).")
    ],
    seed: Annotated[int, typer.Option("--seed", help="Seed of the scene, trajectory and noise.")] = 0,
    frames: Annotated[int, typer.Option("--frames", help="Number of frames along the camera orbit.")] = 60,
    noise: Annotated[
        int, typer.Option("--noise", min=0, max=3, help="Sensor noise level 0 (exact) to 3.")
    ] = 0,
    width: Annotated[int, typer.Option("--width", help="Image width in pixels.")] = 640,
    height: Annotated[int, typer.Option("--height", help="Image height in pixels.")] = 480,
    objects: Annotated[
        int | None,
        typer.Option("--objects", help="Small objects to try to place (default 10-40 from the seed)."),
    ] = None,
    point_density: Annotated[
        float, typer.Option("--point-density", help="Ground-truth surface samples per square metre.")
    ] = 40000.0,
    max_points: Annotated[
        int, typer.Option("--max-points", help="Cap on ground-truth samples per object.")
    ] = 20000,
    touching: Annotated[
        float, typer.Option("--touching", help="Probability that an object is placed against another one.")
    ] = 0.25,
    shadows: Annotated[
        bool, typer.Option("--shadows", help="Render cast shadows (about 3x slower).")
    ] = False,
    preview: Annotated[
        bool, typer.Option("--preview", help="Also write preview.png (RGB, depth, instances).")
    ] = False,
) -> None:
    """Generate a room with furniture and objects, render an orbit, write frames and ground truth."""
    from service.sources.sim import generate

    t0 = time.perf_counter()
    path = generate(
        out,
        seed=seed,
        frames=frames,
        width=width,
        height=height,
        noise=noise,
        n_objects=objects,
        point_density=point_density,
        max_points=max_points,
        shadows=shadows,
        touching=touching,
        preview=preview,
    )
    dt = time.perf_counter() - t0
    typer.echo(f"wrote {frames} frames to {path} in {dt:.1f} s ({dt / frames:.3f} s/frame incl. scene setup)")
    if preview:
        typer.echo(f"preview: {path / 'preview.png'}")
