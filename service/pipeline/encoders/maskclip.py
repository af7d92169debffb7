"""MaskCLIP patch embeddings with the paper's gated integration of a global frame embedding.

Dense features (Zhou et al., "Extract Free Dense Labels from CLIP", 2022): the vision tower runs up to its
penultimate layer; the tokens then take the last layer's value path only, skipping query-key attention,
whose softmax mixes every patch with the whole image:

    p = visual_projection(post_layernorm(out_proj(v_proj(layer_norm1(h)))))

with ``h`` the penultimate hidden states. Like ClearCLIP, the residual and the MLP of the last block are
left out, which keeps each output tied to its own patch. ``p`` lives in CLIP's joint image-text space.

Gated integration (Section 3.3 of the paper, which gives no formula; this is the one implemented): with
``g`` the L2-normalised global CLIP embedding of the whole frame and ``f`` a normalised patch embedding,

    s = cos(f, g),   a = gate_max * sigmoid((s - gate_threshold) / gate_temperature),
    f' = normalise((1 - a) * f + a * g),

per patch, then pooled inside each mask with the coverage weights. Patches that agree with the scene
(high ``s``) take on its global semantics ("couch" rather than "fabric pattern"), outliers (low ``s``) keep
their own. The global embedding comes from a separate pass at the model's native resolution (the whole
frame resized to a square, as CLIP was trained), or from the CLS token of the dense pass when
``global_resolution`` is unset.
"""

from __future__ import annotations

import inspect
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from jaxtyping import Bool, Float
from pydantic import BaseModel, ConfigDict, Field

from service.errors import InvalidInput
from service.pipeline.encoders.hf import load_pretrained
from service.pipeline.encoders.images import (
    CLIP_MEAN,
    CLIP_STD,
    check_rgb,
    patch_grid,
    resolve_device,
    vit_input,
)
from service.pipeline.encoders.pooling import cell_coverage, check_mask_weights, l2_normalise, pool_cells
from service.pipeline.protocols import FeatureMap

if TYPE_CHECKING:
    import torch


def maskclip_name(model_path: str) -> str:
    """Default embedding-space name for a CLIP checkpoint: ``maskclip-`` and the checkpoint's last path part."""
    stem = Path(str(model_path).rstrip("/")).name.lower() or "clip"
    return f"maskclip-{stem}"


class MaskCLIPConfig(BaseModel):
    """Open-vocabulary features from CLIP (MaskCLIP + gated integration): the paper's encoder."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["maskclip"] = "maskclip"
    model_path: str
    """CLIP checkpoint with tokenizer written by ``save_pretrained`` (e.g. openai/clip-vit-base-patch16), or a
    hub id in the local cache."""
    name: str | None = None
    """Name of the embedding space stored on maps. Unset: ``maskclip-<last part of model_path>``."""
    resolution: int = Field(default=448, ge=8)
    """Approximate short side in pixels of the dense pass (position embeddings are interpolated)."""
    global_resolution: int | None = 224
    """Square input size of the global pass; unset: the CLS token of the dense pass is the global embedding."""
    gate: bool = True
    """Gated integration with the global embedding; off: pure MaskCLIP patch features."""
    gate_threshold: float = 0.25
    """Cosine similarity at which a patch takes half of ``gate_max``."""
    gate_temperature: float = Field(default=0.05, gt=0)
    """Softness of the gate in units of cosine similarity."""
    gate_max: float = Field(default=0.5, ge=0, le=1)
    """Largest share of the global embedding in a patch feature."""
    device: str = "auto"
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto``."""
    half: bool = False
    """Run the vision tower in float16 (CUDA only)."""

    def build(self) -> MaskCLIPEncoder:
        return MaskCLIPEncoder(self)

    @property
    def space_name(self) -> str:
        return self.name or maskclip_name(self.model_path)


def load_clip(model_path: str) -> Any:
    from transformers import CLIPModel

    return load_pretrained(CLIPModel, model_path, "CLIP", "MaskCLIPConfig.model_path")


class _WithConfig:
    """``from_pretrained`` of a transformers class with a given config (for ``load_pretrained``)."""

    def __init__(self, cls: Any, config: Any) -> None:
        self._cls, self._config = cls, config

    def from_pretrained(self, source: str, **kwargs: Any) -> Any:
        return self._cls.from_pretrained(source, config=self._config, **kwargs)


class CLIPTextEncoder:
    """``TextEncoder`` of a MaskCLIP space: CLIP's text tower and tokenizer from the same checkpoint."""

    def __init__(self, text_model: Any, text_projection: Any, tokenizer: Any, name: str, device: str) -> None:
        self._text_model = text_model
        self._projection = text_projection
        self._tokenizer = tokenizer
        self._device = device
        self._lock = threading.Lock()
        self.name = name
        self.dim = int(text_projection.out_features)
        self._max_length = int(text_model.config.max_position_embeddings)

    @classmethod
    def load(cls, model_path: str, name: str | None = None, device: str = "cpu") -> CLIPTextEncoder:
        """Loads only the text tower (and projection) of the CLIP checkpoint at ``model_path``, and its tokenizer."""
        from transformers import AutoTokenizer, CLIPConfig, CLIPTextModelWithProjection

        device = resolve_device(device)
        full = load_pretrained(CLIPConfig, model_path, "the CLIP config", "MaskCLIPConfig.model_path")
        # The text config nested in a CLIP config carries a default projection size; the model's is on top.
        text_config = full.text_config
        text_config.projection_dim = full.projection_dim
        loader = _WithConfig(CLIPTextModelWithProjection, text_config)
        model = load_pretrained(loader, model_path, "CLIP's text tower", "MaskCLIPConfig.model_path")
        model = model.to(device).eval()
        tokenizer = load_pretrained(
            AutoTokenizer, model_path, "the CLIP tokenizer", "MaskCLIPConfig.model_path"
        )
        return cls(
            model.text_model, model.text_projection, tokenizer, name or maskclip_name(model_path), device
        )

    def encode_text(self, texts: list[str]) -> Float[np.ndarray, "T E"]:
        """L2-normalised text embeddings (float32), one row per text."""
        import torch

        if isinstance(texts, str) or not all(isinstance(t, str) for t in texts):
            raise InvalidInput("texts must be a list of strings")
        if not texts:
            return np.zeros((0, self.dim), np.float32)
        with self._lock, torch.inference_mode():
            tok = self._tokenizer(
                list(texts), padding=True, truncation=True, max_length=self._max_length, return_tensors="pt"
            )
            out = self._text_model(
                input_ids=tok["input_ids"].to(self._device),
                attention_mask=tok["attention_mask"].to(self._device),
            )
            emb = self._projection(out.pooler_output)
        return l2_normalise(emb.float().cpu().numpy())


class MaskCLIPEncoder:
    """``VisionLanguageEncoder``: MaskCLIP patch embeddings, gated by the frame's global CLIP embedding."""

    def __init__(self, config: MaskCLIPConfig) -> None:
        import torch
        from transformers import AutoTokenizer

        self.config = config
        self.device = resolve_device(config.device)
        model = load_clip(config.model_path).eval()
        tokenizer = load_pretrained(
            AutoTokenizer, config.model_path, "the CLIP tokenizer", "MaskCLIPConfig.model_path"
        )
        self._dtype = torch.float16 if config.half and self.device.startswith("cuda") else torch.float32
        self._model = model.to(self.device)
        self._vision = self._model.vision_model.to(self._dtype)
        self._projection = self._model.visual_projection.to(self._dtype)
        self._patch = int(model.config.vision_config.patch_size)
        self.name = config.space_name
        self.dim = int(model.config.projection_dim)
        self._text = CLIPTextEncoder(
            self._model.text_model, self._model.text_projection, tokenizer, self.name, self.device
        )
        # transformers 4.x encoder layers also take a causal mask argument; 5.x does not.
        params = inspect.signature(self._vision.encoder.layers[0].forward).parameters
        self._layer_kwargs = {"causal_attention_mask": None} if "causal_attention_mask" in params else {}

    def _layer(self, layer: Any, h: torch.Tensor) -> torch.Tensor:
        out = layer(h, attention_mask=None, **self._layer_kwargs)
        return out[0] if isinstance(out, tuple) else out

    def _tower_until_last(self, x: torch.Tensor) -> torch.Tensor:
        """Hidden states entering the last block (the penultimate layer's output).

        Shapes:
            x: (1, 3, H', W') -> (1, 1 + h * w, D)
        """
        vision = self._vision
        h = vision.pre_layrnorm(vision.embeddings(x, interpolate_pos_encoding=True))
        for layer in vision.encoder.layers[:-1]:
            h = self._layer(layer, h)
        return h

    def _value_path(self, h: torch.Tensor) -> torch.Tensor:
        """MaskCLIP: the last block's value and output projections, post layer norm, visual projection.

        Shapes:
            h: (1, T, D) -> (1, T, E)
        """
        last = self._vision.encoder.layers[-1]
        v = last.self_attn.out_proj(last.self_attn.v_proj(last.layer_norm1(h)))
        return self._projection(self._vision.post_layernorm(v))

    def _cls_embedding(self, h: torch.Tensor) -> torch.Tensor:
        """CLIP's own image embedding from the penultimate hidden states (full last block, CLS token).

        Shapes:
            h: (1, T, D) -> (E,)
        """
        out = self._layer(self._vision.encoder.layers[-1], h)
        return self._projection(self._vision.post_layernorm(out[:, 0]))[0]

    def encode(self, rgb: np.ndarray) -> FeatureMap:
        """Patch embeddings in CLIP space and the global frame embedding.

        Shapes:
            rgb: (H, W, 3) uint8 -> features (h, w, E), global_feature (E,)
        """
        import torch

        check_rgb(rgb)
        grid = patch_grid(rgb.shape[0], rgb.shape[1], self.config.resolution, self._patch)
        x = vit_input(rgb, grid, self._patch, CLIP_MEAN, CLIP_STD, self.device).to(self._dtype)
        with torch.inference_mode():
            h = self._tower_until_last(x)
            patches = self._value_path(h)[0, 1:].reshape(grid[0], grid[1], -1)
            if self.config.global_resolution is None:
                glob = self._cls_embedding(h)
            else:
                n = max(1, round(self.config.global_resolution / self._patch))
                xg = vit_input(rgb, (n, n), self._patch, CLIP_MEAN, CLIP_STD, self.device).to(self._dtype)
                glob = self._cls_embedding(self._tower_until_last(xg))
        return FeatureMap(
            features=patches.float().cpu().numpy(),
            global_feature=glob.float().cpu().numpy().astype(np.float32),
        )

    def gated(self, fmap: FeatureMap) -> Float[np.ndarray, "h w E"]:
        """Per-patch gated integration with the global embedding (see the module docstring); unit rows.

        Shapes:
            fmap.features: (h, w, E) -> (h, w, E)
        """
        h, w, e = fmap.features.shape
        patches = l2_normalise(fmap.features.reshape(-1, e))
        if not self.config.gate or fmap.global_feature is None:
            return patches.reshape(h, w, e)
        g = l2_normalise(np.asarray(fmap.global_feature, np.float32)[None])[0]
        sim = patches @ g
        a = self.config.gate_max / (
            1.0 + np.exp(-(sim - self.config.gate_threshold) / self.config.gate_temperature)
        )
        mixed = (1.0 - a)[:, None] * patches + a[:, None] * g[None]
        return l2_normalise(mixed.astype(np.float32)).reshape(h, w, e)

    def pool(
        self,
        fmap: FeatureMap,
        masks: Bool[np.ndarray, "N H W"],
        weights: Float[np.ndarray, " N"] | None = None,
    ) -> Float[np.ndarray, "N E"]:
        """One L2-normalised embedding per mask: gated patch embeddings averaged with coverage weights.

        Shapes:
            masks: (N, H, W) -> (N, E); an empty mask gets a zero row
        """
        masks = np.asarray(masks, bool)
        check_mask_weights(weights, masks.shape[0] if masks.ndim == 3 else -1)
        feats = self.gated(fmap)
        means, _ = pool_cells(feats, cell_coverage(masks, feats.shape[:2]))
        return l2_normalise(means)

    def text_encoder(self) -> CLIPTextEncoder:
        return self._text
