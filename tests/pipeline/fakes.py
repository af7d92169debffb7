"""Small stand-in encoders for pipeline tests: real arithmetic on the image, no model weights."""

from __future__ import annotations

import numpy as np

from service.pipeline.protocols import FeatureMap


class ColourEncoder:
    """Dense features: mean colour and a constant per 8x8 cell; counts its passes."""

    dim = 4

    def __init__(self) -> None:
        self.passes = 0

    def encode(self, rgb: np.ndarray) -> FeatureMap:
        self.passes += 1
        h, w = -(-rgb.shape[0] // 8), -(-rgb.shape[1] // 8)
        pad = np.zeros((h * 8, w * 8, 3), np.float32)
        pad[: rgb.shape[0], : rgb.shape[1]] = rgb
        cells = pad.reshape(h, 8, w, 8, 3).mean(axis=(1, 3)) / 255.0
        return FeatureMap(features=np.concatenate([cells, np.ones((h, w, 1), np.float32)], axis=-1))


class FakeText:
    name = "fake-vl"
    dim = 3

    def encode_text(self, texts: list[str]) -> np.ndarray:
        out = np.zeros((len(texts), 3), np.float32)
        for i, t in enumerate(texts):
            out[i, len(t) % 3] = 1.0
        return out


class FakeVL:
    """Vision-language features: the colour of the pixels inside each mask, normalised."""

    name = "fake-vl"
    dim = 3

    def __init__(self) -> None:
        self.passes = 0

    def encode(self, rgb: np.ndarray) -> FeatureMap:
        self.passes += 1
        return FeatureMap(features=rgb.astype(np.float32) + 1.0)

    def pool(self, fmap: FeatureMap, masks: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
        out = np.stack([fmap.features[m].mean(axis=0) if m.any() else np.zeros(3) for m in masks]).astype(
            np.float32
        )
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)

    def text_encoder(self) -> FakeText:
        return FakeText()
