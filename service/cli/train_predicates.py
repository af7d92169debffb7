"""``ssg train predicates``: train the IPP network on generated scenes (labels come with the scenes)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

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

    from service.bench.predicates import HELD_OUT_SEEDS
    from service.bench.scenes import SceneKey
    from service.mapping.predicates.gnn import GnnArch, default_checkpoint

    torch.set_num_threads(1)
    keys = [SceneKey(first_scene + k, k % 2, frames, width, height) for k in range(scenes)]
    _refuse_held_out(keys, HELD_OUT_SEEDS)
    n_val = max(1, round(scenes * val_share)) if val_share > 0 else 0
    val_keys = set(keys[scenes - n_val :])
    preset_list = [p.strip() for p in presets.split(",") if p.strip()]
    t0 = time.perf_counter()
    train_frames, val_frames, dense_dim = _training_data(keys, val_keys, preset_list, cache, seed)
    n_edges = sum(f.n_edges for f in train_frames)
    typer.echo(
        f"data: {len(train_frames)} training frames ({n_edges} directed edges) from "
        f"{scenes - n_val} scenes, {len(val_frames)} validation frames from {n_val} scenes, "
        f"{time.perf_counter() - t0:.0f} s"
    )
    arch = GnnArch(dense_dim=int(dense_dim or 0), hidden=hidden, point_dim=point_dim)
    model, rows, per = _train(train_frames, val_frames, arch, epochs, lr, batch_frames, seed, max_minutes)
    training = {
        "scenes": scenes,
        "first_scene": first_scene,
        "seed": seed,
        "presets": preset_list,
        "val_share": val_share,
        "epochs_run": len(rows),
        "lr": lr,
        "batch_frames": batch_frames,
        "frames": frames,
        "size": [width, height],
    }
    _save(model, out or default_checkpoint(), training, rows, per)


def _refuse_held_out(keys: list[Any], held_out: tuple[int, ...]) -> None:
    """Raises typer.BadParameter when a training scene is one of the benchmark's held-out scenes."""
    clash = sorted({k.seed for k in keys} & set(held_out))
    if clash:
        raise typer.BadParameter(
            f"scenes {clash} are the benchmark's held-out seeds", param_hint="--first-scene"
        )


def _training_data(
    keys: list[Any], val_keys: set[Any], preset_list: list[str], cache: Path, seed: int
) -> tuple[list[Any], list[Any], int | None]:
    """The per-frame training graphs of every scene and preset: (training, validation, dense dim)."""
    from tqdm import tqdm

    from service.bench.scenes import perceived
    from service.mapping.predicates.gnn import FrameGraph
    from service.mapping.predicates.training import label_vectors, scene_frames

    lv = label_vectors()
    train_frames: list[FrameGraph] = []
    val_frames: list[FrameGraph] = []
    dense_dim = None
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
    return train_frames, val_frames, dense_dim


def _train(
    train_frames: list[Any],
    val_frames: list[Any],
    arch: Any,
    epochs: int,
    lr: float,
    batch_frames: int,
    seed: int,
    max_minutes: float,
) -> tuple[Any, list[Any], dict[str, float]]:
    """Train with a progress bar and one line per epoch; (model, epoch rows, per-label validation recall)."""
    from tqdm import tqdm

    from service.mapping.predicates.training import EpochRow, train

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
    return model, rows, per


def _save(model: Any, path: Path, training: dict[str, Any], rows: list[Any], per: dict[str, float]) -> None:
    """Write the checkpoint with its training settings and best validation epoch, and say so."""
    from service.mapping.predicates.gnn import save_checkpoint

    best = max(rows, key=lambda r: r.val_mean_recall)
    save_checkpoint(
        model,
        path,
        extra={
            "training": {**training, "best_epoch": best.epoch},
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
