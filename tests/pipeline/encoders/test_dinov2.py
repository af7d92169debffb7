"""DINOv2 loading and patch features, on a tiny random model of the same architecture saved by the test."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import TypeAdapter, ValidationError

from service.errors import InvalidInput, ModelUnavailable
from service.pipeline.encoders import DenseEncoderConfig, DinoV2Config, pool_masks
from service.pipeline.encoders.images import IMAGENET_MEAN, IMAGENET_STD, vit_input
from service.pipeline.protocols import DenseEncoder


@pytest.fixture(scope="module")
def tiny_dinov2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    cfg = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=3,
        num_attention_heads=2,
        mlp_ratio=2,
        patch_size=14,
        image_size=56,
    )
    path = tmp_path_factory.mktemp("dinov2-tiny")
    Dinov2Model(cfg).eval().save_pretrained(path)
    return path


def _reference_tokens(
    path: Path, rgb: np.ndarray, grid: tuple[int, int], layer: int, norm: bool
) -> np.ndarray:
    from transformers import Dinov2Model

    model = Dinov2Model.from_pretrained(path).eval()
    x = vit_input(rgb, grid, 14, IMAGENET_MEAN, IMAGENET_STD, "cpu")
    with torch.inference_mode():
        tokens = model(pixel_values=x, output_hidden_states=True).hidden_states[layer]
        if norm:
            tokens = model.layernorm(tokens)
    return tokens[0, 1:].reshape(*grid, -1).numpy()


@pytest.mark.parametrize(("layer", "norm"), [(2, True), (-1, False), (0, True)])
def test_patch_tokens_of_the_chosen_layer(tiny_dinov2: Path, layer: int, norm: bool) -> None:
    enc = DinoV2Config(
        model_path=str(tiny_dinov2), layer=layer, layernorm=norm, resolution=56, device="cpu"
    ).build()
    assert isinstance(enc, DenseEncoder) and enc.dim == 32
    rgb = np.random.default_rng(3).integers(0, 256, (60, 90, 3), dtype=np.uint8)
    fmap = enc.encode(rgb)
    # short side 60 -> 56 = 4 patches; long side 90 * 56 / 60 = 84 = 6 patches
    assert fmap.features.shape == (4, 6, 32) and fmap.features.dtype == np.float32
    expected = _reference_tokens(tiny_dinov2, rgb, (4, 6), layer, norm)
    np.testing.assert_allclose(fmap.features, expected, atol=1e-4)
    desc = enc.pool(fmap, np.ones((1, 60, 90), bool))
    np.testing.assert_allclose(desc, pool_masks(fmap.features, np.ones((1, 60, 90), bool)))


def test_bad_config_and_missing_weights(tiny_dinov2: Path, tmp_path: Path) -> None:
    with pytest.raises(InvalidInput, match="out of range"):
        DinoV2Config(model_path=str(tiny_dinov2), layer=7, device="cpu").build()
    with pytest.raises(ModelUnavailable, match=r"DinoV2Config\.model_path"):
        DinoV2Config(model_path=str(tmp_path / "nothing-here"), device="cpu").build()
    with pytest.raises(ValidationError):
        TypeAdapter(DenseEncoderConfig).validate_python({"type": "dinov2"})  # model_path is required
    cfg = TypeAdapter(DenseEncoderConfig).validate_python({"type": "dinov2", "model_path": "x", "layer": 5})
    assert isinstance(cfg, DinoV2Config) and cfg.layer == 5


def test_bad_images(tiny_dinov2: Path) -> None:
    enc = DinoV2Config(model_path=str(tiny_dinov2), resolution=28, device="cpu").build()
    with pytest.raises(InvalidInput):
        enc.encode(np.zeros((10, 10, 4), np.uint8))
    assert enc.encode(np.zeros((1, 1, 3), np.uint8)).features.shape == (2, 2, 32)
