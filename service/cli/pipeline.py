"""``ssg pipeline``: run the perception pipeline over a source and print segments and stage timings."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def pipeline(
    source: Annotated[str, typer.Option("--source", help="FORMAT:PATH, e.g. sim:tests/data/sample")],
    preset: Annotated[str, typer.Option("--preset", help="offline, mobilesam, paper or oracle")] = "offline",
    config: Annotated[
        Path | None, typer.Option("--config", help="YAML/JSON pipeline config (replaces --preset)")
    ] = None,
    frames: Annotated[int | None, typer.Option("--frames", min=1, help="Process at most N frames")] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Write each local graph as DIR/frame_NNNNNN.npz")
    ] = None,
    threads: Annotated[int | None, typer.Option("--threads", min=1, help="torch CPU threads")] = None,
) -> None:
    """Run a pipeline preset (or config file) over a source; print per frame the segments and timings."""
    import torch

    from service.pipeline.config import PipelineConfig
    from service.pipeline.config import preset as make_preset
    from service.pipeline.graph_io import save_local_graph
    from service.pipeline.pipeline import Pipeline
    from service.sources import open_source

    if threads is not None:
        torch.set_num_threads(threads)
    cfg = PipelineConfig.from_file(config) if config is not None else make_preset(preset)
    src = open_source(source)
    pipe = Pipeline.from_config(cfg)
    typer.echo(
        f"pipeline {cfg.segmenter.type}+{cfg.dense.type}+{cfg.semantic.type} on {source} ({len(src)} frames)"
    )
    for k, frame in enumerate(src):
        if frames is not None and k >= frames:
            break
        graph = pipe.process(frame)
        stages = " ".join(f"{name}={ms:.0f}" for name, ms in graph.timings_ms)
        typer.echo(
            f"frame {graph.frame_idx:6d}  segments {len(graph.segments):3d}  touching {len(graph.touching):3d}  ms: {stages}"
        )
        if out is not None:
            save_local_graph(
                out / f"frame_{graph.frame_idx:06d}.npz",
                graph,
                voxel_size=pipe.voxel_size,
                encoder=pipe.encoder_name,
            )
