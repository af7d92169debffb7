"""The 3DSSG / 3RScan relationship reader on a small fixture written in that format."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.errors import InvalidInput
from service.sources.dssg import PREDICATE_MAP, read_3dssg


def _write(d: Path, relationships: object, objects: object) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    (d / "relationships.json").write_text(json.dumps(relationships))
    (d / "objects.json").write_text(json.dumps(objects))
    return d


SCAN = "0cac7578-8d6f-2d13-8c2d-bfa7a04f8af3"
REL = {
    "scans": [
        {
            "scan": SCAN,
            "objects": {"1": "floor", "2": "table", "3": "cup", "4": "picture", "5": "wall", "6": "box"},
            "relationships": [
                [2, 1, 15, "standing on"],
                [3, 2, 15, "standing on"],
                [4, 5, 17, "hanging on"],
                [6, 2, 16, "lying on"],
                [3, 6, 6, "close by"],
                [3, 6, 2, "left"],
                [6, 3, 8, "bigger than"],
                [3, 2, 15, "standing on"],
            ],
        },
        {"scan": "empty-scan", "objects": {}, "relationships": []},
    ]
}
OBJ = {
    "scans": [
        {"scan": SCAN, "objects": [{"id": "1", "label": "floor"}, {"id": "2", "label": "table"}]},
        {"scan": "empty-scan", "objects": []},
    ]
}


def test_reads_scans_and_maps_predicates(tmp_path: Path) -> None:
    scans = read_3dssg(_write(tmp_path / "3dssg", REL, OBJ))
    assert set(scans) == {SCAN, "empty-scan"}
    s = scans[SCAN]
    assert s.objects == {1: "floor", 2: "table", 3: "cup", 4: "picture", 5: "wall", 6: "box"}
    assert s.relations == (
        (2, "STANDING_ON", 1),
        (3, "CLOSE_BY", 6),
        (3, "STANDING_ON", 2),
        (4, "ATTACHED_TO", 5),
        (6, "LYING_ON", 2),
    )
    assert s.unmapped == 2  # left, bigger than
    assert scans["empty-scan"].relations == () and scans["empty-scan"].unmapped == 0
    assert PREDICATE_MAP["leaning against"] == "SUPPORTED_BY" and PREDICATE_MAP["standing in"] == "INSIDE"


def test_bad_files_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(InvalidInput, match=r"relationships\.json does not exist"):
        read_3dssg(tmp_path)
    bad = _write(tmp_path / "a", {"scan": []}, OBJ)
    with pytest.raises(InvalidInput, match='"scans" list'):
        read_3dssg(bad)
    unknown = json.loads(json.dumps(REL))
    unknown["scans"][0]["relationships"].append([3, 99, 15, "standing on"])
    with pytest.raises(InvalidInput, match="names object 99"):
        read_3dssg(_write(tmp_path / "b", unknown, OBJ))
    short = json.loads(json.dumps(REL))
    short["scans"][0]["relationships"].append([3, 2])
    with pytest.raises(InvalidInput, match=r"relationships\[8\] must be"):
        read_3dssg(_write(tmp_path / "c", short, OBJ))
    (tmp_path / "c" / "objects.json").write_text("{not json")
    with pytest.raises(InvalidInput, match="not valid JSON"):
        read_3dssg(tmp_path / "c")
