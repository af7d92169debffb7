"""Mask selection and clean-up for SAM-family decoders (MobileSAM's): which low-resolution masks survive, and how
the survivors become one segment per surface at the frame's resolution.

``select_masks`` keeps masks by predicted IoU and stability and removes duplicates by box NMS on the low-res
logits; ``main_pieces`` drops a mask's small detached pieces; ``partition`` makes overlapping masks a partition
(each pixel to the smallest mask covering it); ``carved_components`` and ``uncovered_components`` add the parts
of the geometric proposals that no mask took.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from jaxtyping import Bool

from service.pipeline.segmenters.sam import mask_boxes, stability_scores

if TYPE_CHECKING:
    import torch


def select_masks(
    logits: torch.Tensor,
    iou: torch.Tensor,
    *,
    valid_hw: tuple[int, int],
    mask_threshold: float,
    pred_iou_thresh: float,
    stability_thresh: float,
    stability_offset: float,
    nms_thresh: float,
    max_masks: int,
) -> torch.Tensor:
    """Indices of the masks kept from the decoder's low-resolution logits, highest predicted IoU first.

    A mask is kept when its predicted IoU and its stability score pass the thresholds and it is not empty
    inside the unpadded part ``valid_hw`` of the square; duplicates are suppressed by box NMS on the
    thresholded low-resolution masks (torchvision's ``nms``, ordered by predicted IoU).

    Shapes:
        logits: (N, h, w), iou: (N,) -> (K,) int64
    """
    import torch
    from torchvision.ops import nms

    vh, vw = valid_hw
    logits = logits[:, :vh, :vw]
    stable = stability_scores(logits, mask_threshold, stability_offset)
    binary = logits > mask_threshold
    ok = (iou >= pred_iou_thresh) & (stable >= stability_thresh) & binary.flatten(1).any(1)
    idx = torch.nonzero(ok).flatten()
    if len(idx) == 0:
        return idx
    boxes = mask_boxes(binary[idx])
    # mask_boxes gives inclusive pixel boxes; nms wants (x0, y0, x1, y1) with exclusive far sides.
    boxes[:, 2:] += 1.0
    keep = nms(boxes, iou[idx].float(), nms_thresh)
    return idx[keep[:max_masks]]


def main_pieces(mask: Bool[np.ndarray, "H W"], keep_ratio: float) -> Bool[np.ndarray, "H W"]:
    """The 4-connected pieces of a mask of at least ``keep_ratio`` times its largest piece's size.

    Shapes:
        mask: (H, W) -> (H, W)
    """
    import cv2

    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=4)
    if n <= 2:
        return mask
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = np.zeros(n, bool)
    keep[1:] = area >= keep_ratio * area.max()
    return keep[np.asarray(lab, dtype=np.int32)]


def partition(masks: Bool[np.ndarray, "N H W"], min_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel to the smallest mask that covers it; masks left with less than ``min_fraction`` of their
    pixels are dropped (their pixels went to smaller ones).

    Returns:
        (masks, indices): the resolved masks and the index of each in the input, in input order.

    Shapes:
        masks: (N, H, W) -> (K, H, W), (K,)
    """
    n = masks.shape[0]
    if n == 0:
        return masks, np.zeros(0, np.int64)
    area = masks.reshape(n, -1).sum(1)
    resolved = _paint(masks, area)
    left = resolved.reshape(n, -1).sum(1)
    keep = np.nonzero((left > 0) & (left >= min_fraction * np.maximum(area, 1)))[0]
    if len(keep) < n:
        # The pixels a dropped mask had taken go back to the next smallest mask that covers them.
        resolved = _paint(masks[keep], area[keep])
    return resolved, keep.astype(np.int64)


def _paint(masks: Bool[np.ndarray, "N H W"], area: np.ndarray) -> Bool[np.ndarray, "N H W"]:
    """Masks painted largest first, so that every smaller mask overwrites the larger where they overlap."""
    n = masks.shape[0]
    owner = np.full(masks.shape[1:], -1, np.int64)
    for i in np.argsort(-area, kind="stable").tolist():
        owner[masks[i]] = i
    return owner[None] == np.arange(n)[:, None, None]


def carved_components(
    masks: Bool[np.ndarray, "N H W"],
    labels: np.ndarray,
    min_pixels: int,
    max_fraction: float,
    min_inside: float = 0.8,
    match_iou: float = 0.5,
) -> Bool[np.ndarray, "K H W"]:
    """Labelled components that no mask matches (IoU < ``match_iou``) and that lie at least ``min_inside``
    inside one mask of at least ``1 / max_fraction`` times their size, in label order.

    Shapes:
        masks: (N, H, W), labels: (H, W) int (0 = none) -> (K, H, W)
    """
    n_lab = int(labels.max()) + 1
    size = np.bincount(labels.ravel(), minlength=n_lab)
    area = masks.reshape(len(masks), -1).sum(1)
    inter = np.stack([np.bincount(labels[m], minlength=n_lab) for m in masks])  # (N, L)
    iou = inter / np.maximum(size[None] + area[:, None] - inter, 1)
    host = np.argmax(inter, axis=0)
    inside = inter[host, np.arange(n_lab)] / np.maximum(size, 1)
    ok = (
        (size >= min_pixels)
        & (iou.max(axis=0) < match_iou)
        & (inside >= min_inside)
        & (size <= max_fraction * area[host])
    )
    ok[0] = False
    ids = np.nonzero(ok)[0]
    return labels[None] == ids[:, None, None]


def uncovered_components(
    masks: Bool[np.ndarray, "N H W"], labels: np.ndarray, min_pixels: int, min_fraction: float
) -> Bool[np.ndarray, "K H W"]:
    """The parts outside every mask of the labelled components that are at least ``min_fraction``
    outside, and at least ``min_pixels`` large, in label order.

    Shapes:
        masks: (N, H, W), labels: (H, W) int (0 = none) -> (K, H, W)
    """
    covered = np.asarray(masks.any(axis=0)) if len(masks) else np.zeros(labels.shape, bool)
    n = int(labels.max()) + 1
    total = np.bincount(labels.ravel(), minlength=n)
    free = np.bincount(labels[~covered], minlength=n)
    ids = [i for i in range(1, n) if free[i] >= min_pixels and free[i] >= min_fraction * max(total[i], 1)]
    if not ids:
        return np.zeros((0, *labels.shape), bool)
    return (labels[None] == np.array(ids)[:, None, None]) & ~covered[None]
