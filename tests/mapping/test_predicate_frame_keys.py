"""The frame's key space (``service.mapping.predicates.frame``): box runs and lookups across objects as each
object's own sorted keys give them, and the same predicates when the objects do not fit one key space."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.mapping import synthetic as syn
from service.mapping.config import RulesPredicateConfig
from service.mapping.predicates import frame
from service.mapping.predicates.cells import Shape, has, in_box
from tests.mapping.test_predicate_rules_pinned import PINS, predict


def _shapes(seed: int = 3, n: int = 5) -> list[Shape]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        lo = rng.integers(-40, 40, 3)
        cells = np.unique(lo + rng.integers(0, 12, (300, 3)), axis=0)
        out.append(Shape(syn.cell_object(k, cells, 0.02), 0.02, None, RulesPredicateConfig()))
    return out


def test_a_box_of_any_object_selects_what_its_own_keys_give() -> None:
    shapes = _shapes()
    fk = frame.FrameKeys(shapes, pad=2)
    rng = np.random.default_rng(0)
    src = rng.integers(0, len(shapes), 40)
    # Boxes about the objects, cutting them along some axes, spanning them along others, some empty.
    lo = np.array([shapes[i].cmin for i in src]) + rng.integers(-4, 8, (40, 3))
    hi = lo + rng.integers(-2, 14, (40, 3))
    seg, e = fk.select(fk.keys, src, lo, hi)
    hits = 0
    for p in range(40):
        s = shapes[int(src[p])]
        want = in_box(s.keys, tuple(lo[p].tolist()), tuple(hi[p].tolist()), s.cbox)
        got = e[seg == p] - fk.base[src[p]] + fk.kmin
        assert got.tolist() == want.tolist()
        hits += len(want)
    assert hits > 500  # the boxes hit cells (750 of them)


def test_a_cell_moved_into_another_object_is_found_only_where_that_object_has_it() -> None:
    shapes = _shapes()
    fk = frame.FrameKeys(shapes, pad=2)
    for s in shapes:
        for j, o in enumerate(shapes):
            for delta in (0, 1, -1, 1 << 21, -(1 << 42) * 2):  # z, y and x offsets within the pad
                q = s.keys + delta
                moved = s.keys - fk.kmin + fk.base[j] + delta  # s's cells, shifted into o's region
                assert has(fk.keys, moved).tolist() == has(o.keys, q).tolist()


def test_objects_that_do_not_fit_one_key_space_give_the_pinned_predicates(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(frame, "_LIMIT", 1)  # no frame fits: one key space per pair
    pinned = json.loads(PINS.read_text())["z_up"]
    got = predict("z_up")
    assert [r[:3] for r in got] == [r[:3] for r in pinned]
    assert [r[3] for r in got] == pytest.approx([r[3] for r in pinned], abs=1e-6)
