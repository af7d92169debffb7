"""Input checks and conversions shared by the encoders."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from jaxtyping import UInt8

from service.errors import InvalidInput, ModelUnavailable

if TYPE_CHECKING:
    import torch


def check_rgb(rgb: np.ndarray) -> UInt8[np.ndarray, "H W 3"]:
    """The image itself when it is a usable H x W x 3 uint8 array, else ``InvalidInput``."""
    if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3:
        shape = getattr(rgb, "shape", None)
        raise InvalidInput(f"rgb must be an (H, W, 3) uint8 array, got shape {shape}")
    if rgb.dtype != np.uint8:
        raise InvalidInput(f"rgb must be uint8 (0..255), got {rgb.dtype}")
    if rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise InvalidInput(f"rgb must be at least 1x1 pixels, got {rgb.shape[:2]}")
    return rgb


def to_tensor(rgb: UInt8[np.ndarray, "H W 3"], device: str) -> torch.Tensor:
    """Image as a float tensor in [0, 1].

    Shapes:
        rgb: (H, W, 3) -> (1, 3, H, W)
    """
    import torch

    return torch.from_numpy(np.ascontiguousarray(rgb)).to(device).permute(2, 0, 1)[None].float().div_(255.0)


def resolve_device(device: str) -> str:
    """``auto`` -> ``cuda`` when available, else ``cpu``; an explicit CUDA device must exist."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ModelUnavailable(
            f"device {device!r} was configured but CUDA is not available; use 'cpu' or 'auto'"
        )
    return device
