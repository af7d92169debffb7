"""The geometric predicate rules on hand-made voxel scenes at 2 cm: supports through a thin object, sparse
undersides, containers, contact between objects in a noisy map, calibrated scores."""

from __future__ import annotations

import numpy as np

from service.mapping import synthetic as syn
from service.mapping.predicates.base import PredicateContext
from service.mapping.predicates.rules import RulesPredicateModel
from service.records import ObjectState, Predicate

V = 0.02


def _box(lo, hi, shell: bool = True) -> np.ndarray:
    """Cells of the box [lo, hi) (its surface only when ``shell``: what a depth camera maps)."""
    a = np.floor(np.asarray(lo) / V + 1e-9).astype(int)
    b = np.ceil(np.asarray(hi) / V - 1e-9).astype(int) - 1
    g = np.stack(np.meshgrid(*[np.arange(a[i], b[i] + 1) for i in range(3)], indexing="ij"), -1).reshape(
        -1, 3
    )
    return g[np.any((g == a) | (g == b), axis=1)] if shell else g


def _state(seq: int, cells: np.ndarray) -> ObjectState:
    return syn.cell_object(seq, np.unique(np.asarray(cells, np.int64), axis=0), V)


def _predict(parts: list[np.ndarray]) -> dict[tuple[str, str], Predicate]:
    """Predicates of every pair of ``parts`` (objects ``m:O0``, ``m:O1``, ...), by unordered pair."""
    objs = [_state(i, c) for i, c in enumerate(parts)]
    pairs = tuple((a.id, b.id) for i, a in enumerate(objs) for b in objs[i + 1 :])
    ctx = PredicateContext(0, syn.local_graph(0, []), (), pairs, tuple(objs), (), V)
    got = RulesPredicateModel().predict(ctx)
    assert all(0.0 < p.score < 1.0 for p in got)
    out = {tuple(sorted((p.subject, p.object))): p for p in got}
    assert len(out) == len(got)  # one predicate per pair
    return out


def _rel(got: dict[tuple[str, str], Predicate], a: int, b: int) -> tuple[str, str, str] | None:
    p = got.get(tuple(sorted((f"m:O{a}", f"m:O{b}"))))
    return None if p is None else (p.subject, p.predicate, p.object)


FLOOR = _box([-1.0, -1.0, -0.02], [1.6, 1.6, 0.0])


def _shelf() -> np.ndarray:
    """Two sides and a back standing on the floor, a bottom board raised 4 cm above it and a top board."""
    parts = [
        _box([0.0, 0.0, 0.0], [0.34, 0.02, 0.8]),
        _box([0.0, 0.78, 0.0], [0.34, 0.8, 0.8]),
        _box([0.0, 0.0, 0.0], [0.02, 0.8, 0.8]),
        _box([0.0, 0.0, 0.04], [0.34, 0.8, 0.08]),
        _box([0.0, 0.0, 0.76], [0.34, 0.8, 0.8]),
    ]
    return np.concatenate(parts)


def test_a_cube_on_a_block_on_a_shelf_stands_on_the_block_and_is_close_by_the_shelf() -> None:
    """The block is 2 cm thick (one cell): the cube's bottom is one cell from the board too, yet it rests on
    the block, the one it rests on most; the shelf it does not touch is close by."""
    block = _box([0.08, 0.3, 0.08], [0.28, 0.5, 0.1], shell=False)
    cube = _box([0.12, 0.34, 0.1], [0.2, 0.42, 0.18])
    got = _predict([FLOOR, _shelf(), block, cube])
    assert _rel(got, 2, 1) == ("m:O2", "LYING_ON", "m:O1")
    assert _rel(got, 3, 2) == ("m:O3", "STANDING_ON", "m:O2")
    assert _rel(got, 1, 3) == ("m:O1", "CLOSE_BY", "m:O3")


def test_a_shelf_on_its_sides_stands_on_the_floor() -> None:
    """Only the sides and the back reach the floor (a small share of the bottom band's columns)."""
    got = _predict([FLOOR, _shelf()])
    assert _rel(got, 1, 0) == ("m:O1", "STANDING_ON", "m:O0")


def test_the_floor_is_never_a_container() -> None:
    """A ball on a (noisy, thick) floor stands on it: a floor is flat and low but holds nothing inside."""
    thick_floor = _box([-1.0, -1.0, -0.06], [1.6, 1.6, 0.0], shell=False)
    c = np.array([0.5, 0.5, 0.06])
    g = _box(c - 0.06, c + 0.06, shell=False)
    d = np.linalg.norm((g + 0.5) * V - c, axis=1)
    ball = g[(d <= 0.06) & (d > 0.06 - 1.5 * V)]
    got = _predict([thick_floor, ball])
    assert _rel(got, 1, 0) == ("m:O1", "STANDING_ON", "m:O0")


def test_objects_pushed_together_touch_and_objects_that_merely_meet_are_close_by() -> None:
    """In a noisy map two inflated objects a few centimetres apart meet: they touch only when they
    interpenetrate as much as objects pushed together do (``touch_share`` of the smaller one's cells)."""
    table = _box([0.0, 0.0, 0.70], [1.2, 0.8, 0.74])
    a = _box([0.10, 0.10, 0.74], [0.30, 0.30, 0.90])
    pushed = _box([0.26, 0.10, 0.74], [0.46, 0.30, 0.90])  # 4 cm into a: solid overlap
    b = _box([0.10, 0.50, 0.74], [0.30, 0.70, 0.90])
    meeting = _box([0.30, 0.50, 0.74], [0.50, 0.70, 0.90])  # face to face, one shared column of cells
    far = _box([0.80, 0.10, 0.74], [0.95, 0.25, 0.90])  # 10 cm from nothing, 50 cm from a
    got = _predict([table, a, pushed, b, meeting, far])
    assert _rel(got, 1, 2) == ("m:O1", "TOUCHING", "m:O2")
    assert _rel(got, 3, 4) == ("m:O3", "TOUCHING", "m:O4")  # a clean contact (no shared cell) touches
    for k in (1, 2, 3, 4, 5):
        assert _rel(got, k, 0) == (f"m:O{k}", "STANDING_ON", "m:O0")
    assert _rel(got, 2, 5) is None  # 34 cm apart: not close by


def test_objects_pushed_into_each_other_touch_though_one_rests_on_the_other_a_little() -> None:
    """Pushed 4 cm into each other, a few columns of one block's bottom lie over the other's cells (which a
    noisy map has one cell into the table): that neighbour is not what the block's support (the table) rests
    on, so the pair is a contact without support and touches (the generator's label); the table stays each
    block's support."""
    table = _box([0.0, 0.0, 0.70], [1.2, 0.8, 0.74])
    a = _box([0.10, 0.10, 0.72], [0.20, 0.20, 0.86], shell=False)
    b = _box([0.16, 0.10, 0.74], [0.28, 0.20, 0.84], shell=False)  # 4 cm into a: rests on a there
    got = _predict([table, a, b])
    assert _rel(got, 1, 2) == ("m:O1", "TOUCHING", "m:O2")
    assert _rel(got, 1, 0) == ("m:O1", "STANDING_ON", "m:O0")


def test_furniture_against_furniture_is_close_by_not_touching() -> None:
    """Furniture is placed apart; a cabinet against a table in the map is close by it (the generator never
    makes two pieces of furniture touch), and each stands on the floor."""
    table = np.concatenate(
        [_box([0.0, 0.0, 0.70], [1.0, 0.6, 0.74])]
        + [_box([x, y, 0.0], [x + 0.04, y + 0.04, 0.70]) for x in (0.0, 0.96) for y in (0.0, 0.56)]
    )
    cabinet = _box([1.0, 0.0, 0.0], [1.4, 0.5, 0.6])
    got = _predict([FLOOR, table, cabinet])
    assert _rel(got, 1, 2) == ("m:O1", "CLOSE_BY", "m:O2")
    assert _rel(got, 1, 0) == ("m:O1", "STANDING_ON", "m:O0")
    assert _rel(got, 2, 0) == ("m:O2", "STANDING_ON", "m:O0")


def test_scores_rank_the_reliable_relations_first() -> None:
    """Scores read as confidence: furniture on the floor above an object on a table, both above a gap that
    is near the close-by limit; none is 1.0, so ties do not decide the ranking."""
    table = np.concatenate(
        [_box([0.0, 0.0, 0.70], [1.0, 0.6, 0.74])]
        + [_box([x, y, 0.0], [x + 0.04, y + 0.04, 0.70]) for x in (0.0, 0.96) for y in (0.0, 0.56)]
    )
    mug = _box([0.1, 0.1, 0.74], [0.2, 0.2, 0.86])
    cup = _box([0.38, 0.1, 0.74], [0.48, 0.2, 0.86])  # an 18 cm gap to the mug
    got = _predict([FLOOR, table, mug, cup])
    on_floor, on_table = got[("m:O0", "m:O1")], got[("m:O1", "m:O2")]
    near = got[("m:O2", "m:O3")]
    assert near.predicate == "CLOSE_BY"
    assert on_floor.score > on_table.score > near.score


def test_a_new_support_retires_the_subjects_other_supports_and_nothing_else() -> None:
    """One support at a time: a chair seen on a second copy of the floor stands on that one only; its other
    relations, and supports of other subjects, stay."""
    from service.mapping.predicates.base import superseded_supports
    from service.records import Predicate

    live = {
        ("chair", "STANDING_ON", "floor-1"),
        ("chair", "LYING_ON", "rug"),
        ("chair", "CLOSE_BY", "table"),
        ("mug", "STANDING_ON", "table"),
        ("floor-2", "CLOSE_BY", "chair"),
    }
    predicted = [Predicate("chair", "STANDING_ON", "floor-2", 0.9), Predicate("cup", "CLOSE_BY", "mug", 0.5)]
    assert superseded_supports(predicted, live) == {
        ("chair", "STANDING_ON", "floor-1"),
        ("chair", "LYING_ON", "rug"),
    }
    again = [Predicate("chair", "STANDING_ON", "floor-1", 0.9)]
    assert superseded_supports(again, live) == {("chair", "LYING_ON", "rug")}
    assert superseded_supports([Predicate("chair", "CLOSE_BY", "floor-2", 0.4)], live) == set()
