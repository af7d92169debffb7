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


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def patch_grid(height: int, width: int, short_side: int, patch: int) -> tuple[int, int]:
    """Patches (rows, columns) of an image resized so that its short side is about ``short_side``.

    Both sides are rounded to whole patches (at least one), keeping the aspect ratio as well as that allows.
    """
    scale = short_side / min(height, width)
    return max(1, round(height * scale / patch)), max(1, round(width * scale / patch))


def vit_input(
    rgb: UInt8[np.ndarray, "H W 3"],
    grid: tuple[int, int],
    patch: int,
    mean: tuple[float, float, float],
    std: tuple[float, float, float],
    device: str,
) -> torch.Tensor:
    """Image resized (bilinear, antialiased) to ``grid`` patches and normalised for a vision transformer.

    Shapes:
        rgb: (H, W, 3) -> (1, 3, grid[0] * patch, grid[1] * patch)
    """
    import torch
    import torch.nn.functional as F

    x = to_tensor(rgb, device)
    size = (grid[0] * patch, grid[1] * patch)
    if tuple(x.shape[-2:]) != size:
        x = F.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False)
    m = torch.tensor(mean, device=device).view(1, 3, 1, 1)
    s = torch.tensor(std, device=device).view(1, 3, 1, 1)
    return (x - m) / s
