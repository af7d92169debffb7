"""The rules' predictions pinned on a fixed generated scene, so that a change made for speed proves it keeps
every predicate and its score.

The scene is procedural (a seeded generator, no mapper or perception in between, so other changes to the
mapping do not move it): a floor thinned as the mapper caps an object, two walls, a table on legs, a shelf on
its sides, a cabinet, a picture, and small things on the table, the shelf boards, the floor and each other
(stacked, in a tray, pushed together, a few centimetres apart), each mapped as a noisy depth camera inflates
it (a shell with cells pushed out by one and a few dropped). It is predicted in the generator's +z world, in
a world rotated by an axis permutation (a KinectFusion-like +z -> -y) and in a tilted world (cells
re-voxelized along a tilted up). The pins in ``tests/data/predicates_pinned.json`` were written by this
module's ``__main__`` before the rules were made faster; they change only with a change of the rules'
behaviour, and then on purpose.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from service.mapping import synthetic as syn
from service.mapping.predicates.base import PredicateContext
from service.mapping.predicates.rules import RulesPredicateModel
from service.records import ObjectState

V = 0.02
PINS = Path(__file__).resolve().parents[1] / "data" / "predicates_pinned.json"


def _box(lo, hi, shell: bool = True) -> np.ndarray:
    a = np.floor(np.asarray(lo) / V + 1e-9).astype(np.int64)
    b = np.maximum(np.ceil(np.asarray(hi) / V - 1e-9).astype(np.int64) - 1, a)
    g = np.stack(np.meshgrid(*[np.arange(a[i], b[i] + 1) for i in range(3)], indexing="ij"), -1).reshape(
        -1, 3
    )
    return g[np.any((g == a) | (g == b), axis=1)] if shell else g


def _ball(c, r: float) -> np.ndarray:
    g = _box(np.asarray(c) - r, np.asarray(c) + r, shell=False)
    d = np.linalg.norm((g + 0.5) * V - np.asarray(c), axis=1)
    return g[(d <= r) & (d > r - 1.5 * V)]


def _noisy(cells: np.ndarray, rng: np.random.Generator, cap: int = 20000) -> np.ndarray:
    """A noisy camera's map of ``cells``: a third pushed out by one cell, 5 % dropped, capped at ``cap``."""
    push = rng.random(len(cells)) < 0.33
    out = np.concatenate([cells, cells[push] + rng.integers(-1, 2, (int(push.sum()), 3))])
    out = np.unique(out, axis=0)
    out = out[rng.random(len(out)) >= 0.05]
    if len(out) > cap:
        out = out[np.sort(rng.choice(len(out), cap, replace=False))]
    return out


def scene(seed: int = 5) -> list[np.ndarray]:
    """The objects' cells (int64, (N, 3) each) of the generated scene, in the +z world."""
    rng = np.random.default_rng(seed)
    table = [_box([0.0, 0.0, 0.70], [1.0, 0.6, 0.74])]
    table += [_box([x, y, 0.0], [x + 0.04, y + 0.04, 0.70]) for x in (0.0, 0.96) for y in (0.0, 0.56)]
    sx, sy = -1.0, -0.9
    shelf = [
        _box([sx, sy, 0.0], [sx + 0.34, sy + 0.02, 0.8]),
        _box([sx, sy + 0.78, 0.0], [sx + 0.34, sy + 0.8, 0.8]),
        _box([sx, sy, 0.0], [sx + 0.02, sy + 0.8, 0.8]),
        _box([sx, sy, 0.04], [sx + 0.34, sy + 0.8, 0.08]),
        _box([sx, sy, 0.40], [sx + 0.34, sy + 0.8, 0.44]),
        _box([sx, sy, 0.76], [sx + 0.34, sy + 0.8, 0.8]),
    ]
    tray = np.concatenate(
        [_box([0.5, 0.1, 0.74], [0.8, 0.4, 0.76], shell=False)]
        + [
            _box(lo, hi)
            for lo, hi in (([0.5, 0.1, 0.74], [0.52, 0.4, 0.84]), ([0.78, 0.1, 0.74], [0.8, 0.4, 0.84]))
        ]
        + [
            _box(lo, hi)
            for lo, hi in (([0.5, 0.1, 0.74], [0.8, 0.12, 0.84]), ([0.5, 0.38, 0.74], [0.8, 0.4, 0.84]))
        ]
    )
    parts = [
        _box([-1.5, -1.5, -0.04], [1.5, 1.5, 0.0], shell=False),  # floor
        _box([1.5, -1.5, 0.0], [1.54, 1.5, 1.3], shell=False),  # wall
        _box([-1.5, 1.5, 0.0], [1.5, 1.54, 1.3], shell=False),  # wall
        np.concatenate(table),
        np.concatenate(shelf),
        _box([0.4, -1.2, 0.0], [0.9, -0.8, 0.6]),  # cabinet
        _box([1.48, -0.4, 0.7], [1.5, 0.2, 1.1], shell=False),  # picture
        tray,
        _ball([0.65, 0.25, 0.81], 0.05),  # in the tray
        _box([0.1, 0.1, 0.74], [0.2, 0.2, 0.86], shell=False),  # a solid block on the table
        _box([0.14, 0.1, 0.74], [0.26, 0.2, 0.84], shell=False),  # pushed into it
        _box([0.1, 0.36, 0.74], [0.22, 0.46, 0.82]),  # 4 cm from the next one
        _box([0.26, 0.36, 0.74], [0.38, 0.46, 0.8]),
        _box([sx + 0.06, sy + 0.2, 0.08], [sx + 0.26, sy + 0.4, 0.1], shell=False),  # block on a board
        _box([sx + 0.1, sy + 0.24, 0.1], [sx + 0.2, sy + 0.34, 0.18]),  # cube on the block
        _ball([sx + 0.17, sy + 0.6, 0.50], 0.06),  # ball on the middle board
        _box([sx + 0.05, sy + 0.5, 0.80], [sx + 0.3, sy + 0.7, 0.84], shell=False),  # book on top
        _box([0.1, -0.4, 0.0], [0.22, -0.28, 0.1]),  # on the floor
        _box([0.22, -0.4, 0.0], [0.3, -0.3, 0.14]),  # against it
        _ball([0.45, -0.35, 0.06], 0.06),  # 9 cm away
        _box([1.38, 0.5, 0.0], [1.5, 0.62, 0.1]),  # against the wall, on the floor
        _box([-0.3, 0.9, 0.0], [-0.1, 1.0, 0.02], shell=False),  # flat, on the floor
        _box([-0.26, 0.92, 0.02], [-0.18, 0.98, 0.1]),  # standing on the flat one
    ]
    # Small things placed a little off their nominal spot, as a physics settles them.
    for k in range(8, len(parts)):
        parts[k] = parts[k] + np.array([*rng.integers(-1, 2, 2), 0])
    clean = [  # face to face on the table, mapped without noise
        _box([0.4, 0.46, 0.74], [0.5, 0.56, 0.84]),
        _box([0.5, 0.46, 0.74], [0.6, 0.56, 0.82]),
    ]
    return [_noisy(p, rng) for p in parts] + clean


def _states(cells: list[np.ndarray]) -> list[ObjectState]:
    return [syn.cell_object(seq, c, V) for seq, c in enumerate(cells)]


def _tilt(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)], [0.0, math.sin(a), math.cos(a)]])


WORLDS: dict[str, np.ndarray] = {
    "z_up": np.eye(3),
    "kinect_fusion": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "tilted_20deg": _tilt(20.0),
}
"""World rotations (new from old) the scene is predicted in; the up axis is the rotated +z."""


def predict(world: str) -> list[list[object]]:
    """The rules' predicates of the scene in ``world`` as sorted [subject, predicate, object, score] rows.

    Candidate pairs: every pair whose boxes are within 0.3 m (the mapper's candidates are fewer)."""
    R = WORLDS[world]
    cells = scene()
    if world != "z_up":
        cells = [np.unique(np.floor((c + 0.5) @ R.T).astype(np.int64), axis=0) for c in cells]
    objs = _states(cells)
    pad = round(0.3 / V)
    pairs = tuple(
        (a.id, b.id)
        for i, a in enumerate(objs)
        for b in objs[i + 1 :]
        if np.all(a.voxels.min(0) - pad <= b.voxels.max(0))
        and np.all(b.voxels.min(0) - pad <= a.voxels.max(0))
    )
    up = tuple(float(x) for x in R[:, 2])
    ctx = PredicateContext(0, syn.local_graph(0, []), (), pairs, tuple(objs), (), V, up)
    got = RulesPredicateModel().predict(ctx)
    return [[p.subject, p.predicate, p.object, p.score] for p in got]


@pytest.mark.parametrize("world", sorted(WORLDS))
def test_rules_predictions_on_the_generated_scene_are_the_pinned_ones(world: str) -> None:
    pinned = json.loads(PINS.read_text())[world]
    got = predict(world)
    assert [r[:3] for r in got] == [r[:3] for r in pinned]
    assert [r[3] for r in got] == pytest.approx([r[3] for r in pinned], abs=1e-6)


def test_the_pinned_scene_exercises_every_rule() -> None:
    """The pins are worth something only if the scene reaches every branch of the rules."""
    names = {r[1] for r in json.loads(PINS.read_text())["z_up"]}
    assert names >= {"STANDING_ON", "LYING_ON", "INSIDE", "ATTACHED_TO", "TOUCHING", "CLOSE_BY"}


if __name__ == "__main__":  # rewrite the pins (only for a deliberate change of the rules' behaviour)
    worlds = {w: predict(w) for w in sorted(WORLDS)}
    body = ",\n".join(
        f"{json.dumps(w)}: [\n" + ",\n".join(json.dumps(r) for r in rows) + "\n]"
        for w, rows in worlds.items()
    )
    PINS.write_text("{\n" + body + "\n}\n")
