"""The predicate-model interface: what the mapper hands a model each frame and what it gets back."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Protocol, runtime_checkable

from service.records import LocalGraph, ObjectState, Predicate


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
