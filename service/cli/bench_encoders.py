"""``ssg bench encoders``: per-frame latency of the feature encoders (and, with --paper, the learned models)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Annotated, Any, Literal

import typer


def _frames(n: int, height: int, width: int) -> list[Any]:
    import cv2
    from skimage import data

    photos = [data.chelsea(), data.coffee(), data.astronaut(), data.rocket()]
    # A fresh array per frame, as a source yields them, so that no cache can serve a repeated image.
    return [
        cv2.resize(photos[i % len(photos)], (width, height), interpolation=cv2.INTER_AREA) for i in range(n)
    ]


def _masks(n: int, height: int, width: int) -> Any:
    import numpy as np

    rng = np.random.default_rng(0)
    masks = np.zeros((n, height, width), bool)
    yy, xx = np.mgrid[:height, :width]
    for i in range(n):
        cy, cx = rng.uniform(0, height), rng.uniform(0, width)
        ry, rx = rng.uniform(8, height / 4), rng.uniform(8, width / 4)
        masks[i] = ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0
    return masks


def _row(name: str, samples: list[float]) -> list[Any]:
    from service.bench.report import percentile_ms

    return [name, percentile_ms(samples, 50), percentile_ms(samples, 90), len(samples)]


def bench_encoders(
    json_path: Annotated[
        Path | None, typer.Option("--json", help="Write the figures to this JSON file.")
    ] = None,
    frames: Annotated[
        int, typer.Option(help="Timed frames per configuration (one more is run as warm-up).")
    ] = 10,
    threads: Annotated[
        int, typer.Option(help="torch CPU threads (1 is fastest on a shared 2-core machine).")
    ] = 1,
    masks: Annotated[int, typer.Option(help="Masks pooled per frame.")] = 30,
    width: Annotated[int, typer.Option(help="Frame width.")] = 640,
    height: Annotated[int, typer.Option(help="Frame height.")] = 480,
    paper: Annotated[
        bool,
        typer.Option(
            help="Also time DINOv2 ViT-S/14, MaskCLIP ViT-B/16, SAM ViT-B, FastSAM-s (random weights)."
        ),
    ] = False,
    device: Annotated[str, typer.Option(help="Device of the --paper models: cpu, cuda, auto.")] = "auto",
    checkpoints: Annotated[
        Path | None,
        typer.Option(help="Where --paper writes (or finds) its random checkpoints; default: a temp dir."),
    ] = None,
) -> None:
    """Milliseconds per frame of EfficientNet-Lite0 + ConSE (offline preset) at stride 32 and 16."""
    import os

    # As in `ssg bench pipeline`: idle OpenMP threads sleep instead of spinning on a shared machine.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    from service.bench.report import print_table, write_json

    torch.set_num_threads(threads)
    images = _frames(frames + 1, height, width)
    mask_stack = _masks(masks, height, width)
    rows: list[list[Any]] = []
    figures: dict[str, Any] = {
        "threads": threads,
        "width": width,
        "height": height,
        "masks": masks,
        "offline": {},
    }
    for stride in (32, 16):
        rows += _bench_offline(stride, images, mask_stack, figures)
    if paper:
        rows += _bench_paper(images, frames, device, checkpoints, figures)
    print_table(
        f"encoders at {width}x{height}, {threads} CPU threads, {masks} masks per frame",
        ["stage", "p50 ms", "p90 ms", "frames"],
        rows,
    )
    write_json(json_path, "encoders", figures)


def _bench_offline(
    stride: Literal[32, 16], images: list[Any], mask_stack: Any, figures: dict[str, Any]
) -> list[list[Any]]:
    """Time the offline encoders at one output stride (the first image is a warm-up); the table's rows."""
    from service.pipeline.encoders import (
        ConSEConfig,
        EfficientNetBackboneSpec,
        EfficientNetConfig,
        build_encoders,
        pool_masks,
    )

    spec = EfficientNetBackboneSpec(output_stride=stride)
    dense, conse = build_encoders(EfficientNetConfig(backbone=spec), ConSEConfig(backbone=spec))
    stages: dict[str, list[float]] = {
        "backbone+dense": [],
        "conse": [],
        "pool dense": [],
        "pool conse": [],
        "total": [],
    }
    for i, img in enumerate(images):
        t0 = time.perf_counter()
        dmap = dense.encode(img)
        t1 = time.perf_counter()
        smap = conse.encode(img)
        t2 = time.perf_counter()
        pool_masks(dmap.features, mask_stack)
        t3 = time.perf_counter()
        conse.pool(smap, mask_stack)
        t4 = time.perf_counter()
        if i == 0:
            continue  # warm-up
        for key, dt in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0), strict=True):
            stages[key].append(dt)
    grid = "x".join(str(s) for s in dmap.features.shape[:2])
    rows = [_row(f"stride {stride} ({grid}) {key}", samples) for key, samples in stages.items()]
    figures["offline"][f"stride{stride}"] = {
        key: {"p50_ms": rows[j][1], "p90_ms": rows[j][2]} for j, key in enumerate(stages)
    }
    figures["offline"][f"stride{stride}"]["fps"] = 1000.0 / rows[-1][1]
    return rows


def _bench_paper(
    images: list[Any], frames: int, device: str, checkpoints: Path | None, figures: dict[str, Any]
) -> list[list[Any]]:
    import numpy as np

    from service.pipeline.encoders import DinoV2Config, MaskCLIPConfig
    from service.pipeline.encoders.random_weights import write_random_checkpoints
    from service.pipeline.segmenters.fastsam import FastSamConfig
    from service.pipeline.segmenters.sam import SamConfig

    directory = checkpoints or Path(tempfile.mkdtemp(prefix="ssg-random-ckpt-"))
    ckpts = write_random_checkpoints(directory)
    models: list[tuple[str, Any]] = [
        ("dinov2 vits14 encode", DinoV2Config(model_path=str(ckpts.dinov2), device=device).build().encode),
        ("maskclip vitb16 encode", MaskCLIPConfig(model_path=str(ckpts.clip), device=device).build().encode),
    ]
    # Random SAM weights predict near-zero IoU: thresholds off so the post-processing runs on real counts.
    sam = SamConfig(
        model_path=str(ckpts.sam), pred_iou_thresh=0.0, stability_score_thresh=0.0, device=device
    ).build()
    models.append(("sam vitb segment", lambda img: sam.segment(_frame(img))))
    if ckpts.fastsam is not None:
        fast = FastSamConfig(model_path=ckpts.fastsam, conf=0.0, device=device).build()
        models.append(("fastsam-s segment", lambda img: fast.segment(_frame(img))))
    rows = []
    figures["paper"] = {"device": device}
    for name, fn in models:
        samples = []
        for i, img in enumerate(images):
            t0 = time.perf_counter()
            fn(np.ascontiguousarray(img))
            _sync()
            if i > 0:
                samples.append(time.perf_counter() - t0)
        rows.append(_row(name, samples))
        figures["paper"][name] = {"p50_ms": rows[-1][1], "p90_ms": rows[-1][2]}
    return rows


def _frame(img: Any) -> Any:
    import numpy as np

    from service.records import Frame

    h, w = img.shape[:2]
    return Frame(
        frame_idx=0,
        timestamp=0.0,
        rgb=img,
        depth=np.ones((h, w), np.float32),
        K=np.eye(3),
        T_world_cam=np.eye(4),
    )


def _sync() -> None:
    import torch

    if torch.cuda.is_available():
        torch.cuda.synchronize()
