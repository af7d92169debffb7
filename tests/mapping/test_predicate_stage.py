"""The mapper's predicate stage on hand-made pairs: which pairs are evaluated and what the answer retires."""

from __future__ import annotations

import numpy as np

from service.mapping.objects import Obj
from service.mapping.predicate_stage import candidate_pairs, settle
from service.records import Predicate


def _box(seq: int, lo: tuple[float, float, float], hi: tuple[float, float, float]) -> Obj:
    o = Obj(seq, f"m:{seq}")
    o.bmin, o.bmax = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    return o


def test_candidate_pairs_keep_view_pairs_whose_objects_touch_as_boxes() -> None:
    objs = {
        1: _box(1, (0, 0, 0), (1, 1, 1)),
        2: _box(2, (1.04, 0, 0), (2, 1, 1)),  # 4 cm gap: within 2 x 2.5 cm padding
        3: _box(3, (1.2, 0, 0), (2, 1, 1)),  # 20 cm away: a view artefact
    }
    # Segments 0..4 map to objects 2, 1, 1, 3, 9 (9 is not in memory).
    final_obj = [2, 1, 1, 3, 9]
    touching = [(0, 1), (1, 2), (1, 3), (0, 4)]
    assert candidate_pairs(touching, final_obj, objs, 0.025) == {(1, 2)}
    assert candidate_pairs(touching, final_obj, objs, 0.1) == {(1, 2), (1, 3)}
    assert candidate_pairs(np.zeros((0, 2), dtype=np.int64), final_obj, objs, 0.1) == set()


def test_settle_retires_what_the_pair_no_longer_carries_and_superseded_supports() -> None:
    wanted = {frozenset(("a", "b"))}
    near = {("a", "CLOSE_BY", "b"), ("a", "STANDING_ON", "c"), ("c", "CLOSE_BY", "d")}
    already = {("x", "TOUCHING", "y")}
    predictions = [
        Predicate("a", "STANDING_ON", "b", 0.9),
        Predicate("a", "CLOSE_BY", "c", 0.5),  # not an evaluated pair: ignored
        Predicate("b", "TOUCHING", "b", 0.5),  # a self-pair: ignored
    ]
    upserts, gone = settle(predictions, wanted, near, already)
    assert [(p.subject, p.predicate, p.object) for p in upserts] == [("a", "STANDING_ON", "b")]
    # CLOSE_BY a-b is evaluated and not predicted again; the support on c is replaced by the one on b.
    assert gone == {("x", "TOUCHING", "y"), ("a", "CLOSE_BY", "b"), ("a", "STANDING_ON", "c")}
    assert already == {("x", "TOUCHING", "y")}
