#!/usr/bin/env python
"""Per-stage latency of the ``paper`` preset (MobileSAM, FastSAM-s or SAM ViT-B + DINOv2 ViT-S/14 + MaskCLIP
with CLIP ViT-B/16) on one GPU.

MobileSAM runs with its real checkpoint (the ``mobile_sam.pt`` set-up fetches; ``--mobilesam-checkpoint``),
as the paper preset configures it: SAM's 32 x 32 point grid at a 1024 input, the encoder in float16, with
its segmenter's own steps (encoder, decoder, select, upsample) in the table. No checkpoint of the other
models ships in any package and the compute does not depend on the weights, so the
script writes random checkpoints (``service.pipeline.encoders.random_weights``, configs built in code,
nothing downloaded) and loads them through the same configs as real weights. Random weights make random
masks: the segmenter's quality thresholds are set to 0 so that masks reach the later stages (pooling,
DBSCAN, voxelization) in realistic numbers (capped by ``--max-masks``).

Frames: a generated 640x480 sequence (pybullet), or ``--source sim:DIR``. Prints a table of milliseconds
per stage and frames/s end to end, and writes JSON with ``--json``. Budget: start-up plus the run must stay
within 8 minutes on an H100-class GPU (checkpoints about 1.2 GB to write, a few seconds per model to load).

    python scripts/gpu_paper_preset.py --device cuda --frames 30 --json gpu.json
    python scripts/gpu_paper_preset.py --device cpu --tiny        # the smoke test the test suite runs
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def build_config(ckpts, device: str, tiny: bool, segmenter: str, max_masks: int, mobilesam=None):  # type: ignore[no-untyped-def]
    from service.pipeline.config import preset

    base = preset("paper").model_dump(mode="json")
    if segmenter == "mobilesam":
        seg = preset("paper", segmenter="mobilesam").segmenter.model_dump(mode="json")
        seg.update(device=device, half=device != "cpu", max_masks=max_masks, checkpoint=str(mobilesam))
        if tiny:  # a random MobileSAM of the real architecture, at a toy input
            seg.update(sha256=None, image_size=64, points_per_side=4, pred_iou_thresh=0.0,
                       stability_score_thresh=0.0)  # fmt: skip
    elif segmenter == "fastsam":
        seg = {"type": "fastsam", "model_path": str(ckpts.fastsam), "conf": 0.01, "max_det": max_masks,
               "imgsz": 64 if tiny else 1024, "device": device, "half": device != "cpu"}  # fmt: skip
    else:
        seg = {"type": "sam", "model_path": str(ckpts.sam), "points_per_side": 4 if tiny else 32,
               "pred_iou_thresh": 0.0, "stability_score_thresh": 0.0, "max_masks": max_masks, "device": device,
               "half": device != "cpu"}  # fmt: skip
    base["segmenter"] = seg
    base["dense"] = {"type": "dinov2", "model_path": str(ckpts.dinov2), "layer": -2 if tiny else -4,
                     "resolution": 28 if tiny else 448, "device": device, "half": device != "cpu"}  # fmt: skip
    base["semantic"] = {"type": "maskclip", "model_path": str(ckpts.clip), "resolution": 32 if tiny else 448,
                        "global_resolution": 32 if tiny else 224, "device": device,
                        "half": device != "cpu"}  # fmt: skip
    base["filters"] = {"min_confidence": 0.0}
    base["device"] = device
    if tiny:
        # 64x48 pixels of a room are a few centimetres apart: keep small clusters so segments survive.
        base["dbscan"] = {"eps": 0.2, "min_points": 2, "keep_ratio": 0.01}
        base["min_voxels"] = 1
    from service.pipeline.config import PipelineConfig

    return PipelineConfig.parse(base, where="gpu_paper_preset config")


def frames_for(args: argparse.Namespace, tmp: Path) -> list:  # type: ignore[type-arg]
    from service.sources import open_source

    if args.source:
        return list(open_source(args.source))[: args.frames + 1]
    from service.sources.sim import generate

    w, h = (64, 48) if args.tiny else (640, 480)
    generate(tmp / "seq", seed=3, frames=args.frames + 1, width=w, height=h, noise=1)
    return list(open_source(f"sim:{tmp / 'seq'}"))


def main(argv: list[str] | None = None) -> dict:  # type: ignore[type-arg]
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda", help="cuda, cuda:N or cpu")
    ap.add_argument("--tiny", action="store_true", help="toy-sized models and 64x48 frames (CPU smoke test)")
    ap.add_argument("--frames", type=int, default=20, help="timed frames (one more is the warm-up)")
    ap.add_argument("--segmenter", choices=["auto", "mobilesam", "fastsam", "sam"], default="auto",
                    help="auto: mobilesam when its checkpoint is there, else fastsam when ultralytics is "
                         "installed, else sam")  # fmt: skip
    ap.add_argument("--mobilesam-checkpoint", type=Path, default=None,
                    help="mobile_sam.pt (default: where set-up puts it)")  # fmt: skip
    ap.add_argument("--max-masks", type=int, default=64, help="masks per frame at most")
    ap.add_argument("--source", default=None, help="sim:DIR instead of a generated sequence")
    ap.add_argument(
        "--workdir", type=Path, default=None, help="where the random checkpoints go (default: temp)"
    )
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args(argv)

    import torch

    from service.bench.report import print_table, write_json
    from service.pipeline.encoders.random_weights import write_random_checkpoints
    from service.pipeline.pipeline import Pipeline

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("error: --device cuda but no CUDA device is visible", file=sys.stderr)
        raise SystemExit(2)
    from service.pipeline.segmenters.mobilesam_weights import default_checkpoint

    mobilesam = args.mobilesam_checkpoint or default_checkpoint()
    segmenter = args.segmenter
    if segmenter == "auto" and mobilesam.is_file() and not args.tiny:
        segmenter = "mobilesam"
    if segmenter == "auto":
        segmenter = "fastsam" if importlib.util.find_spec("ultralytics") else "sam"
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ssg-gpu-paper-") as tmp_s:
        tmp = Path(tmp_s)
        work = args.workdir or tmp / "ckpt"
        ckpts = write_random_checkpoints(work, tiny=args.tiny)
        if segmenter == "fastsam" and ckpts.fastsam is None:
            segmenter = "sam"
        if segmenter == "mobilesam" and args.tiny:
            from service.pipeline.segmenters.mobilesam import build_model

            torch.manual_seed(0)
            mobilesam = work / "tiny_mobile_sam.pt"
            torch.save(build_model(64).state_dict(), mobilesam)
        t_ckpt = time.perf_counter() - t_start
        cfg = build_config(ckpts, args.device, args.tiny, segmenter, args.max_masks, mobilesam)
        t0 = time.perf_counter()
        pipe = Pipeline.from_config(cfg)
        t_build = time.perf_counter() - t0
        frames = frames_for(args, tmp)
        pipe.process(frames[0])  # warm-up: CUDA context, cuDNN autotuning
        stage_ms: dict[str, list[float]] = {}
        n_segments = []
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for fr in frames[1:]:
            g = pipe.process(fr)
            n_segments.append(len(g.segments))
            for k, v in g.timings_ms:
                stage_ms.setdefault(k, []).append(v)
            for k, v in getattr(pipe.segmenter, "last_timings_ms", {}).items():
                stage_ms.setdefault(f"segment.{k}", []).append(v)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        wall = time.perf_counter() - t0
    n = max(len(frames) - 1, 1)
    fps = n / wall if wall > 0 else float("nan")
    device_name = torch.cuda.get_device_name(0) if args.device.startswith("cuda") else "cpu"
    stages = {k: float(np.mean(v)) for k, v in stage_ms.items()}
    rows = [[k, v, float(np.percentile(stage_ms[k], 95))] for k, v in stages.items()]
    rows.append(["frames/s", fps, ""])
    h, w = frames[0].height, frames[0].width
    print_table(
        f"paper preset ({segmenter}{' (real checkpoint)' if segmenter == 'mobilesam' and not args.tiny else ''} + dinov2 + maskclip, random weights{' , tiny' if args.tiny else ''}) "
        f"on {device_name}, {w}x{h}, {n} frames",
        ["stage", "ms mean", "ms p95"],
        rows,
    )
    figures = {
        "device": device_name,
        "segmenter": segmenter,
        "tiny": args.tiny,
        "size": [w, h],
        "frames": n,
        "fps": fps,
        "stage_ms_mean": stages,
        "segments_mean": float(np.mean(n_segments)) if n_segments else 0.0,
        "checkpoints_s": t_ckpt,
        "build_s": t_build,
        "total_s": time.perf_counter() - t_start,
        "encoder": pipe.encoder_name,
        "dims": [pipe.dense_dim, pipe.semantic_dim],
    }
    print(json.dumps({k: figures[k] for k in ("checkpoints_s", "build_s", "total_s", "segments_mean")}))
    write_json(args.json, "gpu_paper_preset", figures)
    return figures


if __name__ == "__main__":
    main()
