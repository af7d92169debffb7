"""Predicate models for touching object pairs: geometric rules (default) and the paper's heterogeneous GNN."""

from __future__ import annotations

from service.mapping.config import GnnPredicateConfig, PredicateConfig, RulesPredicateConfig
from service.mapping.predicates.base import PredicateContext, PredicateModel

__all__ = ["PredicateContext", "PredicateModel", "build_predicate_model"]


def build_predicate_model(config: PredicateConfig) -> PredicateModel:
    """The model a config selects; the GNN (and torch) is imported only when chosen.

    Raises:
        ModelUnavailable: the GNN checkpoint or the GloVe vectors cannot be loaded.
    """
    if isinstance(config, RulesPredicateConfig):
        from service.mapping.predicates.rules import RulesPredicateModel

        return RulesPredicateModel(config)
    if isinstance(config, GnnPredicateConfig):
        from service.mapping.predicates.gnn import GnnPredicateModel

        return GnnPredicateModel.from_config(config)
    raise TypeError(f"unknown predicate config {type(config).__name__}")
