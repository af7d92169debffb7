"""Input checks and resizing shared by the encoders."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from service.errors import InvalidInput, ModelUnavailable
from service.pipeline.encoders.images import check_rgb, patch_grid, resolve_device, vit_input


def test_check_rgb() -> None:
    img = np.zeros((2, 3, 3), np.uint8)
    assert check_rgb(img) is img
    for bad, match in [
        (np.zeros((2, 3), np.uint8), r"\(H, W, 3\)"),
        (np.zeros((2, 3, 4), np.uint8), r"\(H, W, 3\)"),
        (np.zeros((2, 3, 3), np.float32), "uint8"),
        (np.zeros((0, 3, 3), np.uint8), "at least 1x1"),
        ([[0, 0, 0]], r"\(H, W, 3\)"),
    ]:
        with pytest.raises(InvalidInput, match=match):
            check_rgb(bad)  # type: ignore[arg-type]


def test_patch_grid_keeps_aspect_in_whole_patches() -> None:
    assert patch_grid(480, 640, 448, 14) == (32, 43)
    assert patch_grid(480, 640, 224, 16) == (14, 19)
    assert patch_grid(1, 1, 28, 14) == (2, 2)
    assert patch_grid(1000, 10, 14, 14) == (100, 1)


def test_vit_input_size_and_normalisation() -> None:
    img = np.full((30, 40, 3), 255, np.uint8)
    x = vit_input(img, (2, 3), 8, (0.5, 0.5, 0.5), (0.25, 0.5, 1.0), "cpu")
    assert tuple(x.shape) == (1, 3, 16, 24)
    np.testing.assert_allclose(x[0, :, 0, 0].numpy(), [2.0, 1.0, 0.5], atol=1e-5)


def test_resolve_device() -> None:
    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ModelUnavailable, match="CUDA is not available"):
            resolve_device("cuda:0")
