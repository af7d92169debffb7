"""``ssg train predicates``: train the IPP network on generated scenes (labels come with the scenes)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def train_predicates(
    scenes: Annotated[
        int, typer.Option("--scenes", min=2, help="Generated training scenes (seeds from --first-scene).")
    ] = 16,
    first_scene: Annotated[
        int,
        typer.Option(
            "--first-scene", help="Seed of the first scene; scene k has seed first + k, noise k % 2."
        ),
    ] = 1000,
    seed: Annotated[
        int, typer.Option("--seed", help="Seed of the weights, the batches and the point samples.")
    ] = 0,
    out: Annotated[
        Path | None, typer.Option("--out", help="Checkpoint to write (default: the packaged checkpoint).")
    ] = None,
    presets: Annotated[str, typer.Option("--presets", help="Perception presets the data comes from.")] = (
        "oracle,offline"
    ),
    val_share: Annotated[
        float, typer.Option("--val-share", min=0.0, max=0.9, help="Share of the scenes kept for validation.")
    ] = 0.25,
    epochs: Annotated[int, typer.Option("--epochs", min=1, help="Most epochs.")] = 40,
    max_minutes: Annotated[
        float, typer.Option("--max-minutes", min=0.1, help="Stop after the epoch that passes this.")
    ] = 12.0,
    hidden: Annotated[int, typer.Option("--hidden", min=8, help="Width of node states and the head.")] = 64,
    point_dim: Annotated[int, typer.Option("--point-dim", min=4, help="PointNet embedding width.")] = 32,
    lr: Annotated[float, typer.Option("--lr", help="Adam learning rate.")] = 2e-3,
    batch_frames: Annotated[int, typer.Option("--batch-frames", min=1, help="Frames per batch.")] = 8,
    frames: Annotated[int, typer.Option("--frames", min=2, help="Frames per generated sequence.")] = 40,
    width: Annotated[int, typer.Option("--width", help="Image width.")] = 320,
    height: Annotated[int, typer.Option("--height", help="Image height.")] = 240,
    cache: Annotated[
        Path, typer.Option("--cache", help="Where generated and perceived sequences are kept between runs.")
    ] = Path(".cache/scenes"),
) -> None:
    """Generate (or reuse) scenes, build the per-frame training graphs, train, write the checkpoint."""
    import os
    import time

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch
    from tqdm import tqdm

    from service.bench.predicates import HELD_OUT_SEEDS
    from service.bench.scenes import SceneKey, perceived
    from service.mapping.predicates.gnn import FrameGraph, GnnArch, default_checkpoint, save_checkpoint
    from service.mapping.predicates.training import EpochRow, label_vectors, scene_frames, train

    torch.set_num_threads(1)
    keys = [SceneKey(first_scene + k, k % 2, frames, width, height) for k in range(scenes)]
    clash = sorted({k.seed for k in keys} & set(HELD_OUT_SEEDS))
    if clash:
        raise typer.BadParameter(
            f"scenes {clash} are the benchmark's held-out seeds", param_hint="--first-scene"
        )
    n_val = max(1, round(scenes * val_share)) if val_share > 0 else 0
    val_keys = set(keys[scenes - n_val :])
    lv = label_vectors()
    train_frames: list[FrameGraph] = []
    val_frames: list[FrameGraph] = []
    dense_dim = None
    preset_list = [p.strip() for p in presets.split(",") if p.strip()]
    t0 = time.perf_counter()
    for key in tqdm(keys, desc="scenes", unit="scene"):
        for preset in preset_list:
            graphs, spec, seq = perceived(key, preset, cache)
            if dense_dim is None:
                dense_dim = int(spec.dense_dim)
            elif dense_dim != spec.dense_dim:
                raise typer.BadParameter(
                    f"preset {preset} gives {spec.dense_dim}-d dense features, the others {dense_dim}-d",
                    param_hint="--presets",
                )
            fr = scene_frames(graphs, spec, seq, lv, seed=seed)
            (val_frames if key in val_keys else train_frames).extend(fr)
    n_edges = sum(f.n_edges for f in train_frames)
    typer.echo(
        f"data: {len(train_frames)} training frames ({n_edges} directed edges) from "
        f"{scenes - n_val} scenes, {len(val_frames)} validation frames from {n_val} scenes, "
        f"{time.perf_counter() - t0:.0f} s"
    )
    arch = GnnArch(dense_dim=int(dense_dim or 0), hidden=hidden, point_dim=point_dim)
    header = f"{'epoch':>5} {'train_loss':>10} {'val_loss':>9} {'val_mR':>7} {'val_acc':>7} {'s':>6}"
    batches = -(-len(train_frames) // batch_frames)
    bar = tqdm(total=batches * epochs, desc="training", unit="batch")

    def on_epoch(r: EpochRow) -> None:
        if r.epoch == 1:
            tqdm.write(header)
        tqdm.write(
            f"{r.epoch:>5} {r.train_loss:>10.4f} {r.val_loss:>9.4f} {r.val_mean_recall:>7.3f} "
            f"{r.val_pair_accuracy:>7.3f} {r.seconds:>6.0f}"
        )

    model, rows, per = train(
        train_frames,
        val_frames,
        arch,
        epochs=epochs,
        lr=lr,
        batch_frames=batch_frames,
        seed=seed,
        max_seconds=max_minutes * 60.0,
        on_epoch=on_epoch,
        on_batch=lambda: bar.update(1),
    )
    bar.close()
    best = max(rows, key=lambda r: r.val_mean_recall)
    path = out or default_checkpoint()
    save_checkpoint(
        model,
        path,
        extra={
            "training": {
                "scenes": scenes,
                "first_scene": first_scene,
                "seed": seed,
                "presets": preset_list,
                "val_share": val_share,
                "epochs_run": len(rows),
                "best_epoch": best.epoch,
                "lr": lr,
                "batch_frames": batch_frames,
                "frames": frames,
                "size": [width, height],
            },
            "validation": {
                "mean_recall": best.val_mean_recall,
                "pair_accuracy": best.val_pair_accuracy,
                "per_label_recall": per,
            },
        },
    )
    typer.echo(
        f"best epoch {best.epoch}: val mean recall {best.val_mean_recall:.3f}, pair accuracy "
        f"{best.val_pair_accuracy:.3f}; per label {', '.join(f'{k} {v:.2f}' for k, v in per.items())}"
    )
    typer.echo(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
