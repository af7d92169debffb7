"""``GET /schema``: the graph model for people and LLM agents.

The model is data, ``cypher/model.toml`` (labels, properties with type, unit and meaning, relationships, the
as-of pattern, notes); ``cypher/README.md`` says the same in prose and ``cypher/examples/*.cypher`` are the
example queries (description from their leading comments; a ``// embed NAME: TEXT`` line gives a text to
send as ``embed``). The compact form (the default) keeps what an agent needs to write queries, within
``COMPACT_MAX_CHARS``; the full form adds the internal properties, the types seen in the live database, the
indexes, the guard's allowed procedures, every example and the model document.
"""

from __future__ import annotations

import re
import tomllib
from functools import cache
from importlib.resources import files
from typing import Any

from service.api import models
from service.config import Settings
from service.records import PREDICATES
from service.store.cypher_guard import ALLOWED_FUNCTION_NAMESPACES, ALLOWED_PROCEDURES, MAX_QUERY_CHARS

COMPACT_MAX_CHARS = 6000
"""Bound of the compact form's JSON (a model's context holds it beside its task)."""


@cache
def model_document() -> str:
    return files("cypher").joinpath("README.md").read_text(encoding="utf-8")


@cache
def model() -> dict[str, Any]:
    """``cypher/model.toml`` parsed."""
    return tomllib.loads(files("cypher").joinpath("model.toml").read_text(encoding="utf-8"))


@cache
def examples() -> tuple[models.SchemaExample, ...]:
    """The example queries in ``cypher/examples``: description, query, parameter names, texts to embed."""
    out = []
    folder = files("cypher").joinpath("examples")
    for entry in sorted(folder.iterdir(), key=lambda p: p.name):
        if not entry.name.endswith(".cypher"):
            continue
        lines = entry.read_text(encoding="utf-8").splitlines()
        comments = [ln.lstrip("/ ").strip() for ln in lines if ln.lstrip().startswith("//")]
        embed = dict(
            (m.group(1), m.group(2).strip()) for c in comments if (m := re.match(r"embed (\w+):(.*)", c))
        )
        desc = " ".join(c for c in comments if not re.match(r"embed \w+:", c))
        query = "\n".join(ln for ln in lines if not ln.lstrip().startswith("//")).strip()
        names = [p for p in dict.fromkeys(re.findall(r"\$(\w+)", query)) if p not in embed]
        out.append(
            models.SchemaExample(
                name=entry.name.removesuffix(".cypher"),
                description=desc,
                query=query,
                params={p: None for p in names},
                embed=embed,
            )
        )
    return tuple(out)


def schema_limits(settings: Settings) -> models.SchemaLimits:
    """The Cypher bounds an agent works within, from the settings and the guard."""
    api = settings.api
    return models.SchemaLimits(
        cypher_timeout_s=api.cypher_timeout_s,
        cypher_row_limit=api.cypher_row_limit,
        cypher_max_bytes=api.cypher_max_bytes,
        max_query_chars=MAX_QUERY_CHARS,
        max_embed_texts=models.MAX_EMBED_TEXTS,
    )


def _prop_line(name: str, p: dict[str, Any]) -> str:
    unit = f" {p['unit']}" if p.get("unit") else ""
    return f"{name} {p['type']}{unit}: {p['meaning']}"


def compact_schema(limits: models.SchemaLimits) -> models.SchemaCompact:
    """What an agent needs to write queries: public labels and properties, relationships, as-of, 5 examples."""
    m = model()
    labels = [
        models.CompactLabel(
            label=name,
            key=spec["key"],
            meaning=spec["meaning"],
            properties=[_prop_line(n, p) for n, p in spec["properties"].items() if not p.get("internal")],
        )
        for name, spec in m["labels"].items()
        if not spec.get("internal")
    ]
    rels = [f"{r['pattern']}: {r['meaning']}" for r in m["relationships"].values()]
    pred = m["predicates"]
    props = "; ".join(_prop_line(n, p) for n, p in pred["properties"].items())
    rels.append(f"{pred['pattern']}: {pred['meaning']}; properties {props}")
    by_name = {e.name: e for e in examples()}
    chosen = [by_name[n] for n in m["compact_examples"]]
    return models.SchemaCompact(
        notes=m["notes"], labels=labels, relationships=rels, as_of=m["as_of"], examples=chosen, limits=limits
    )


def full_schema(live: dict[str, Any] | None, limits: models.SchemaLimits) -> models.SchemaPublic:
    """Every documented label, relationship and property with the types seen live, indexes, all examples."""
    m = model()
    node_types: dict[str, dict[str, list[str]]] = {}
    rel_types: dict[str, dict[str, list[str]]] = {}
    indexes: list[str] = []
    if live:
        for r in live["node_properties"]:
            for label in r["labels"] or []:
                if r["property"]:
                    node_types.setdefault(label, {})[r["property"]] = _types(r["types"])
        for r in live["rel_properties"]:
            t = str(r["rel_type"]).strip(":`")
            if r["property"]:
                rel_types.setdefault(t, {})[r["property"]] = _types(r["types"])
        indexes = [_index_line(r) for r in live["indexes"]]
    labels = []
    for name, spec in m["labels"].items():
        labels.append(
            models.SchemaLabel(
                label=name,
                key=spec["key"],
                meaning=spec["meaning"],
                properties=_props(spec["properties"], node_types.get(name, {})),
            )
        )
    rels = [
        models.SchemaRelType(
            type=t,
            pattern=r["pattern"],
            meaning=r["meaning"],
            properties=_props(r.get("properties", {}), rel_types.get(t, {})),
        )
        for t, r in m["relationships"].items()
    ]
    pred = m["predicates"]
    for t in PREDICATES:
        rels.append(
            models.SchemaRelType(
                type=t,
                pattern=f"(subject:Object)-[:{t}]->(object:Object)",
                meaning=pred["meaning"],
                properties=_props(pred["properties"], rel_types.get(t, {})),
            )
        )
    return models.SchemaPublic(
        notes=m["notes"],
        as_of=m["as_of"],
        model=model_document(),
        labels=labels,
        relationship_types=rels,
        indexes=indexes,
        allowed_procedures=sorted(ALLOWED_PROCEDURES),
        allowed_function_namespaces=list(ALLOWED_FUNCTION_NAMESPACES),
        examples=list(examples()),
        limits=limits,
    )


def _props(documented: dict[str, Any], live: dict[str, list[str]]) -> list[models.SchemaProperty]:
    out = [
        models.SchemaProperty(
            name=n,
            type=p["type"],
            unit=p.get("unit"),
            meaning=p["meaning"],
            internal=bool(p.get("internal")),
            live_types=live.get(n, []),
        )
        for n, p in documented.items()
    ]
    # A property in the database that the model does not declare is listed as such (tests keep this empty).
    out += [
        models.SchemaProperty(name=n, type=" | ".join(t), meaning="undocumented", live_types=t)
        for n, t in sorted(live.items())
        if n not in documented
    ]
    return out


def _types(types: list[str] | None) -> list[str]:
    return sorted({str(t).replace(" NOT NULL", "") for t in types or []})


def _index_line(r: dict[str, Any]) -> str:
    """``name (TYPE on :Label(prop, ...))``; a token lookup index (no labels, no properties) reads ``LOOKUP on
    node labels`` or ``LOOKUP on relationship types``."""
    if r["type"] == "LOOKUP":
        return f"{r['name']} (LOOKUP on {'node labels' if r['entity'] == 'NODE' else 'relationship types'})"
    on = "|".join(r["labels"] or [])
    return f"{r['name']} ({r['type']} on :{on}({', '.join(r['properties'] or [])}))"
