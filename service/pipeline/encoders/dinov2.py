"""DINOv2 patch tokens from an intermediate layer (the paper's ``DenseEncoder``), through transformers.

One pass per frame: the image is resized so that its short side is about ``resolution`` pixels (both sides
whole patches; DINOv2 interpolates its position embeddings), and the tokens of hidden layer ``layer``
(without the CLS and any register tokens) become an h x w x C map, optionally through the final layer norm
(as ``get_intermediate_layers(norm=True)`` does in the reference code).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from jaxtyping import Float
from pydantic import BaseModel, ConfigDict, Field

from service.errors import InvalidInput
from service.pipeline.encoders.hf import load_pretrained
from service.pipeline.encoders.images import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    check_rgb,
    patch_grid,
    resolve_device,
    vit_input,
)
from service.pipeline.encoders.pooling import pool_masks
from service.pipeline.protocols import FeatureMap


class DinoV2Config(BaseModel):
    """Dense features from DINOv2 patch tokens (the paper's data-association features)."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["dinov2"] = "dinov2"
    model_path: str
    """Directory written by ``save_pretrained`` (e.g. a copy of facebook/dinov2-small), or a hub id in the local cache."""
    layer: int = -4
    """Index into the hidden states (0: embeddings, i: output of block i; negative counts from the end).
    -4 is block 9 of the 12 of ViT-S/B, an intermediate layer as in the paper."""
    layernorm: bool = True
    """Apply the model's final layer norm to the chosen layer's tokens."""
    resolution: int = Field(default=448, ge=14)
    """Approximate short side in pixels of the network input (multiples of the patch size)."""
    device: str = "auto"
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto``."""
    half: bool = False
    """Run in float16 (CUDA only)."""

    def build(self) -> DinoV2Encoder:
        return DinoV2Encoder(self)


class DinoV2Encoder:
    """``DenseEncoder``: DINOv2 patch tokens of one layer."""

    def __init__(self, config: DinoV2Config) -> None:
        import torch
        from transformers import Dinov2Model

        self.config = config
        self.device = resolve_device(config.device)
        model = load_pretrained(Dinov2Model, config.model_path, "DINOv2", "DinoV2Config.model_path")
        n_states = model.config.num_hidden_layers + 1
        if not -n_states <= config.layer < n_states:
            raise InvalidInput(
                f"layer {config.layer} is out of range for a model with {n_states} hidden states"
            )
        # Blocks after the chosen layer cannot change its tokens: drop them instead of computing them.
        self._keep = config.layer % n_states
        model.encoder.layer = model.encoder.layer[: self._keep]
        self._dtype = torch.float16 if config.half and self.device.startswith("cuda") else torch.float32
        self._model = model.to(self.device, self._dtype).eval()
        self._patch = int(model.config.patch_size)
        self._skip = 1 + int(getattr(model.config, "num_register_tokens", 0) or 0)
        self.dim = int(model.config.hidden_size)

    def encode(self, rgb: np.ndarray) -> FeatureMap:
        """Patch features of one frame (float32, not normalised).

        Shapes:
            rgb: (H, W, 3) uint8 -> features (h, w, C) with h / w the patch grid of the resized image
        """
        import torch

        check_rgb(rgb)
        grid = patch_grid(rgb.shape[0], rgb.shape[1], self.config.resolution, self._patch)
        x = vit_input(rgb, grid, self._patch, IMAGENET_MEAN, IMAGENET_STD, self.device).to(self._dtype)
        with torch.inference_mode():
            out = self._model(pixel_values=x, output_hidden_states=True)
            # The last hidden state is the chosen layer's output after the model's final layer norm.
            tokens = out.last_hidden_state if self.config.layernorm else out.hidden_states[-1]
            patches = tokens[0, self._skip :].reshape(grid[0], grid[1], -1)
        return FeatureMap(features=patches.float().cpu().numpy())

    def pool(self, fmap: FeatureMap, masks: np.ndarray) -> Float[np.ndarray, "N C"]:
        """L2-normalised per-mask descriptors (``pooling.pool_masks``).

        Shapes:
            masks: (N, H, W) -> (N, C)
        """
        return pool_masks(fmap.features, masks)
