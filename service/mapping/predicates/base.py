"""The predicate-model interface: what the mapper hands a model each frame and what it gets back."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol, runtime_checkable

import numpy as np

from service.records import LocalGraph, ObjectState, Predicate

SUPPORTS: frozenset[str] = frozenset({"STANDING_ON", "LYING_ON", "INSIDE", "SUPPORTED_BY"})
"""The predicates that say what a subject rests on: a subject has one support at a time."""


def superseded_supports(
    predicted: Iterable[Predicate], live: Iterable[tuple[str, str, str]]
) -> set[tuple[str, str, str]]:
    """The live support predicates (keys ``(subject, predicate, object)``) that this frame's supports replace.

    A subject rests on one thing at a time (the rules pick one support per subject within a frame); across
    frames, a support predicted this frame retires the subject's live supports on *other* objects, even where
    that pair is not evaluated this frame. Without it a chair kept a ``STANDING_ON`` to every duplicate of the
    floor it was ever seen on, and those filled the top ranks.
    """
    new: dict[str, set[str]] = {}
    for p in predicted:
        if p.predicate in SUPPORTS:
            new.setdefault(p.subject, set()).add(p.object)
    return {k for k in live if k[1] in SUPPORTS and k[0] in new and k[2] not in new[k[0]]}


@dataclass(frozen=True, eq=False)
class PredicateContext:
    """One frame's input to a predicate model, after association and refinement.

    The local layer is ``local`` (segments and their touching pairs); the global layer is ``objects`` with the
    ``live`` predicates between them; ``segment_objects`` links each local segment to its global object (the
    paper's local->global edges, from the greedy association).
    """

    frame_idx: int
    local: LocalGraph
    segment_objects: tuple[str, ...]
    """Object id (after this frame's merges) of each local segment."""
    pairs: tuple[tuple[str, str], ...]
    """Unordered object pairs to (re)evaluate this frame; a model returns predicates for these pairs only."""
    objects: tuple[ObjectState, ...]
    """Alive objects of every pair, plus their global neighbours through live predicates."""
    live: tuple[Predicate, ...]
    """Live predicates among ``objects`` before this frame (the global layer's labelled edges)."""
    voxel_size: float
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """The map's up axis (against gravity) in the world frame; the rules measure heights along it."""
    keys: Mapping[str, np.ndarray] = field(default_factory=dict)
    """Optional, by object id: the sorted packed keys of the object's ``voxels`` (``geometry.pack``), where the
    caller holds them (the mapper does), so that a model need not pack the cells again."""

    @cached_property
    def _by_id(self) -> dict[str, ObjectState]:
        return {o.id: o for o in self.objects}

    def object(self, object_id: str) -> ObjectState:
        """The state of one object of the context."""
        return self._by_id[object_id]


@runtime_checkable
class PredicateModel(Protocol):
    """Predicts typed relations between touching objects (geometric rules, the heterogeneous GNN)."""

    source: str
    """Written into ``Predicate.source``: ``rules`` or ``gnn``."""

    def predict(self, ctx: PredicateContext) -> tuple[Predicate, ...]:
        """Predicates for the pairs of ``ctx`` (either direction), sorted deterministically."""
        ...
