"""The learned segmenters: SAM automatic mask generation on a tiny random SAM, FastSAM loading."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from service.errors import ModelUnavailable
from service.pipeline.protocols import Segmenter
from service.pipeline.segmenters.sam import SamConfig, box_nms, mask_boxes, point_grid, stability_scores
from service.records import Frame


def _frame(h: int = 48, w: int = 64) -> Frame:
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[10:30, 8:40] = (200, 40, 40)
    rgb[25:45, 35:60] = (30, 160, 220)
    return Frame(
        frame_idx=0,
        timestamp=0.0,
        rgb=rgb,
        depth=np.ones((h, w), np.float32),
        K=np.eye(3),
        T_world_cam=np.eye(4),
    )


@pytest.fixture(scope="module")
def tiny_sam(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from transformers import SamConfig as HFSamConfig
    from transformers import SamMaskDecoderConfig, SamModel, SamPromptEncoderConfig, SamVisionConfig

    vision = SamVisionConfig(
        hidden_size=32,
        output_channels=16,
        num_hidden_layers=2,
        num_attention_heads=2,
        image_size=64,
        patch_size=16,
        window_size=2,
        global_attn_indexes=[1],
        num_pos_feats=8,
        mlp_dim=64,
    )
    prompt = SamPromptEncoderConfig(hidden_size=16, image_size=64, patch_size=16, mask_input_channels=4)
    decoder = SamMaskDecoderConfig(
        hidden_size=16, mlp_dim=32, num_hidden_layers=2, num_attention_heads=2, iou_head_hidden_dim=16
    )
    torch.manual_seed(0)
    model = SamModel(
        HFSamConfig(
            vision_config=vision.to_dict(),
            prompt_encoder_config=prompt.to_dict(),
            mask_decoder_config=decoder.to_dict(),
        )
    ).eval()
    # A known confidence for every mask, so that the thresholds have a defined effect on a random model.
    head = model.mask_decoder.iou_prediction_head.proj_out
    with torch.no_grad():
        head.weight.zero_()
        head.bias.fill_(0.9)
    path = tmp_path_factory.mktemp("sam-tiny")
    model.save_pretrained(path)
    return path


def test_point_grid_is_sams() -> None:
    pts = point_grid(2, 40, 80)
    np.testing.assert_allclose(pts, [[20, 10], [60, 10], [20, 30], [60, 30]])
    assert point_grid(32, 480, 640).shape == (1024, 2)


def test_stability_boxes_and_nms() -> None:
    logits = torch.full((2, 4, 4), -5.0)
    logits[0, :2, :2] = 5.0  # sharp: stable
    logits[1, :2, :2] = 5.0
    logits[1, 2:, 2:] = 0.5  # soft region: inside at -1, outside at +1
    np.testing.assert_allclose(stability_scores(logits, 0.0, 1.0).numpy(), [1.0, 0.5])

    masks = torch.zeros((4, 10, 10), dtype=torch.bool)
    masks[0, 1:5, 2:6] = True
    masks[1, 1:5, 2:7] = True  # nearly the same box as 0
    masks[2, 6:9, 6:9] = True  # elsewhere
    boxes = mask_boxes(masks)
    np.testing.assert_array_equal(boxes.numpy(), [[2, 1, 5, 4], [2, 1, 6, 4], [6, 6, 8, 8], [0, 0, 0, 0]])
    keep = box_nms(boxes[:3], torch.tensor([0.8, 0.9, 0.7]), 0.7)
    assert keep.tolist() == [1, 2]  # box 0 (IoU 16/20 with box 1) is suppressed by the higher score
    assert box_nms(boxes[:3], torch.tensor([0.8, 0.9, 0.7]), 0.85).tolist() == [1, 0, 2]
    assert box_nms(torch.zeros((0, 4)), torch.zeros(0), 0.5).numel() == 0


def test_sam_generates_masks_at_frame_resolution(tiny_sam: Path) -> None:
    seg = SamConfig(
        model_path=str(tiny_sam),
        points_per_side=4,
        points_per_batch=5,
        pred_iou_thresh=0.85,
        stability_score_thresh=0.0,
        box_nms_thresh=0.7,
        device="cpu",
    ).build()
    assert isinstance(seg, Segmenter)
    out = seg.segment(_frame())
    assert out.masks.dtype == bool and out.masks.shape[1:] == (48, 64)
    assert 1 <= len(out.masks) <= 4 * 4 * 3
    np.testing.assert_allclose(out.scores, 0.9, atol=1e-5)
    assert np.all(out.masks.reshape(len(out.masks), -1).any(1))  # no empty masks
    boxes = mask_boxes(torch.from_numpy(out.masks))
    assert len(box_nms(boxes, torch.from_numpy(out.scores), 0.7)) == len(out.masks)  # already suppressed
    again = seg.segment(_frame())
    np.testing.assert_array_equal(again.masks, out.masks)  # deterministic


def test_sam_thresholds_can_reject_everything(tiny_sam: Path) -> None:
    seg = SamConfig(model_path=str(tiny_sam), points_per_side=2, pred_iou_thresh=0.95, device="cpu").build()
    out = seg.segment(_frame(30, 20))
    assert out.masks.shape == (0, 30, 20) and out.scores.shape == (0,)


def test_sam_errors(tmp_path: Path) -> None:
    with pytest.raises(ModelUnavailable, match=r"SamConfig\.model_path"):
        SamConfig(model_path=str(tmp_path / "absent"), device="cpu").build()
    with pytest.raises(ValidationError):
        SamConfig(model_path="x", points_per_side=0)


def _tiny_yolo_seg_checkpoint(directory: Path) -> Path:
    """A randomly initialised YOLOv8-seg (FastSAM's architecture, one class, 1/16 width) saved as a checkpoint."""
    import ultralytics

    src = Path(ultralytics.__file__).parent / "cfg" / "models" / "v8" / "yolov8-seg.yaml"
    text = (
        src.read_text()
        .replace("nc: 80", "nc: 1")
        .replace("  n: [0.33, 0.25, 1024]", "  t: [0.33, 0.0625, 128]")
    )
    (directory / "yolov8t-seg.yaml").write_text(text)
    torch.manual_seed(0)
    model = ultralytics.YOLO(str(directory / "yolov8t-seg.yaml"), task="segment")
    model.save(str(directory / "fastsam-tiny.pt"))
    return directory / "fastsam-tiny.pt"


def test_fastsam_builds_and_segments_or_names_the_missing_extra(tmp_path: Path) -> None:
    """With ultralytics: a tiny YOLOv8-seg checkpoint loads and segments; without: ModelUnavailable says how."""
    from service.pipeline.segmenters.fastsam import FastSamConfig

    try:
        import ultralytics  # noqa: F401
    except ImportError:
        with pytest.raises(ModelUnavailable, match=r"ssg-mapping\[fastsam\]"):
            FastSamConfig(model_path=tmp_path / "FastSAM-s.pt", device="cpu").build()
        return
    with pytest.raises(ModelUnavailable, match="not found"):
        FastSamConfig(model_path=tmp_path / "FastSAM-s.pt", device="cpu").build()  # never downloaded
    ckpt = _tiny_yolo_seg_checkpoint(tmp_path)
    seg = FastSamConfig(model_path=ckpt, imgsz=64, conf=0.0, device="cpu").build()
    assert isinstance(seg, Segmenter)
    out = seg.segment(_frame())
    assert out.masks.dtype == bool and out.masks.shape[1:] == (48, 64) and len(out.masks) >= 1
    assert np.all((out.scores >= 0) & (out.scores <= 1))
    none = FastSamConfig(model_path=ckpt, imgsz=64, conf=1.0, device="cpu").build().segment(_frame())
    assert none.masks.shape == (0, 48, 64)


def test_fastsam_without_ultralytics(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import sys

    from service.pipeline.segmenters.fastsam import FastSamConfig

    monkeypatch.setitem(sys.modules, "ultralytics", None)  # import fails as if the extra were not installed
    with pytest.raises(ModelUnavailable, match=r"ssg-mapping\[fastsam\]"):
        FastSamConfig(model_path=tmp_path / "FastSAM-s.pt", device="cpu").build()


def test_fastsam_results_conversion() -> None:
    """ultralytics Results -> Masks: network-resolution masks resized, empty masks dropped, scores clipped."""
    from types import SimpleNamespace

    from service.pipeline.segmenters.fastsam import results_to_masks

    data = torch.zeros((3, 24, 32))
    data[0, 2:10, 4:20] = 1.0
    data[1, 12:20, 16:30] = 1.0  # data[2] is empty
    boxes = torch.tensor([0.8, 1.2, 0.5])
    result = SimpleNamespace(masks=SimpleNamespace(data=data), boxes=_Boxes(boxes))
    out = results_to_masks(result, 48, 64)
    assert out.masks.shape == (2, 48, 64)
    np.testing.assert_allclose(out.scores, [0.8, 1.0])
    assert out.masks[0, 4:20, 8:40].all() and not out.masks[0, 30:, :].any()
    empty = results_to_masks(SimpleNamespace(masks=None, boxes=None), 5, 6)
    assert empty.masks.shape == (0, 5, 6) and empty.scores.shape == (0,)


class _Boxes:
    def __init__(self, conf: torch.Tensor) -> None:
        self.conf = conf

    def __len__(self) -> int:
        return len(self.conf)
