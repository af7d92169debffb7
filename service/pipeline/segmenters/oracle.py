"""The ``oracle`` segmenter: the ground-truth instance masks of a generated sequence (the paper's
"simulated panoptic"), to evaluate the mapping backend without segmentation errors."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from service.errors import InvalidInput
from service.pipeline.protocols import Masks
from service.records import Frame


class OracleConfig(BaseModel):
    """Options of the oracle segmenter (``type: oracle``)."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["oracle"] = "oracle"
    ignore_ids: tuple[int, ...] = ()
    """Instance ids never returned (e.g. the floor and walls, to mimic the paper's static-map filter)."""
    min_pixels: int = Field(default=1, ge=1)
    """Instances with fewer visible pixels are left out."""

    def build(self) -> OracleSegmenter:
        return OracleSegmenter(self)


class OracleSegmenter:
    """One mask per ground-truth instance id (> 0) visible in the frame, in increasing id order, score 1."""

    def __init__(self, config: OracleConfig | None = None) -> None:
        self.config = config or OracleConfig()

    def segment(self, frame: Frame) -> Masks:
        inst = frame.instances
        if inst is None:
            raise InvalidInput(
                f"frame {frame.frame_idx} has no ground-truth instances; the oracle segmenter needs a generated "
                "sequence (sim:DIR) or another source with instance masks"
            )
        if inst.shape != frame.depth.shape:
            raise InvalidInput(f"instances {inst.shape} and depth {frame.depth.shape} sizes differ")
        ids = np.array(self.instance_ids(frame), dtype=inst.dtype)
        masks = inst[None, :, :] == ids[:, None, None]
        return Masks(masks=masks, scores=np.ones(len(ids), np.float32))

    def instance_ids(self, frame: Frame) -> list[int]:
        """The ids ``segment`` returns masks for, in the same order."""
        if frame.instances is None:
            return []
        drop = set(self.config.ignore_ids)
        ids, counts = np.unique(frame.instances, return_counts=True)
        return [
            i
            for i, c in zip(ids.tolist(), counts.tolist(), strict=True)
            if i > 0 and i not in drop and c >= self.config.min_pixels
        ]
