"""Coverage-weighted pooling of cell features inside masks."""

from __future__ import annotations

import numpy as np
import pytest

from service.errors import InvalidInput
from service.pipeline.encoders.pooling import cell_coverage, l2_normalise, pool_cells, pool_masks


def test_coverage_is_exact_on_a_divisible_grid() -> None:
    masks = np.zeros((2, 8, 12), bool)
    masks[0, 0:4, 0:4] = True  # exactly cell (0, 0)
    masks[1, 2:6, 2:4] = True  # half of the column of cells (0, 0) and (1, 0)
    cov = cell_coverage(masks, (2, 3))
    expected0 = np.array([[1, 0, 0], [0, 0, 0]], np.float32)
    expected1 = np.array([[0.25, 0, 0], [0.25, 0, 0]], np.float32)
    np.testing.assert_array_equal(cov[0], expected0)
    np.testing.assert_array_equal(cov[1], expected1)


def test_coverage_on_an_indivisible_grid_sums_to_the_area() -> None:
    rng = np.random.default_rng(1)
    masks = rng.random((3, 31, 45)) > 0.6
    cov = cell_coverage(masks, (7, 10))
    assert cov.shape == (3, 7, 10)
    assert np.all((cov >= 0) & (cov <= 1))
    full = cell_coverage(np.ones((1, 31, 45), bool), (7, 10))
    np.testing.assert_allclose(full, 1.0, atol=1e-6)
    np.testing.assert_allclose(cov.mean(axis=(1, 2)), masks.mean(axis=(1, 2)), atol=0.05)


def test_pool_weights_cells_by_coverage() -> None:
    feats = np.zeros((1, 2, 2), np.float32)
    feats[0, 0] = [1.0, 0.0]
    feats[0, 1] = [0.0, 1.0]
    masks = np.zeros((2, 4, 8), bool)
    masks[0, :, 0:4] = True  # all of cell 0
    masks[0, :, 4:5] = True  # a quarter of cell 1
    means, total = pool_cells(feats, cell_coverage(masks, (1, 2)))
    np.testing.assert_allclose(means[0], [0.8, 0.2], atol=1e-6)
    assert total[0] == pytest.approx(1.25)
    assert np.all(means[1] == 0) and total[1] == 0  # empty mask
    pooled = pool_masks(feats, masks)
    np.testing.assert_allclose(pooled[0], np.array([0.8, 0.2]) / np.hypot(0.8, 0.2), atol=1e-6)
    assert np.all(pooled[1] == 0)


def test_no_masks_and_bad_shapes() -> None:
    assert pool_masks(np.ones((2, 2, 5), np.float32), np.zeros((0, 4, 4), bool)).shape == (0, 5)
    with pytest.raises(InvalidInput):
        cell_coverage(np.zeros((4, 4), bool), (2, 2))
    with pytest.raises(InvalidInput):
        pool_cells(np.ones((3, 2, 5), np.float32), np.zeros((1, 2, 2), np.float32))
    np.testing.assert_array_equal(l2_normalise(np.zeros((1, 3), np.float32)), np.zeros((1, 3)))
