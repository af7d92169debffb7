"""The pluggable parts of the perception pipeline. Implementations are chosen by a ``type`` key in config.

Shapes use H, W for the image, h, w for a feature map, D for dense features, E for the vision-language
embedding. Implementations return numpy (float32) so that nothing downstream depends on torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from jaxtyping import Bool, Float

from service.records import Frame


@dataclass(frozen=True, eq=False)
class Masks:
    """Candidate masks of one frame, possibly overlapping, before the filter bank."""

    masks: Bool[np.ndarray, "N H W"]
    scores: Float[np.ndarray, "N"]
    """Segmenter confidence per mask in [0, 1]."""


@dataclass(frozen=True, eq=False)
class FeatureMap:
    """A per-frame feature map, computed once and pooled inside each mask."""

    features: Float[np.ndarray, "h w C"]
    """Cell features, not normalised (pooling normalises the result)."""
    global_feature: Float[np.ndarray, "C"] | None = None
    """Whole-frame embedding (CLIP image embedding) for gated integration; ``None`` when not available."""


@runtime_checkable
class Segmenter(Protocol):
    """Proposes masks for a frame (SAM, FastSAM, geometric, oracle)."""

    def segment(self, frame: Frame) -> Masks: ...


@runtime_checkable
class DenseEncoder(Protocol):
    """Dense visual features for association (DINOv2 patches, EfficientNet maps): one pass per frame."""

    dim: int

    def encode(self, rgb: np.ndarray) -> FeatureMap: ...


@runtime_checkable
class TextEncoder(Protocol):
    """Embeds text queries into the space of a ``VisionLanguageEncoder``."""

    name: str
    """Equal to the name of the vision-language encoder whose space it embeds into."""
    dim: int

    def encode_text(self, texts: list[str]) -> Float[np.ndarray, "T E"]:
        """L2-normalised embeddings, one row per text."""
        ...


@runtime_checkable
class VisionLanguageEncoder(Protocol):
    """Open-vocabulary features (MaskCLIP, ConSE): one pass per frame, pooled inside masks."""

    name: str
    dim: int

    def encode(self, rgb: np.ndarray) -> FeatureMap: ...

    def pool(
        self,
        fmap: FeatureMap,
        masks: Bool[np.ndarray, "N H W"],
        weights: Float[np.ndarray, "N"] | None = None,
    ) -> Float[np.ndarray, "N E"]:
        """One L2-normalised embedding per mask (gated integration happens here for MaskCLIP)."""
        ...

    def text_encoder(self) -> TextEncoder: ...
