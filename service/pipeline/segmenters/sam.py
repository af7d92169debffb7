"""Segment Anything: automatic mask generation through transformers' ``SamModel`` (learned segmenter).

The automatic mask generator of Kirillov et al. (2023), without multi-crop: the image encoder runs once;
a regular grid of ``points_per_side`` x ``points_per_side`` single-point prompts is decoded in batches
(three masks per point); masks are kept when their predicted IoU and their stability score pass the
thresholds, and box non-maximum suppression (ordered by predicted IoU) removes duplicates. The
predicted IoU is the confidence of a mask. The stability score and the boxes of the NMS are computed on the
decoder's low-resolution logits (the reference uses the 1024-pixel upsampling; values differ only along
boundaries), so that only the masks that survive are upsampled to the frame.

Checkpoints: a directory written by ``SamModel.save_pretrained`` (e.g. a copy of facebook/sam-vit-base) or
a hub id present in the local hugging face cache; nothing is downloaded.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from service.pipeline.encoders.hf import load_pretrained
from service.pipeline.encoders.images import check_rgb, resolve_device, to_tensor
from service.pipeline.protocols import Masks
from service.records import Frame

if TYPE_CHECKING:
    import torch

# SAM normalises with the ImageNet statistics in 0..255 units (segment_anything/modeling/sam.py).
PIXEL_MEAN = (123.675, 116.28, 103.53)
PIXEL_STD = (58.395, 57.12, 57.375)


def sam_input(
    rgb: np.ndarray, size: int, mean: torch.Tensor, std: torch.Tensor
) -> tuple[torch.Tensor, tuple[int, int]]:
    """A SAM-family encoder's input: longest side resized to ``size``, normalised, padded bottom-right to a square.

    Args:
        mean, std: SAM's pixel statistics on the model's device (``pixel_stats``).

    Shapes:
        rgb: (H, W, 3) -> (1, 3, S, S), (h', w') the resized size inside it
    """
    import torch.nn.functional as F

    h, w = rgb.shape[:2]
    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    x = to_tensor(rgb, str(mean.device))
    x = F.interpolate(x, size=(nh, nw), mode="bilinear", antialias=True, align_corners=False)
    x = (x - mean) / std
    x = F.pad(x, (0, size - nw, 0, size - nh))
    return x, (nh, nw)


def pixel_stats(device: torch.device | str) -> tuple[torch.Tensor, torch.Tensor]:
    """SAM's pixel mean and standard deviation in 0..1 units, shaped (1, 3, 1, 1) for ``sam_input``."""
    import torch

    mean = torch.tensor(PIXEL_MEAN, device=device).view(1, 3, 1, 1) / 255.0
    std = torch.tensor(PIXEL_STD, device=device).view(1, 3, 1, 1) / 255.0
    return mean, std


class SamConfig(BaseModel):
    """Segment Anything automatic mask generation (the paper's segmenter, with FastSAM)."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["sam"] = "sam"
    model_path: str
    """Directory written by ``SamModel.save_pretrained`` (e.g. facebook/sam-vit-base), or a hub id in the local cache."""
    points_per_side: int = Field(default=32, ge=1)
    """The prompt grid has points_per_side**2 points over the frame."""
    points_per_batch: int = Field(default=64, ge=1)
    """Point prompts decoded at once (memory against speed)."""
    pred_iou_thresh: float = Field(default=0.88, ge=0, le=1)
    """Masks whose predicted IoU is below this are dropped."""
    stability_score_thresh: float = Field(default=0.95, ge=0, le=1)
    """Masks whose IoU between the logit thresholds +-offset is below this are dropped."""
    stability_score_offset: float = Field(default=1.0, ge=0)
    """Logit offset of the stability score."""
    box_nms_thresh: float = Field(default=0.7, gt=0, le=1)
    """Box IoU above which the lower-scoring of two masks is suppressed."""
    mask_threshold: float = 0.0
    """Logit threshold of a mask."""
    max_masks: int = Field(default=256, ge=1)
    """Masks returned at most (highest predicted IoU first)."""
    device: str = "auto"
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto``."""
    half: bool = False
    """Run the image encoder in float16 (CUDA only)."""

    def build(self) -> SamSegmenter:
        return SamSegmenter(self)


def point_grid(n: int, height: int, width: int) -> np.ndarray:
    """SAM's prompt grid: n x n cell centres over the image, (x, y) in pixels.

    Shapes:
        -> (n * n, 2)
    """
    offset = 1.0 / (2 * n)
    ticks = np.linspace(offset, 1 - offset, n)
    xs, ys = np.meshgrid(ticks * width, ticks * height)
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)


def stability_scores(logits: torch.Tensor, threshold: float, offset: float) -> torch.Tensor:
    """IoU of each mask thresholded at ``threshold + offset`` and at ``threshold - offset``.

    Shapes:
        logits: (N, h, w) -> (N,)
    """
    inter = (logits > threshold + offset).flatten(1).sum(1).float()
    union = (logits > threshold - offset).flatten(1).sum(1).float()
    return inter / union.clamp(min=1.0)


def mask_boxes(masks: torch.Tensor) -> torch.Tensor:
    """Tight boxes (x0, y0, x1, y1), inclusive pixel indices; an empty mask gets (0, 0, 0, 0).

    Shapes:
        masks: (N, H, W) bool -> (N, 4) float
    """
    import torch

    n, h, w = masks.shape
    if n == 0:
        return torch.zeros((0, 4), device=masks.device)
    rows, cols = masks.any(2), masks.any(1)
    ar_h = torch.arange(h, device=masks.device)
    ar_w = torch.arange(w, device=masks.device)
    y0 = torch.where(rows, ar_h, h).min(1).values
    y1 = torch.where(rows, ar_h, -1).max(1).values
    x0 = torch.where(cols, ar_w, w).min(1).values
    x1 = torch.where(cols, ar_w, -1).max(1).values
    boxes = torch.stack([x0, y0, x1, y1], 1).float()
    empty = ~rows.any(1)
    boxes[empty] = 0.0
    return boxes


def box_nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    """Greedy non-maximum suppression; indices of the kept boxes, highest score first.

    Boxes are inclusive pixel boxes, so a box's area counts its pixels.

    Shapes:
        boxes: (N, 4), scores: (N,) -> (K,)
    """
    import torch

    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = torch.argsort(scores, descending=True)
    b = boxes[order]
    area = (b[:, 2] - b[:, 0] + 1) * (b[:, 3] - b[:, 1] + 1)
    lt = torch.maximum(b[:, None, :2], b[None, :, :2])
    rb = torch.minimum(b[:, None, 2:], b[None, :, 2:])
    wh = (rb - lt + 1).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    iou = inter / (area[:, None] + area[None, :] - inter)
    # The greedy sweep is sequential: run it on the host, one vector operation per kept box.
    over = (iou > iou_threshold).cpu()
    suppressed = torch.zeros(len(b), dtype=torch.bool)
    keep = []
    for i in range(len(b)):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= over[i]
    return order[torch.tensor(keep, dtype=torch.long, device=b.device)]


class SamSegmenter:
    """``Segmenter``: SAM automatic masks for a frame."""

    def __init__(self, config: SamConfig) -> None:
        import torch
        from transformers import SamModel

        self.config = config
        self.device = resolve_device(config.device)
        model: Any = load_pretrained(SamModel, config.model_path, "SAM", "SamConfig.model_path")
        self._dtype = torch.float16 if config.half and self.device.startswith("cuda") else torch.float32
        self._model = model.to(self.device).eval()
        self._model.vision_encoder.to(self._dtype)
        size = model.config.vision_config.image_size
        self._size = int(size if isinstance(size, int) else size[0])
        self._mean, self._std = pixel_stats(self.device)

    def _preprocess(self, rgb: np.ndarray) -> tuple[torch.Tensor, tuple[int, int]]:
        return sam_input(rgb, self._size, self._mean, self._std)

    def segment(self, frame: Frame) -> Masks:
        """Automatic masks of the frame's image at its resolution, scored by predicted IoU.

        Shapes:
            frame.rgb: (H, W, 3) -> masks (N, H, W), scores (N,)
        """
        import torch
        import torch.nn.functional as F

        rgb = check_rgb(frame.rgb)
        cfg = self.config
        height, width = rgb.shape[:2]
        x, (nh, nw) = self._preprocess(rgb)
        points = torch.from_numpy(point_grid(cfg.points_per_side, height, width)).to(self.device)
        points = points * torch.tensor([nw / width, nh / height], device=self.device)
        logits_kept, scores_kept = [], []
        with torch.inference_mode():
            embeddings = self._model.get_image_embeddings(x.to(self._dtype)).float()
            for start in range(0, len(points), cfg.points_per_batch):
                batch = points[start : start + cfg.points_per_batch]
                out = self._model(
                    image_embeddings=embeddings,
                    input_points=batch[None, :, None, :],
                    input_labels=torch.ones((1, len(batch), 1), dtype=torch.long, device=self.device),
                    multimask_output=True,
                )
                logits = out.pred_masks[0].flatten(0, 1).float()  # (B * 3, h, w) over the padded square
                iou = out.iou_scores[0].flatten().float()
                stable = stability_scores(logits, cfg.mask_threshold, cfg.stability_score_offset)
                keep = (iou >= cfg.pred_iou_thresh) & (stable >= cfg.stability_score_thresh)
                logits_kept.append(logits[keep])
                scores_kept.append(iou[keep])
            logits, scores = torch.cat(logits_kept), torch.cat(scores_kept)
            # Duplicates are suppressed on the low-resolution masks (inside the unpadded part), so that only
            # the survivors are upsampled to the frame.
            low_h = math.ceil(nh * logits.shape[-2] / self._size)
            low_w = math.ceil(nw * logits.shape[-1] / self._size)
            low = logits[:, :low_h, :low_w] > cfg.mask_threshold
            nonempty = low.flatten(1).any(1)
            logits, scores, low = logits[nonempty], scores[nonempty], low[nonempty]
            keep = box_nms(mask_boxes(low), scores, cfg.box_nms_thresh)[: cfg.max_masks]
            logits, scores = logits[keep], scores[keep]
            if len(scores) == 0:
                return Masks(masks=np.zeros((0, height, width), bool), scores=np.zeros(0, np.float32))
            up = F.interpolate(
                logits[:, None], size=(self._size, self._size), mode="bilinear", align_corners=False
            )
            up = F.interpolate(up[:, :, :nh, :nw], size=(height, width), mode="bilinear", align_corners=False)
            masks = up[:, 0] > cfg.mask_threshold
            nonempty = masks.flatten(1).any(1)
            masks, scores = masks[nonempty], scores[nonempty]
        return Masks(
            masks=masks.cpu().numpy(),
            scores=scores.clamp(0.0, 1.0).cpu().numpy().astype(np.float32),
        )
