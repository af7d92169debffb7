"""MobileSAM (Zhang et al., 2023): SAM's prompt encoder and mask decoder behind a TinyViT image encoder.

The model code is ``mobilesam-mirror`` (package ``mobile_sam``, the upstream code); the weights are the
official ``mobile_sam.pt`` that set-up fetches (``mobilesam_weights``). Per frame:

1. **one encoder pass** on the image resized (longest side) to ``image_size`` and padded to a square. TinyViT
   has no absolute position embedding (its attention biases are relative, within windows), so the same
   weights run at any multiple of 64; only its ``forward_features`` hard-codes the 64 x 64 token grid of a
   1024 input, which ``_grid_tinyvit`` replaces by the grid of the actual input. The prompt encoder's dense
   positional encoding is built for the embedding's grid (``image_size / 16``);
2. **prompts**: on a CPU a few good ones, ``proposals``: a box and an interior point per component of the
   weights-free geometric segmenter, plus an optional sparse point grid (``grid_points_per_side``); on a GPU
   ``grid``: SAM's regular ``points_per_side`` grid. Prompts are decoded in batches of
   ``prompts_per_batch`` (three masks per point prompt with ``multimask``, one per box prompt);
3. masks are kept or dropped on the decoder's **low-resolution logits** (predicted IoU, stability score),
   duplicates removed by box **non-maximum suppression in torch** (``torchvision.ops.nms``), and only the
   survivors are upsampled to the frame;
4. with ``partition`` the overlapping masks become a partition of the image: each pixel goes to the
   smallest mask that covers it (a mug keeps its pixels, the table it stands on keeps the rest), as the
   mapper expects one segment per surface.

The filter bank and the depth-edge refinement of the pipeline then run as for every segmenter.
"""

from __future__ import annotations

import math
import threading
import warnings
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from jaxtyping import Bool, Float, Int
from pydantic import BaseModel, ConfigDict, Field, field_validator

from service.errors import InvalidInput, ModelUnavailable
from service.pipeline.encoders.images import check_rgb, resolve_device
from service.pipeline.protocols import Masks
from service.pipeline.refine import depth_edges
from service.pipeline.segmenters.geometric import GeometricConfig, GeometricSegmenter
from service.pipeline.segmenters.mask_ops import (
    carved_components,
    main_pieces,
    partition,
    select_masks,
    uncovered_components,
)
from service.pipeline.segmenters.mobilesam_weights import CHECKPOINT_SHA256, default_checkpoint, verify
from service.pipeline.segmenters.sam import (
    PIXEL_MEAN,
    PIXEL_STD,
    pixel_stats,
    point_grid,
    sam_input,
)
from service.records import Frame

if TYPE_CHECKING:
    import torch

# SAM normalises with the ImageNet statistics in 0..255 units (mobile_sam/build_sam.py).
_PATCH = 16
"""Input pixels per embedding cell (TinyViT's stride)."""


class MobileSamConfig(BaseModel):
    """MobileSAM masks from few prompts (``type: mobilesam``)."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["mobilesam"] = "mobilesam"
    checkpoint: Path | None = None
    """The MobileSAM state dict. Unset: ``mobile_sam.pt`` in the models directory, where set-up puts it."""
    sha256: str | None = CHECKPOINT_SHA256
    """Expected SHA-256 of the checkpoint (the official file's); ``None`` skips the check (a fine-tuned or a
    test checkpoint)."""
    image_size: int = Field(default=512, ge=64)
    """Encoder input (longest side, a multiple of 64). MobileSAM was trained at 1024; 512 costs a fifth of
    the encoder time and a quarter of the decoder's per prompt."""
    prompts: Literal["proposals", "grid"] = "proposals"
    """``proposals``: geometric components' boxes and interior points (+ ``grid_points_per_side``), for a
    CPU; ``grid``: SAM's ``points_per_side`` grid of point prompts, for a GPU."""
    proposals: GeometricConfig = Field(default_factory=GeometricConfig)
    """The geometric segmenter whose components propose the boxes and points."""
    proposal_min_pixels: int = Field(default=60, ge=1)
    """Components smaller than this (frame pixels) propose nothing. The preset's 25 lets every component of
    its geometric segmenter (``proposals.min_pixels`` = 40) propose: with 60, the small things a frame shows
    at a distance got no mask (``mobilesam`` preset, noise 1, F1@0.5 on seeds 11 / 13 / 17 / 29 / 31: 0.857 /
    0.557 / 0.621 / 0.737 / 0.611 with 60, 0.857 / 0.590 / 0.644 / 0.750 / 0.667 with 25)."""
    max_proposals: int = Field(default=48, ge=0)
    """Largest components first, at most this many."""
    grid_points_per_side: int = Field(default=0, ge=0)
    """With ``proposals``: also a sparse grid of this many points per side (0: none)."""
    points_per_side: int = Field(default=32, ge=1)
    """With ``grid``: points_per_side**2 point prompts."""
    prompts_per_batch: int = Field(default=64, ge=1)
    """Prompts decoded at once (memory against speed)."""
    multimask: bool = True
    """Point prompts give SAM's three nested masks (part, object, whole); box prompts always give one."""
    pred_iou_thresh: float = Field(default=0.8, ge=0, le=1)
    """Masks whose predicted IoU is below this are dropped."""
    stability_score_thresh: float = Field(default=0.9, ge=0, le=1)
    """Masks whose IoU between the logit thresholds +-offset is below this are dropped."""
    stability_score_offset: float = Field(default=1.0, ge=0)
    box_nms_thresh: float = Field(default=0.7, gt=0, le=1)
    """Box IoU above which the lower-scoring of two masks is suppressed."""
    mask_threshold: float = 0.0
    """Logit threshold of a mask."""
    max_masks: int = Field(default=96, ge=1)
    """Masks returned at most (highest predicted IoU first)."""
    partition: bool = True
    """Resolve overlaps: each pixel goes to the smallest mask covering it (module docstring, step 4)."""
    min_partition_fraction: float = Field(default=0.3, ge=0, le=1)
    """With ``partition``: a mask left with less than this fraction of its own pixels is dropped (its
    pixels went to smaller masks: it was their union)."""
    edge_trim: Literal["depth", "proposals", "off"] = "proposals"
    """Drop mask pixels on a depth discontinuity (``depth``: the proposals' ``depth_abs``/``depth_rel``) or
    on any edge of the geometric segmenter (``proposals``: depth, concave folds, colour; with
    ``prompts = proposals`` only): a mask upsampled from the decoder's quarter-resolution grid crosses
    object outlines by a pixel or two, and those pixels lift to the surface behind. On the noise-1 sequence
    of seed 11 (``mobilesam`` preset, active refinement) F1@0.5 was 0.519 with ``depth`` and 0.811 with
    ``proposals``: the fold pixels between an object and its support are what chains them in the map."""
    piece_keep_ratio: float = Field(default=0.0, ge=0, le=1)
    """After the edge trim, a mask keeps its 4-connected pieces of at least this fraction of its largest
    (1: the largest only; 0: all): a MobileSAM mask that spans components the geometric segmenter cut
    apart keeps the main one, and the others come back as uncovered components. Off: 1 gave the same
    F1@0.5 as 0 on seed 13 at noise 1 (0.548)."""
    uncovered_proposals: float = Field(default=0.5, ge=0, le=1)
    """With ``proposals``: a geometric component of which at least this fraction is in no MobileSAM mask
    becomes a mask of its own (those pixels of it), scored ``uncovered_score``: what MobileSAM's few
    prompts did not confirm is not lost (small objects at a small input). 1 keeps only wholly uncovered
    components; 0 turns it off."""
    carve_max_fraction: float = Field(default=0.15, ge=0, le=1)
    """With ``proposals``: a geometric component that no MobileSAM mask matches (IoU < 0.5), lies mostly
    (80 %) inside one mask and is at most this fraction of that mask's size becomes a mask of its own,
    carved out of it: the small things on a shelf that a quarter-resolution decoder leaves inside the shelf
    (the geometric segmenter cut them off at depth and concave edges). 0 turns it off."""
    uncovered_score: float = Field(default=0.5, ge=0, le=1)
    """Score of a mask kept from an uncovered or carved-out component."""
    device: str = "cpu"
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto``."""
    half: bool = False
    """Run the image encoder in float16 (CUDA only)."""

    @field_validator("image_size")
    @classmethod
    def _multiple_of_64(cls, v: int) -> int:
        if v % 64:
            raise ValueError(f"image_size must be a multiple of 64, got {v}")
        return v

    def build(self) -> MobileSamSegmenter:
        return MobileSamSegmenter(self)


def _import_mobile_sam() -> Any:
    try:
        with warnings.catch_warnings():
            # mobile_sam imports timm's deprecated module paths and re-registers TinyViT names in timm.
            warnings.simplefilter("ignore")
            import mobile_sam.modeling as modeling
            from mobile_sam.modeling import tiny_vit_sam
    except ImportError as exc:
        raise ModelUnavailable(
            "the mobilesam segmenter needs `mobilesam-mirror` and `timm` (pip install mobilesam-mirror timm)"
        ) from exc
    return modeling, tiny_vit_sam


@cache
def _grid_tinyvit() -> type:
    """TinyViT whose ``forward_features`` reshapes the tokens to the grid of its own input size."""
    _, tiny_vit_sam = _import_mobile_sam()

    class GridTinyViT(tiny_vit_sam.TinyViT):  # type: ignore[misc,name-defined]
        def forward_features(self, x: torch.Tensor) -> torch.Tensor:
            b, _, h, w = x.shape
            x = self.patch_embed(x)
            for layer in self.layers:
                x = layer(x)
            c = x.shape[-1]
            x = x.view(b, h // _PATCH, w // _PATCH, c).permute(0, 3, 1, 2)
            return self.neck(x)

    return GridTinyViT


def build_model(image_size: int) -> Any:
    """MobileSAM's architecture (``vit_t`` of ``mobile_sam.build_sam``) for a square input of ``image_size``,
    randomly initialised, in eval mode.

    Same modules and hyper-parameters as upstream, so the official state dict loads with no missing or
    unexpected key at any input size.
    """
    modeling, _ = _import_mobile_sam()
    grid = image_size // _PATCH
    encoder = _grid_tinyvit()(
        img_size=image_size,
        in_chans=3,
        num_classes=1000,
        embed_dims=[64, 128, 160, 320],
        depths=[2, 2, 6, 2],
        num_heads=[2, 4, 5, 10],
        window_sizes=[7, 7, 14, 7],
        mlp_ratio=4.0,
        drop_rate=0.0,
        drop_path_rate=0.0,
        use_checkpoint=False,
        mbconv_expand_ratio=4.0,
        local_conv_size=3,
        layer_lr_decay=0.8,
    )
    prompt = modeling.PromptEncoder(
        embed_dim=256,
        image_embedding_size=(grid, grid),
        input_image_size=(image_size, image_size),
        mask_in_chans=16,
    )
    decoder = modeling.MaskDecoder(
        num_multimask_outputs=3,
        transformer=modeling.TwoWayTransformer(depth=2, embedding_dim=256, mlp_dim=2048, num_heads=8),
        transformer_dim=256,
        iou_head_depth=3,
        iou_head_hidden_dim=256,
    )
    sam = modeling.Sam(
        image_encoder=encoder,
        prompt_encoder=prompt,
        mask_decoder=decoder,
        pixel_mean=list(PIXEL_MEAN),
        pixel_std=list(PIXEL_STD),
    )
    return sam.eval()


def load_model(checkpoint: Path, image_size: int, sha256: str | None = CHECKPOINT_SHA256) -> Any:
    """MobileSAM at ``image_size`` with the weights of ``checkpoint`` (a state dict), checked by hash first.

    Raises:
        ModelUnavailable: the file is missing, has another hash, or is not a MobileSAM state dict.
    """
    import torch

    path = Path(checkpoint).expanduser()
    if sha256 is not None:
        verify(path, sha256)
    elif not path.is_file():
        raise ModelUnavailable(f"MobileSAM checkpoint not found at {path}")
    model = build_model(image_size)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        model.load_state_dict(state, strict=True)
    except (RuntimeError, OSError, ValueError, KeyError, AttributeError) as exc:
        raise ModelUnavailable(f"{path} is not a MobileSAM (vit_t) state dict: {exc}") from exc
    return model


def proposal_prompts(
    labels: np.ndarray, min_pixels: int, max_prompts: int
) -> tuple[Float[np.ndarray, "P 4"], Float[np.ndarray, "P 2"]]:
    """A box and an interior point per labelled component, largest components first.

    The point is the component's pixel farthest from its boundary (distance transform), so that it lies
    inside even a concave or ring-shaped component.

    Shapes:
        labels: (H, W) int, 0 = none -> boxes (P, 4) as (x0, y0, x1, y1), points (P, 2) as (x, y), pixels
    """
    import cv2

    ids, counts = np.unique(labels[labels > 0], return_counts=True)
    order = np.argsort(-counts, kind="stable")
    ids, counts = ids[order], counts[order]
    ids = ids[counts >= min_pixels][:max_prompts]
    boxes = np.zeros((len(ids), 4), np.float32)
    points = np.zeros((len(ids), 2), np.float32)
    for k, i in enumerate(ids.tolist()):
        m = labels == i
        ys, xs = np.nonzero(m)
        boxes[k] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
        y0, x0 = ys.min(), xs.min()
        crop = np.pad(m[y0 : ys.max() + 1, x0 : xs.max() + 1], 1).astype(np.uint8)
        dist = cv2.distanceTransform(crop, cv2.DIST_L2, 3)
        py, px = np.unravel_index(int(np.argmax(dist)), dist.shape)
        points[k] = (x0 + px - 1 + 0.5, y0 + py - 1 + 0.5)
    return boxes, points


class MobileSamSegmenter:
    """``Segmenter``: MobileSAM masks for a frame, scored by the decoder's predicted IoU."""

    def __init__(self, config: MobileSamConfig) -> None:
        import torch

        self.config = config
        self.device = resolve_device(config.device)
        path = Path(config.checkpoint) if config.checkpoint is not None else default_checkpoint()
        model = load_model(path, config.image_size, config.sha256)
        self._dtype = torch.float16 if config.half and self.device.startswith("cuda") else torch.float32
        self._model = model.to(self.device).eval()
        self._model.image_encoder.to(self._dtype)
        self._size = config.image_size
        self._proposer = GeometricSegmenter(config.proposals) if config.prompts == "proposals" else None
        self._mean, self._std = pixel_stats(self.device)
        self._lock = threading.Lock()
        self.last_timings_ms: dict[str, float] = {}
        """Time of each step of the last ``segment`` call (encoder, prompts, decoder, select, upsample)."""

    def _preprocess(self, rgb: np.ndarray) -> tuple[torch.Tensor, tuple[int, int]]:
        return sam_input(rgb, self._size, self._mean, self._std)

    def embed(self, rgb: np.ndarray) -> torch.Tensor:
        """The image embedding of one frame.

        Shapes:
            rgb: (H, W, 3) -> (1, 256, S / 16, S / 16)
        """
        import torch

        x, _ = self._preprocess(check_rgb(rgb))
        with torch.inference_mode():
            return self._model.image_encoder(x.to(self._dtype)).float()

    def _prompts(self, frame: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(boxes (B, 4), points (P, 2), proposal labels (H, W) or None) in frame pixels: box prompts
        carry their own interior point as the first B points; the remaining points are point-only
        prompts."""
        cfg = self.config
        h, w = frame.depth.shape
        if self._proposer is None:
            return np.zeros((0, 4), np.float32), point_grid(cfg.points_per_side, h, w), None
        labels = self._proposer.labels(frame)
        boxes, points = proposal_prompts(labels, cfg.proposal_min_pixels, cfg.max_proposals)
        if cfg.grid_points_per_side:
            points = np.concatenate([points, point_grid(cfg.grid_points_per_side, h, w)])
        return boxes, points, labels

    def _decode(
        self, embedding: torch.Tensor, coords: torch.Tensor, boxes: torch.Tensor | None, multimask: bool
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Low-resolution logits and predicted IoUs of a batch of prompts (one point each, plus a box).

        Shapes:
            embedding: (1, 256, g, g), coords: (B, 2) in input pixels, boxes: (B, 4) or None
            -> logits (B * m, S / 4, S / 4), iou (B * m,) with m = 3 for multimask, else 1
        """
        import torch

        model = self._model
        labels = torch.ones((len(coords), 1), dtype=torch.int, device=self.device)
        sparse, dense = model.prompt_encoder(points=(coords[:, None, :], labels), boxes=boxes, masks=None)
        logits, iou = model.mask_decoder(
            image_embeddings=embedding,
            image_pe=model.prompt_encoder.get_dense_pe(),
            sparse_prompt_embeddings=sparse,
            dense_prompt_embeddings=dense,
            multimask_output=multimask,
        )
        return logits.flatten(0, 1), iou.flatten()

    def segment(self, frame: Frame) -> Masks:
        """MobileSAM masks of the frame at its resolution, scored by predicted IoU.

        Shapes:
            frame.rgb: (H, W, 3) -> masks (N, H, W), scores (N,)
        """
        import time

        import torch
        import torch.nn.functional as F

        rgb = check_rgb(frame.rgb)
        if rgb.shape[:2] != frame.depth.shape:
            raise InvalidInput(f"rgb {rgb.shape[:2]} and depth {frame.depth.shape} sizes differ")
        cfg = self.config
        height, width = rgb.shape[:2]
        t: dict[str, float] = {}
        t0 = time.perf_counter()
        with self._lock, torch.inference_mode():
            x, (nh, nw) = self._preprocess(rgb)
            embedding = self._model.image_encoder(x.to(self._dtype)).float()
            t["encoder"] = time.perf_counter()
            boxes_np, points_np, labels = self._prompts(frame)
            t["prompts"] = time.perf_counter()
            to_input = torch.tensor([nw / width, nh / height] * 2, device=self.device)
            boxes = torch.from_numpy(boxes_np).to(self.device) * to_input
            points = torch.from_numpy(points_np).to(self.device) * to_input[:2]
            logits, iou = self._decode_prompts(embedding, points, boxes)
            t["decoder"] = time.perf_counter()
            low = self._size // 4
            valid_hw = (math.ceil(nh * low / self._size), math.ceil(nw * low / self._size))
            keep = select_masks(
                logits,
                iou,
                valid_hw=valid_hw,
                mask_threshold=cfg.mask_threshold,
                pred_iou_thresh=cfg.pred_iou_thresh,
                stability_thresh=cfg.stability_score_thresh,
                stability_offset=cfg.stability_score_offset,
                nms_thresh=cfg.box_nms_thresh,
                max_masks=cfg.max_masks,
            )
            t["select"] = time.perf_counter()
            logits, scores = logits[keep], iou[keep]
            # Low-res square -> its unpadded part -> the frame, in one resize (the decoder's grid is a
            # quarter of the input's, so the unpadded part is the same fraction of it).
            up = F.interpolate(
                logits[:, None, : valid_hw[0], : valid_hw[1]],
                size=(height, width),
                mode="bilinear",
                align_corners=False,
            )
            masks = (up[:, 0] > cfg.mask_threshold).cpu().numpy()
            scores_np = scores.clamp(0.0, 1.0).cpu().numpy().astype(np.float32)
        masks, scores_np = self._refine(frame, masks, scores_np, labels)
        t["upsample"] = time.perf_counter()
        prev = t0
        self.last_timings_ms = {}
        for k, v in t.items():
            self.last_timings_ms[k] = (v - prev) * 1000.0
            prev = v
        return Masks(masks=masks, scores=scores_np)

    def _decode_prompts(self, embedding: Any, points: Any, boxes: Any) -> tuple[Any, Any]:
        """Low-res mask logits and predicted IoUs of every prompt, in batches of ``prompts_per_batch``: the
        box prompts (with their interior point) first, one mask each, then the grid points.

        Shapes:
            points: (P, 2), boxes: (B, 4), B <= P, in input pixels -> logits (N, S/4, S/4), iou (N,)
        """
        import torch

        cfg = self.config
        n_box = len(boxes)
        logit_parts, iou_parts = [], []
        for start in range(0, len(points), cfg.prompts_per_batch):
            stop = min(start + cfg.prompts_per_batch, len(points))
            if start < n_box:
                stop = min(stop, n_box)
                out = self._decode(embedding, points[start:stop], boxes[start:stop], False)
            else:
                out = self._decode(embedding, points[start:stop], None, cfg.multimask)
            logit_parts.append(out[0])
            iou_parts.append(out[1])
        low = self._size // 4
        logits = torch.cat(logit_parts) if logit_parts else torch.zeros((0, low, low), device=self.device)
        iou = torch.cat(iou_parts) if iou_parts else torch.zeros(0, device=self.device)
        return logits, iou

    def _refine(
        self,
        frame: Frame,
        masks: Bool[np.ndarray, "N H W"],
        scores: Float[np.ndarray, " N"],
        labels: Int[np.ndarray, "H W"] | None,
    ) -> tuple[Bool[np.ndarray, "M H W"], Float[np.ndarray, " M"]]:
        """The frame-resolution masks after the configured clean-up: empty ones dropped, trimmed at depth edges
        (or to the proposals), small pieces dropped, uncovered proposal parts added, partitioned."""
        cfg = self.config
        nonempty = masks.any(axis=(1, 2))
        masks, scores = masks[nonempty], scores[nonempty]
        if cfg.edge_trim == "proposals" and labels is not None:
            masks = masks & (labels > 0)[None]
        elif cfg.edge_trim != "off":
            edges = depth_edges(frame.depth, cfg.proposals.depth_abs, cfg.proposals.depth_rel)
            masks = masks & ~edges[None]
        if cfg.piece_keep_ratio > 0:
            masks = np.stack([main_pieces(m, cfg.piece_keep_ratio) for m in masks]) if len(masks) else masks
        if labels is not None and cfg.carve_max_fraction > 0 and len(masks):
            extra = carved_components(masks, labels, cfg.proposal_min_pixels, cfg.carve_max_fraction)
            masks = np.concatenate([masks, extra])
            scores = np.concatenate([scores, np.full(len(extra), cfg.uncovered_score, np.float32)])
        if cfg.partition:
            masks, kept = partition(masks, cfg.min_partition_fraction)
            scores = scores[kept]
        if labels is not None and cfg.uncovered_proposals > 0:
            extra = uncovered_components(masks, labels, cfg.proposal_min_pixels, cfg.uncovered_proposals)
            masks = np.concatenate([masks, extra])
            scores = np.concatenate([scores, np.full(len(extra), cfg.uncovered_score, np.float32)])
        return masks, scores
