"""``ssg sim``: generate an indoor RGB-D sequence with ground truth (see ``service.sources.sim``)."""

from __future__ import annotations

import time
from pathlib import Path

import typer


def sim(
    out: Path = typer.Option(..., "--out", help="Directory to write the sequence into (created if missing)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the scene, trajectory and noise."),
    frames: int = typer.Option(60, "--frames", help="Number of frames along the camera orbit."),
    noise: int = typer.Option(0, "--noise", min=0, max=3, help="Sensor noise level 0 (exact) to 3."),
    width: int = typer.Option(640, "--width", help="Image width in pixels."),
    height: int = typer.Option(480, "--height", help="Image height in pixels."),
    objects: int | None = typer.Option(None, "--objects", help="Small objects to place (default 10-40 from the seed)."),
    point_density: float = typer.Option(40000.0, "--point-density", help="Ground-truth surface samples per m^2."),
    max_points: int = typer.Option(20000, "--max-points", help="Cap on ground-truth samples per object."),
    preview: bool = typer.Option(False, "--preview", help="Also write preview.png (RGB, depth, instances)."),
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
        preview=preview,
    )
    dt = time.perf_counter() - t0
    typer.echo(f"wrote {frames} frames to {path} in {dt:.1f} s ({dt / frames:.3f} s/frame incl. scene setup)")
    if preview:
        typer.echo(f"preview: {path / 'preview.png'}")
