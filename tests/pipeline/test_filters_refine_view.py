"""Filter bank, depth-edge refinement and view quality."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from service.pipeline.filters import FilterConfig, filter_bank, pixel_boxes
from service.pipeline.protocols import Masks
from service.pipeline.refine import RefineConfig, depth_edges, refine_masks
from service.pipeline.view_quality import ViewQualityConfig, view_scores


def _rect(h: int, w: int, v0: int, v1: int, u0: int, u1: int) -> np.ndarray:
    m = np.zeros((h, w), dtype=bool)
    m[v0:v1, u0:u1] = True
    return m


def test_pixel_boxes_inclusive_and_empty() -> None:
    m = np.stack([_rect(10, 20, 2, 5, 3, 9), np.zeros((10, 20), bool)])
    assert pixel_boxes(m).tolist() == [[3, 2, 8, 4], [0, 0, -1, -1]]


def test_filter_bank_drops_low_confidence_thin_and_small_masks() -> None:
    h, w = 100, 100
    masks = np.stack(
        [
            _rect(h, w, 10, 40, 10, 40),  # good
            _rect(h, w, 10, 40, 50, 80),  # low confidence
            _rect(h, w, 50, 52, 0, 60),  # aspect 30
            _rect(h, w, 60, 62, 60, 62),  # 4 px < 0.0008 * 10000 = 8
            _rect(h, w, 70, 73, 70, 73),  # 9 px, kept
            np.zeros((h, w), bool),  # empty
        ]
    )
    scores = np.array([0.9, 0.1, 0.9, 0.9, 0.9, 0.9], np.float32)
    keep = filter_bank(Masks(masks, scores), FilterConfig())
    assert keep.tolist() == [0, 4]
    assert filter_bank(Masks(masks, scores), FilterConfig(max_aspect=40, min_confidence=0)).tolist() == [
        0,
        1,
        2,
        4,
    ]
    empty = Masks(np.zeros((0, h, w), bool), np.zeros(0, np.float32))
    assert filter_bank(empty, FilterConfig()).shape == (0,)


def test_depth_edges_mark_both_sides_of_a_step_only() -> None:
    depth = np.full((20, 20), 2.0, np.float32)
    depth[:, 10:] = 1.0
    depth[0, 0] = np.nan
    e = depth_edges(depth, 0.02, 0.01)
    assert e[:, 9].all() and e[:, 10].all()
    assert e.sum() == 40
    assert not e[0, 0]  # no depth is no evidence


def test_refine_cuts_a_mask_that_bleeds_across_a_depth_edge() -> None:
    # An object at 1 m (columns 5-14) in front of a wall at 3 m; the mask bleeds 3 columns onto the wall.
    depth = np.full((30, 30), 3.0, np.float32)
    depth[5:25, 5:15] = 1.0
    truth = _rect(30, 30, 5, 25, 5, 15)
    bleed = _rect(30, 30, 5, 25, 5, 18)
    out = refine_masks(bleed[None], depth, RefineConfig())[0]
    np.testing.assert_array_equal(out, truth)
    # Disabled: untouched; a mask entirely inside one region: untouched.
    np.testing.assert_array_equal(refine_masks(bleed[None], depth, RefineConfig(enabled=False))[0], bleed)
    np.testing.assert_array_equal(refine_masks(truth[None], depth, RefineConfig())[0], truth)


def test_refine_keeps_the_dominant_piece() -> None:
    depth = np.full((30, 30), 2.0, np.float32)
    depth[:, 20:] = 4.0
    m = _rect(30, 30, 0, 30, 5, 23)  # 15 columns at 2 m, 3 at 4 m
    out = refine_masks(m[None], depth, RefineConfig())[0]
    assert out[:, 5:20].all() and not out[:, 20:].any()


def _score(mask: np.ndarray, depth: float | np.ndarray = 1.0) -> float:
    d = np.full(mask.shape, depth, np.float32) if np.isscalar(depth) else depth
    return float(view_scores(mask[None], d)[0])


def test_view_score_range_and_ideal_view() -> None:
    h, w = 100, 100
    big_central = _rect(h, w, 30, 70, 30, 70)
    assert _score(big_central) == pytest.approx(1.0, abs=0.02)
    tiny_corner = _rect(h, w, 0, 1, 0, 1)
    s = _score(tiny_corner, 9.0)
    assert 0 < s < 0.05
    assert view_scores(np.zeros((1, h, w), bool), np.ones((h, w), np.float32))[0] == 0


def test_view_score_monotonic_in_each_factor() -> None:
    h, w = 120, 160
    sizes = [_score(_rect(h, w, 60 - k, 60 + k, 80 - k, 80 + k)) for k in (1, 3, 6, 12)]
    assert all(a < b for a, b in itertools.pairwise(sizes))
    centre = [_score(_rect(h, w, 50, 60, 75 + d, 85 + d)) for d in (0, 20, 40, 60)]
    assert all(a > b for a, b in itertools.pairwise(centre))
    m = _rect(h, w, 50, 60, 75, 85)
    depths = [_score(m, z) for z in (0.5, 1.0, 2.0, 4.0, 8.0)]
    assert depths[0] == depths[1]  # no penalty before depth_ref
    assert all(a > b for a, b in itertools.pairwise(depths[1:]))
    inside = _score(_rect(h, w, 10, 30, 10, 30))
    touching = _score(_rect(h, w, 0, 20, 0, 20))
    assert touching < inside
    touching_two = _score(_rect(h, w, 0, 120, 0, 20))
    assert touching_two < _score(_rect(h, w, 1, 119, 1, 21))


def test_view_score_ignores_invalid_depth_and_config_changes_it() -> None:
    m = _rect(50, 50, 10, 40, 10, 40)
    d = np.full((50, 50), 2.0, np.float32)
    d[10:20] = np.nan
    assert _score(m, d) == pytest.approx(_score(m, 2.0))
    cfg = ViewQualityConfig(depth_scale=1.0)
    assert view_scores(m[None], d, cfg)[0] < _score(m, d)
