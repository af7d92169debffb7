"""The commit statements' plans find every node through a uniqueness index and never scan.

A plan chosen from statistics once looked objects up through the ``Object(map_id)`` range index (every object
of the map, per row) and found relationships by scanning every relationship of the database; the statements
are written so that no such plan exists. EXPLAIN shows the plan the server would run now.
"""

from __future__ import annotations

from typing import Any

import pytest

import cypher
from service.bench.synthetic_map import SyntheticMap
from service.store.commit import begin_params, layers_params, plan_commit, relations_params

_LEAVES_OK = {"NodeUniqueIndexSeek", "NodeUniqueIndexSeek(Locking)", "Argument", "Unwind"}


def _operators(plan: Any) -> list[tuple[str, bool]]:
    """(operator, is_leaf) for every operator of a plan tree, without the ``@database`` suffix."""
    name = plan["operatorType"].split("@")[0]
    children = plan.get("children", [])
    out = [(name, not children)]
    for c in children:
        out += _operators(c)
    return out


def _explain(driver: Any, name: str, **params: Any) -> list[tuple[str, bool]]:
    text = cypher.load(name)
    assert text.startswith("CYPHER replan=skip\n"), f"{name} must keep its plan (replan=skip)"
    with driver.session() as s:
        summary = s.run("EXPLAIN " + text, **params).consume()
    return _operators(summary.plan)


@pytest.mark.parametrize("name", ["store/commit_begin", "store/commit_layers", "store/commit_relations"])
def test_commit_statements_seek_by_unique_keys_only(store, spec, driver, name) -> None:
    gen = SyntheticMap(spec, seed=3, segments_per_frame=6, new_per_frame=3, voxels_per_object=50)
    store.commit_frame(spec.map_id, gen.next_delta())
    delta = gen.next_delta(merge=True)
    assert delta.merges and delta.predicates
    plan = plan_commit(spec.map_id, spec, delta)
    idx = plan.frame_idx
    layers = layers_params(plan, idx - 1)
    relations = relations_params(plan, plan.delta_hash.result())
    relations["predicates_removed"] = [
        {"subject": delta.created[0], "predicate": "CLOSE_BY", "object": delta.created[1]}
    ]
    params = {
        "store/commit_begin": begin_params(plan),
        "store/commit_layers": layers,
        "store/commit_relations": relations,
    }[name]
    ops = _explain(driver, name, commit=params)
    assert not [op for op, _ in ops if "Scan" in op], ops
    assert not [op for op, _ in ops if op.startswith("NodeIndexSeek")], ops
    assert {op for op, leaf in ops if leaf} <= _LEAVES_OK, sorted({op for op, leaf in ops if leaf})
