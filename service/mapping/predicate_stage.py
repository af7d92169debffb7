"""The mapper's predicate stage, apart from the mapper's state: which object pairs of a frame are evaluated,
and how the model's answer for them changes the live predicates.

Only pairs that touch in this frame's view *and* as accumulated objects (their boxes within the touch padding)
are evaluated; a pair touching in the view but not as objects is a view artefact. A live predicate of an
evaluated pair that the model no longer predicts is retired, and a support predicted this frame retires the
subject's live supports on other objects (``superseded_supports``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from service.mapping.objects import Obj
from service.mapping.predicates.base import superseded_supports
from service.records import Predicate

Key = tuple[str, str, str]
"""A predicate's identity: (subject id, predicate name, object id)."""


def boxes_touch(a: Obj, b: Obj, pad: float) -> bool:
    """Whether two objects' boxes, each grown by ``pad``, overlap."""
    return bool(np.all(a.bmin - pad <= b.bmax + pad) and np.all(b.bmin - pad <= a.bmax + pad))


def candidate_pairs(
    touching: Sequence[Sequence[int]] | np.ndarray,
    final_obj: Sequence[int],
    objs: Mapping[int, Obj],
    pad: float,
) -> set[tuple[int, int]]:
    """The object pairs (smaller sequence number first) to evaluate this frame.

    Args:
        touching: the local graph's pairs of touching segments (segment indices).
        final_obj: per segment, the object it was integrated into.
        objs: the live objects in memory by sequence number.
        pad: the touch padding (metres).
    """
    pairs: set[tuple[int, int]] = set()
    for i, j in np.asarray(touching, dtype=np.int64).reshape(-1, 2).tolist():
        a, b = final_obj[i], final_obj[j]
        if a == b or a not in objs or b not in objs:
            continue
        pairs.add((a, b) if a < b else (b, a))
    return {p for p in pairs if boxes_touch(objs[p[0]], objs[p[1]], pad)}


def settle(
    predictions: Iterable[Predicate],
    wanted: set[frozenset[str]],
    near: set[Key],
    removed: set[Key],
) -> tuple[list[Predicate], set[Key]]:
    """The model's predictions for the evaluated pairs against the live predicates near them.

    Args:
        predictions: what the model predicted (pairs outside ``wanted`` and self-pairs are ignored).
        wanted: the evaluated pairs, as unordered id pairs.
        near: the live predicates of the objects involved (those already being removed excluded).
        removed: predicates already retired this frame (with their objects); extended, not modified.

    Returns:
        The predicates to upsert, in key order, and every predicate to retire.
    """
    predicted: dict[Key, Predicate] = {}
    for p in predictions:
        if frozenset((p.subject, p.object)) in wanted and p.subject != p.object:
            predicted[(p.subject, p.predicate, p.object)] = p
    gone = set(removed)
    for k in near:
        if frozenset((k[0], k[2])) in wanted and k not in predicted:
            gone.add(k)
    gone |= superseded_supports(predicted.values(), near)
    return [predicted[k] for k in sorted(predicted)], gone
