"""Flying pixels between the two sides of a depth edge leave the masks; the sides themselves stay."""

from __future__ import annotations

import numpy as np

from service.pipeline.refine import RefineConfig, flying_pixels, refine_masks


def _step() -> np.ndarray:
    """A box at 1.0 m in front of a wall at 2.0 m, left half / right half, one column of flying pixels."""
    d = np.full((20, 20), 2.0, np.float32)
    d[:, :10] = 1.0
    d[:, 10] = 1.5  # mixed depth between the sides
    return d


def test_mixed_pixels_are_flying_and_the_edge_sides_are_not() -> None:
    f = flying_pixels(_step(), 0.03, 0.03)
    assert f[:, 10].all()
    assert f.sum() == 20  # the near side (column 9) and the far side (column 11) are kept


def test_a_slanted_plane_within_the_threshold_is_not_flying() -> None:
    # 1 cm of depth per pixel: a 3x3 range of 2 cm, below max(3 cm, 3 % of z).
    d = (1.0 + 0.01 * np.arange(20, dtype=np.float32))[None].repeat(20, 0)
    assert not flying_pixels(d, 0.03, 0.03).any()


def test_missing_depth_is_never_flying_nor_a_neighbour() -> None:
    d = np.full((10, 10), 1.0, np.float32)
    d[5, 5] = 0.0
    assert not flying_pixels(d, 0.03, 0.03).any()


def test_refine_masks_drops_flying_pixels_when_enabled() -> None:
    d = _step()
    masks = np.zeros((1, 20, 20), bool)
    masks[0, :, :11] = True  # the box and its curtain column
    out = refine_masks(masks, d, RefineConfig(flying=True))
    assert not out[0, :, 10].any() and out[0, :, :10].all()
    kept = refine_masks(masks, d, RefineConfig(enabled=False))  # the default keeps them
    assert kept[0, :, 10].all()
