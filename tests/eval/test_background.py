"""The geometric background rule of ``evaluate_map`` on a hand-made room: floor, one wall, a cube, a book."""

from __future__ import annotations

import numpy as np
import pytest

from service.eval import evaluate_map
from service.eval.report import background_objects
from service.sources.sim import GTObject, SceneGroundTruth

VS = 0.02


def _box_surface(lo: list[float], hi: list[float], step: float = 0.005) -> np.ndarray:
    """Dense samples of the six faces of an axis-aligned box."""
    lo_a, hi_a = np.asarray(lo), np.asarray(hi)
    g = [np.arange(a, b + 1e-9, step) for a, b in zip(lo_a, hi_a, strict=True)]
    pts = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
    on = np.isclose(pts, lo_a, atol=1e-9).any(1) | np.isclose(pts, hi_a, atol=1e-9).any(1)
    return pts[on].astype(np.float32)


def _gt(oid: int, cls: str, lo: list[float], hi: list[float], points: np.ndarray, bg: bool) -> GTObject:
    return GTObject(oid, cls, "box", bg, np.asarray(lo), np.asarray(hi), points, frames_visible=10)


CUBE_LO, CUBE_HI = [0.2, 0.2, 0.0], [0.4, 0.4, 0.2]
BOOK_LO, BOOK_HI = [-0.4, -0.4, 0.0], [-0.2, -0.25, 0.03]  # 3 cm thick, lying on the floor


@pytest.fixture(scope="module")
def room() -> SceneGroundTruth:
    rng = np.random.default_rng(0)
    # Floor and wall are sampled sparsely, as the generator's capped samples are: 200 points each.
    floor = _gt(1, "floor", [-1, -1, -0.02], [1, 1, 0], rng.uniform([-1, -1, 0], [1, 1, 0], (200, 3)), True)
    wall = _gt(2, "wall", [1, -1, 0], [1.02, 1, 1], rng.uniform([1, -1, 0], [1, 1, 1], (200, 3)), True)
    cube = _gt(3, "box", CUBE_LO, CUBE_HI, _box_surface(CUBE_LO, CUBE_HI), False)
    book = _gt(4, "book", BOOK_LO, BOOK_HI, _box_surface(BOOK_LO, BOOK_HI), False)
    return SceneGroundTruth(objects=(floor, wall, cube, book), relations=())


def _cells(points: np.ndarray) -> np.ndarray:
    return np.unique(np.floor(points / VS).astype(np.int32), axis=0)


class _Obj:
    def __init__(self, oid: str, cells: np.ndarray) -> None:
        self.id, self.voxels, self.semantic = oid, cells, np.zeros(4, np.float32)


def _map(noise: float) -> list[_Obj]:
    rng = np.random.default_rng(1)
    g = np.arange(-0.99, 0.99, 0.01)
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    floor = np.c_[xy, np.zeros(len(xy))]
    wall = np.c_[np.ones(len(xy)), xy[:, 0], (xy[:, 1] + 1) / 2]
    parts = [floor, wall, _box_surface(CUBE_LO, CUBE_HI), _box_surface(BOOK_LO, BOOK_HI)]
    return [_Obj(f"m{k}", _cells(p + rng.normal(0, noise, p.shape))) for k, p in enumerate(parts)]


@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_floor_and_wall_are_background_objects_are_not(room: SceneGroundTruth, noise: float) -> None:
    objs = _map(noise)
    flags = background_objects([o.voxels for o in objs], room, VS, margin=0.03)
    assert flags.tolist() == [True, True, False, False]


def test_sparse_background_samples_would_not_have_caught_the_floor(room: SceneGroundTruth) -> None:
    # Why the rule is geometric: the map floor shares few of its cells with the sparse floor samples.
    floor_cells = _map(0.0)[0].voxels
    keys = {tuple(c) for c in _cells(room.objects[0].points).tolist()}
    shared = sum(tuple(c) in keys for c in floor_cells.tolist()) / len(floor_cells)
    assert shared < 0.1


def test_background_objects_leave_the_instance_scores(room: SceneGroundTruth) -> None:
    rep = evaluate_map(_map(0.0), [], room, VS)
    d = rep.as_dict()["instances"]
    assert rep.ignored_objects == 2
    assert (d["n_pred"], d["n_gt"], d["tp@0.5"]) == (2, 2, 2)
    assert d["f1@0.5"] == pytest.approx(1.0)


def test_a_far_object_is_not_background(room: SceneGroundTruth) -> None:
    # A box floating 20 cm above the floor: no voxel within the margin of floor or wall.
    lifted = _cells(_box_surface([0.0, 0.0, 0.2], [0.1, 0.1, 0.3]))
    assert background_objects([lifted], room, VS, margin=0.03).tolist() == [False]
