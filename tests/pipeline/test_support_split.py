"""``split_supports`` on a hand-made top-down view: a floor, a box standing on it, a pillar, a wall."""

from __future__ import annotations

import numpy as np
import pytest

from service.pipeline.support_split import SupportSplitConfig, split_supports

H, W = 120, 160
K = np.array([[100.0, 0, W / 2], [0, 100.0, H / 2], [0, 0, 1]])
# A camera 2 m above the floor looking straight down (OpenCV axes: x right, y down, z forward = world -z).
T = np.eye(4)
T[:3, :3] = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
T[2, 3] = 2.0


def scene(top: float, box: tuple[slice, slice] = (slice(50, 70), slice(70, 90))) -> np.ndarray:
    """Depth of the floor with a box whose top is ``top`` metres high over the pixels ``box``."""
    depth = np.full((H, W), 2.0)
    depth[box] = 2.0 - top
    return depth


def test_a_box_inside_the_floor_mask_gets_a_mask_of_its_own() -> None:
    floor = np.ones((1, H, W), bool)
    masks, parent = split_supports(floor, scene(0.1), K, T, SupportSplitConfig())
    assert masks.shape == (2, H, W) and parent.tolist() == [0, 0]
    box = np.zeros((H, W), bool)
    box[50:70, 70:90] = True
    assert (masks[1] == box).all()
    assert (masks[0] == ~box).all()


@pytest.mark.parametrize(
    ("top", "box", "why"),
    [
        (0.01, (slice(50, 70), slice(70, 90)), "1 cm is within the support's height band"),
        (0.8, (slice(50, 70), slice(70, 90)), "taller than max_height: structure, not an object"),
        (0.1, (slice(0, 20), slice(70, 90)), "cut by the image border"),
    ],
)
def test_what_is_not_split(top: float, box: tuple[slice, slice], why: str) -> None:
    floor = np.ones((1, H, W), bool)
    masks, parent = split_supports(floor, scene(top, box), K, T, SupportSplitConfig())
    assert masks.shape[0] == 1 and parent.tolist() == [0], why


def test_a_raised_part_that_meets_another_mask_stays() -> None:
    depth = scene(0.1)
    support = np.ones((H, W), bool)
    other = np.zeros((H, W), bool)
    other[45:75, 90:100] = True  # a neighbouring segment along one side of the box
    support &= ~other
    masks, parent = split_supports(np.stack([support, other]), depth, K, T, SupportSplitConfig(surround=0.9))
    assert masks.shape[0] == 2 and parent.tolist() == [0, 1]


def test_a_wall_has_no_horizontal_support_and_disabled_changes_nothing() -> None:
    # A camera looking at a vertical wall 2 m ahead: heights spread evenly, no 1 cm bin holds 30 %.
    Tw = np.eye(4)
    Tw[:3, :3] = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # camera y down = world -z
    Tw[2, 3] = 1.0
    wall = np.ones((1, H, W), bool)
    depth = np.full((H, W), 2.0)
    depth[50:70, 70:90] = 1.9
    masks, _ = split_supports(wall, depth, K, Tw, SupportSplitConfig())
    assert masks.shape[0] == 1
    off, parent = split_supports(
        np.ones((1, H, W), bool), scene(0.1), K, T, SupportSplitConfig(enabled=False)
    )
    assert off.shape[0] == 1 and parent.tolist() == [0]
