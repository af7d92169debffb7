"""Random checkpoints of the paper preset's architectures load through the real configs and run."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from service.pipeline.encoders import DinoV2Config, MaskCLIPConfig
from service.pipeline.encoders.random_weights import write_random_checkpoints
from service.pipeline.segmenters.sam import SamConfig
from service.records import Frame


def test_tiny_random_checkpoints_load_and_run(tmp_path: Path) -> None:
    ckpts = write_random_checkpoints(tmp_path, tiny=True)
    rgb = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)

    dino = DinoV2Config(model_path=str(ckpts.dinov2), layer=-2, resolution=28, device="cpu").build()
    assert dino.encode(rgb).features.shape == (2, 3, 32)

    clip = MaskCLIPConfig(
        model_path=str(ckpts.clip), resolution=32, global_resolution=32, device="cpu"
    ).build()
    fmap = clip.encode(rgb)
    assert fmap.features.shape == (4, 5, 16) and fmap.global_feature is not None
    assert clip.name == "maskclip-clip-vit-b16-random"
    assert clip.text_encoder().encode_text(["w1 w2", "w3"]).shape == (2, 16)

    sam = SamConfig(model_path=str(ckpts.sam), points_per_side=3, pred_iou_thresh=0.0, device="cpu").build()
    frame = Frame(
        frame_idx=0,
        timestamp=0.0,
        rgb=rgb,
        depth=np.ones((48, 64), np.float32),
        K=np.eye(3),
        T_world_cam=np.eye(4),
    )
    assert sam.segment(frame).masks.shape[1:] == (48, 64)

    if importlib.util.find_spec("ultralytics") is None:
        assert ckpts.fastsam is None
    else:
        assert ckpts.fastsam is not None and ckpts.fastsam.is_file()
