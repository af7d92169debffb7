"""The record of every frame's predictions (``service.bench.predicate_frames``): what a change made for speed is
compared by, so it must see a changed score, a lost prediction or a missing frame, and nothing in a rerun."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from service.bench.mapping import perceive
from service.bench.predicate_frames import compare, main, record_sequence
from service.mapping.config import RulesPredicateConfig

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"


@pytest.fixture(scope="module")
def recorded() -> dict[str, list[dict]]:
    graphs, spec, _ = perceive(f"sim:{SAMPLE}", "oracle")
    return {"oracle/sample": record_sequence(graphs, spec, RulesPredicateConfig())}


def test_a_rerun_records_the_same_frames(recorded: dict[str, list[dict]]) -> None:
    graphs, spec, _ = perceive(f"sim:{SAMPLE}", "oracle")
    again = {"oracle/sample": record_sequence(graphs, spec, RulesPredicateConfig())}
    frames = recorded["oracle/sample"]
    assert [f["frame"] for f in frames] == sorted({f["frame"] for f in frames})
    assert sum(len(f["predicted"]) for f in frames) > 10
    assert compare(recorded, again) == []
    # Scores survive the JSON file exactly.
    assert json.loads(json.dumps(recorded)) == recorded


def test_a_changed_score_a_lost_prediction_and_a_missing_frame_are_reported(
    recorded: dict[str, list[dict]],
) -> None:
    frames = recorded["oracle/sample"]
    k = next(i for i, f in enumerate(frames) if f["predicted"])
    changed = copy.deepcopy(recorded)
    row = changed["oracle/sample"][k]["predicted"][0]
    row[3] = round(row[3] + 1e-6, 6)
    diffs = compare(recorded, changed)
    assert len(diffs) == 1
    assert diffs[0].startswith(f"oracle/sample: frame {frames[k]['frame']}: ")
    assert row[0] in diffs[0] and str(row[3]) in diffs[0]

    lost = copy.deepcopy(recorded)
    del lost["oracle/sample"][k]["predicted"][0]
    assert len(compare(recorded, lost)) == 1

    short = copy.deepcopy(recorded)
    short["oracle/sample"].pop()
    assert compare(recorded, short) == [f"oracle/sample: {len(frames)} frames against {len(frames) - 1}"]
    assert compare(recorded, {}) == ["oracle/sample: only in the first record"]


def test_compare_exits_with_1_on_a_difference(
    recorded: dict[str, list[dict]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(recorded))
    b.write_text(json.dumps(recorded))
    assert main(["compare", str(a), str(b)]) == 0
    assert capsys.readouterr().out.startswith("identical: 1 sequences, ")
    other = copy.deepcopy(recorded)
    other["oracle/sample"][0]["pairs"] += 1
    b.write_text(json.dumps(other))
    assert main(["compare", str(a), str(b)]) == 1
    assert "DIFFERENT" in capsys.readouterr().out
