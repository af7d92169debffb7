"""Stage 2's cannot-link constraint: two objects observed as separate segments of one frame are two things.

Stage 1 gives each object at most one segment per frame, so two objects both observed in a frame were two
segments of it: the segmenter kept them apart (constrained clustering's cannot-link, as in ConceptGraphs-style
mapping). Stage 2 never merges them, neither directly nor through a chain of merge edges (``merge_groups``
refuses to join two groups that hold such a pair). Where overlap and feature cosine cannot tell a small object
from its support (noise thickens a table top until a lego brick's cells lie in it), this can.

What an object was observed in is kept as **runs** of integrated frames: ``(first, last)`` means "observed in
every frame the mapper integrated from ``first`` to ``last``". A support seen in every frame is one run however
long the map, a toy seen now and then a few. Two objects were observed in a common frame exactly when two of
their runs intersect (the later start of two intersecting runs is a frame both were observed in). Each object
keeps its most recent ``keep`` runs (``Stage2Config.cannot_link_runs``); a merge keeps the union. The runs are
part of the object's stored state (``ObjectState.observed``), so a resumed map and evicted objects read back
decide as the map held in memory; a stored object without them (a map written before) constrains nothing
until it is observed again.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from service.mapping.config import Stage2Config

Runs = tuple[tuple[int, int], ...]
"""Disjoint runs of frames ``(first, last)``, oldest first."""


def observe(runs: Runs | None, frame: int, previous: int | None, keep: int) -> Runs:
    """``runs`` after an observation in ``frame``; ``previous``: the frame the mapper integrated before it.

    A run that ended in the previous integrated frame goes on; otherwise a new one starts. At most the
    ``keep`` most recent runs stay.
    """
    runs = runs or ()
    if runs and runs[-1][1] == frame:
        return runs
    if runs and previous is not None and runs[-1][1] == previous:
        out = (*runs[:-1], (runs[-1][0], frame))
    else:
        out = (*runs, (frame, frame))
    return out[-keep:]


def union(a: Runs | None, b: Runs | None, keep: int | None = None) -> Runs:
    """The runs of a merged object: both sets, overlapping or adjacent runs joined (no frame lies between
    ``last`` and ``last + 1``), the ``keep`` most recent (all with None)."""
    out: list[tuple[int, int]] = []
    for first, last in sorted((a or ()) + (b or ())):
        if out and first <= out[-1][1] + 1:
            out[-1] = (out[-1][0], max(out[-1][1], last))
        else:
            out.append((first, last))
    return tuple(out if keep is None else out[-keep:])


def meet(a: Runs | None, b: Runs | None) -> bool:
    """Whether two objects with these runs were observed in a common frame (two runs intersect)."""
    if not a or not b:
        return False
    i = j = 0
    while i < len(a) and j < len(b):
        if a[i][0] <= b[j][1] and b[j][0] <= a[i][1]:
            return True
        if a[i][1] < b[j][1]:
            i += 1
        else:
            j += 1
    return False


def seen(o: Any, c: Stage2Config, frame: int, previous: int | None) -> None:
    """An object's observation in ``frame`` added to its kept runs (``o.observed``), when the map keeps them
    (``cannot_link``)."""
    if c.cannot_link:
        o.observed = observe(o.observed, frame, previous, c.cannot_link_runs)


def runs_of(c: Stage2Config, objs: Mapping[int, Any]) -> Callable[[int], Runs | None] | None:
    """Per object of ``objs``, the runs stage 2's ``merge_groups`` keeps apart (None: no constraint)."""
    return (lambda s: objs[s].observed) if c.cannot_link else None
