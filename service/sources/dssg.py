"""Reader of the 3DSSG / 3RScan relationship annotations (``relationships.json``, ``objects.json``).

3DSSG (Wald et al., CVPR 2020) annotates 3RScan scans with object instances and directed relationships::

    relationships.json  {"scans": [{"scan": ID, "objects": {"<instance id>": "<label>", ...},
                                    "relationships": [[subject id, object id, predicate id, "name"], ...]}]}
    objects.json        {"scans": [{"scan": ID, "objects": [{"id": "<instance id>", "label": ..., ...}]}]}

Its 26 predicates map to this project's (``service.records.PREDICATES``) by ``PREDICATE_MAP``; the
comparative and view-dependent ones (left, bigger than, same as, ...) have no counterpart and are dropped
(counted in ``Scan.unmapped``). The instance ids are the 3RScan segmentation's, so a user with the scans
labels map objects through them exactly as the generated scenes do through their instance images.

    3DSSG predicate                              -> ours
    standing on                                  -> STANDING_ON
    lying on                                     -> LYING_ON
    supported by, leaning against                -> SUPPORTED_BY
    attached to, hanging on, connected to,
      build in                                   -> ATTACHED_TO
    inside, standing in, lying in, hanging in    -> INSIDE
    close by                                     -> CLOSE_BY
    (TOUCHING has no 3DSSG counterpart; none, left, right, front, behind, bigger than, smaller than,
     higher than, lower than, same symmetry as, same as, part of, belonging to, cover: dropped)
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service.errors import InvalidInput
from service.records import PREDICATES

PREDICATE_MAP: dict[str, str] = {
    "standing on": "STANDING_ON",
    "lying on": "LYING_ON",
    "supported by": "SUPPORTED_BY",
    "leaning against": "SUPPORTED_BY",
    "attached to": "ATTACHED_TO",
    "hanging on": "ATTACHED_TO",
    "connected to": "ATTACHED_TO",
    "build in": "ATTACHED_TO",
    "inside": "INSIDE",
    "standing in": "INSIDE",
    "lying in": "INSIDE",
    "hanging in": "INSIDE",
    "close by": "CLOSE_BY",
}
"""3DSSG predicate name (lower case) -> this project's predicate (module docstring)."""
assert set(PREDICATE_MAP.values()) <= set(PREDICATES)


@dataclass(frozen=True)
class Scan:
    """One annotated scan: its objects and its relations in our predicates."""

    scan: str
    objects: dict[int, str]
    """Instance id -> label."""
    relations: tuple[tuple[int, str, int], ...]
    """(subject id, predicate, object id), mapped by ``PREDICATE_MAP``, sorted, without duplicates."""
    unmapped: int
    """Relationships whose predicate has no counterpart here."""


def _load(path: Path) -> Any:
    if not path.is_file():
        raise InvalidInput(
            f"{path} does not exist; a 3DSSG directory holds relationships.json and objects.json"
        )
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise InvalidInput(f"{path} is not valid JSON: {exc}") from exc


def _scans(doc: Any, path: Path) -> list[dict[str, Any]]:
    if not isinstance(doc, dict) or not isinstance(doc.get("scans"), list):
        raise InvalidInput(f'{path}: expected an object with a "scans" list')
    for k, s in enumerate(doc["scans"]):
        if not isinstance(s, dict) or not isinstance(s.get("scan"), str):
            raise InvalidInput(f'{path}: scans[{k}] must be an object with a "scan" id string')
    return doc["scans"]


def read_3dssg(directory: str | Path) -> dict[str, Scan]:
    """The scans of a 3DSSG directory, by scan id.

    Objects come from ``objects.json`` (and the ``objects`` table of ``relationships.json`` where a scan is
    missing there); a relationship whose subject or object is not an object of its scan is an error.

    Raises:
        InvalidInput: a file is missing or malformed (the message names the file and the entry).
    """
    d = Path(directory)
    rel_path, obj_path = d / "relationships.json", d / "objects.json"
    rel_scans = _scans(_load(rel_path), rel_path)
    obj_scans = _scans(_load(obj_path), obj_path)
    objects: dict[str, dict[int, str]] = {}
    for k, s in enumerate(obj_scans):
        objs = s.get("objects")
        if not isinstance(objs, list):
            raise InvalidInput(f'{obj_path}: scans[{k}] ({s["scan"]}) must have an "objects" list')
        table: dict[int, str] = {}
        for j, o in enumerate(objs):
            try:
                table[int(o["id"])] = str(o["label"])
            except (KeyError, TypeError, ValueError) as exc:
                raise InvalidInput(
                    f'{obj_path}: scans[{k}].objects[{j}] needs an integer "id" and a "label": {exc}'
                ) from exc
        objects[s["scan"]] = table
    out: dict[str, Scan] = {}
    for k, s in enumerate(rel_scans):
        sid = s["scan"]
        table = dict(objects.get(sid, {}))
        for oid, label in (s.get("objects") or {}).items():
            table.setdefault(int(oid), str(label))
        rels: set[tuple[int, str, int]] = set()
        unmapped = 0
        for j, r in enumerate(s.get("relationships") or []):
            if not isinstance(r, list | tuple) or len(r) != 4:
                raise InvalidInput(
                    f"{rel_path}: scans[{k}].relationships[{j}] must be [subject, object, predicate id, name]"
                )
            subj, obj, name = int(r[0]), int(r[1]), str(r[3]).strip().lower()
            for oid in (subj, obj):
                if oid not in table:
                    raise InvalidInput(
                        f"{rel_path}: scans[{k}].relationships[{j}] names object {oid}, not an object of scan {sid}"
                    )
            ours = PREDICATE_MAP.get(name)
            if ours is None:
                unmapped += 1
                continue
            rels.add((subj, ours, obj))
        out[sid] = Scan(sid, table, tuple(sorted(rels)), unmapped)
    return out
