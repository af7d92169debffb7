"""``GET /schema``: the graph model for people and LLM agents, from ``cypher/README.md`` and live introspection."""

from __future__ import annotations

import re
from functools import cache
from importlib.resources import files
from typing import Any

from service.api import models
from service.records import PREDICATES
from service.store.cypher_guard import ALLOWED_FUNCTION_NAMESPACES, ALLOWED_PROCEDURES

_PREDICATE_PROPS = {
    "score": "confidence in 0..1",
    "source": "what produced it: rules (geometric rules) or gnn (the predicate network)",
    "first_frame": "frame index in which it was first predicted",
    "last_frame": "last frame index in which it was predicted",
    "retired_frame": "frame index from which it is no longer predicted; absent while live",
}


def _types(types: list[str] | None) -> list[str]:
    return sorted({str(t).replace(" NOT NULL", "") for t in types or []})


@cache
def model_document() -> str:
    return files("cypher").joinpath("README.md").read_text(encoding="utf-8")


def _split_top(text: str) -> list[str]:
    parts: list[str] = []
    cur: list[str] = []
    depth = 0
    for ch in text:
        if ch == "(":
            depth += 1
        elif ch == ")":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts if p.strip()]


def parse_model(doc: str) -> tuple[dict[str, dict[str, str]], dict[str, str], dict[str, str]]:
    """(label -> property -> meaning, label -> key, relationship type -> meaning) from the model document."""
    labels: dict[str, dict[str, str]] = {}
    keys: dict[str, str] = {}
    rels: dict[str, str] = {}
    for m in re.finditer(r"^\|\s*`:(\w+)`\s*\|\s*`?([^|`]*)`?[^|]*\|\s*([^|]*)\|", doc, re.M):
        keys[m.group(1)] = m.group(2).strip()
    for sec in re.finditer(r"^### `:(\w+)`\n(.*?)(?=^### |^## |\Z)", doc, re.M | re.S):
        label, body = sec.group(1), sec.group(2)
        paragraphs = [p for p in body.split("\n\n") if p.strip()]
        props: dict[str, str] = {}
        pending: list[str] = []
        if paragraphs:
            for item in _split_top(paragraphs[0].replace("\n", " ").rstrip(".")):
                names = re.findall(r"`(\w+)`", item.split("(", 1)[0])
                meaning = item.split("(", 1)[1].rsplit(")", 1)[0].strip() if "(" in item else ""
                if not names:
                    continue
                if meaning and "each" in meaning:
                    for p in pending:
                        props[p] = meaning
                    pending = []
                for n in names:
                    props[n] = meaning
                    if not meaning:
                        pending.append(n)
                if meaning:
                    pending = []
        labels[label] = props
        for line in re.split(r"(?<=[.;])\s", body.replace("\n", " ")):
            for r in re.findall(r"-\[:([A-Z_]+)[^\]]*\]->", line):
                rels.setdefault(r, line.strip().strip(",;"))
    return labels, keys, rels


@cache
def examples() -> tuple[models.SchemaExample, ...]:
    """The example queries in ``cypher/examples``: description from their leading comments, parameter names."""
    out = []
    folder = files("cypher").joinpath("examples")
    for entry in sorted(folder.iterdir(), key=lambda p: p.name):
        if not entry.name.endswith(".cypher"):
            continue
        text = entry.read_text(encoding="utf-8")
        lines = text.splitlines()
        desc = " ".join(ln.lstrip("/ ").strip() for ln in lines if ln.lstrip().startswith("//"))
        query = "\n".join(ln for ln in lines if not ln.lstrip().startswith("//")).strip()
        params = {p: None for p in dict.fromkeys(re.findall(r"\$(\w+)", query))}
        out.append(
            models.SchemaExample(
                name=entry.name.removesuffix(".cypher"), description=desc, query=query, params=params
            )
        )
    return tuple(out)


def build_schema(live: dict[str, Any] | None, limits: dict[str, float]) -> models.SchemaPublic:
    """Combine the documented model with live introspection (``QueryRepository.introspect``)."""
    doc = model_document()
    documented, keys, rel_meanings = parse_model(doc)
    live_types: dict[str, dict[str, list[str]]] = {}
    rel_types: dict[str, dict[str, list[str]]] = {}
    index_names: list[str] = []
    if live:
        for r in live["node_properties"]:
            for label in r["labels"] or []:
                if r["property"]:
                    live_types.setdefault(label, {})[r["property"]] = _types(r["types"])
        for r in live["rel_properties"]:
            t = str(r["rel_type"]).strip(":`")
            rel_types.setdefault(t, {})
            if r["property"]:
                rel_types[t][r["property"]] = _types(r["types"])
        index_names = [
            f"{r['name']} ({r['type']} on {r['labels']} {r['properties']})" for r in live["indexes"]
        ]
    labels_out = []
    for label in sorted(set(documented) | {k for k in live_types if k in documented or k in keys}):
        props = documented.get(label, {})
        names = list(props) + sorted(set(live_types.get(label, {})) - set(props))
        labels_out.append(
            models.SchemaLabel(
                label=label,
                key=keys.get(label, ""),
                meaning="",
                properties=[
                    models.SchemaProperty(
                        name=n, types=live_types.get(label, {}).get(n, []), meaning=props.get(n, "")
                    )
                    for n in names
                ],
            )
        )
    rels_out = []
    all_rels = sorted(set(rel_meanings) | set(PREDICATES) | set(rel_types))
    for t in all_rels:
        documented_props = _PREDICATE_PROPS if t in PREDICATES else {}
        if t == "MERGED_INTO":
            documented_props = {"frame": "frame index of the merge"}
        names = list(documented_props) + sorted(set(rel_types.get(t, {})) - set(documented_props))
        meaning = rel_meanings.get(t, "spatial predicate subject -[TYPE]-> object" if t in PREDICATES else "")
        rels_out.append(
            models.SchemaRelType(
                type=t,
                meaning=meaning,
                properties=[
                    models.SchemaProperty(
                        name=n, types=rel_types.get(t, {}).get(n, []), meaning=documented_props.get(n, "")
                    )
                    for n in names
                ],
            )
        )
    return models.SchemaPublic(
        model=doc,
        labels=labels_out,
        relationship_types=rels_out,
        indexes=index_names,
        allowed_procedures=sorted(ALLOWED_PROCEDURES),
        allowed_function_namespaces=list(ALLOWED_FUNCTION_NAMESPACES),
        examples=list(examples()),
        limits=limits,
    )
