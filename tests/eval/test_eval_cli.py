"""``ssg eval`` end to end: a map committed to Neo4j, read back through the store, scored against the sample."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from service.cli import app
from service.cli.eval import run_eval
from service.records import FrameDelta, FrameInfo, MapSpec
from service.sources.sim import load_ground_truth
from service.store.writer import MapStore

from .test_report import DIM, VS, OneHotText, perfect_map

pytestmark = pytest.mark.neo4j
SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"


def _commit_perfect_map(driver, map_id: str, encoder: str) -> list[str]:
    gt = load_ground_truth(SAMPLE)
    objs, preds, classes = perfect_map(gt)
    objs = [o.__class__(**{**o.__dict__, "id": o.id.replace("m:", f"{map_id}:")}) for o in objs]
    preds = [
        p.__class__(
            p.subject.replace("m:", f"{map_id}:"), p.predicate, p.object.replace("m:", f"{map_id}:"), p.score
        )
        for p in preds
    ]
    store = MapStore(driver)
    store.apply_schema(DIM)
    store.ensure_map(MapSpec(map_id=map_id, encoder=encoder, semantic_dim=DIM, dense_dim=16, voxel_size=VS))
    frame = FrameInfo(frame_idx=0, timestamp=0.0, T_world_cam=np.eye(4), K=np.eye(3), width=320, height=240)
    store.commit_frame(
        map_id,
        FrameDelta(
            frame=frame,
            segments=(),
            created=tuple(o.id for o in objs),
            objects=tuple(objs),
            predicates=tuple(preds),
        ),
    )
    return classes


def test_run_eval_reads_the_stored_map(driver, runtime, map_id: str) -> None:
    classes = _commit_perfect_map(driver, map_id, encoder="one-hot")
    try:
        rep = run_eval(runtime, map_id, SAMPLE, text_encoder=OneHotText(classes))
        d = rep.as_dict()
        assert d["instances"]["f1@0.5"] == 1.0
        assert d["predicates"]["R@100"] == 1.0
        assert d["semantic"]["mAcc"] > 0.95
    finally:
        MapStore(driver).delete_map(map_id)


def test_ssg_eval_json(driver, map_id: str, cli_env) -> None:
    _commit_perfect_map(driver, map_id, encoder="one-hot")
    try:
        result = CliRunner().invoke(
            app, ["eval", "--map-id", map_id, "--gt", str(SAMPLE), "--json", "--no-semantic"]
        )
        assert result.exit_code == 0, result.output
        d = json.loads(result.stdout.strip().splitlines()[-1])
        assert set(d) >= {"instances", "semantic", "predicates"}
        assert d["instances"]["f1@0.5"] == 1.0 and d["instances"]["precision@0.25"] == 1.0
        assert d["semantic"] is None and d["predicates"]["mR@50"] == 1.0
        text = CliRunner().invoke(app, ["eval", "--map-id", map_id, "--gt", str(SAMPLE), "--no-semantic"])
        assert text.exit_code == 0 and "f1@0.5" in text.output
        # The map's encoder is not a real one: asking for semantics fails with a clear error.
        bad = CliRunner().invoke(app, ["eval", "--map-id", map_id, "--gt", str(SAMPLE)])
        assert bad.exit_code != 0 and "unknown encoder 'one-hot'" in str(bad.exception)
    finally:
        MapStore(driver).delete_map(map_id)


def test_ssg_eval_unknown_map(map_id: str, cli_env) -> None:
    result = CliRunner().invoke(app, ["eval", "--map-id", map_id, "--gt", str(SAMPLE), "--no-semantic"])
    assert result.exit_code != 0 and f"no map with id {map_id!r}" in str(result.exception)


@pytest.mark.slow
def test_ssg_eval_with_the_conse_text_encoder(driver, map_id: str, cli_env) -> None:
    """The real text encoder of the offline preset scores one-hot embeddings (meaningless, but it runs)."""
    from service.pipeline.encoders.conse import CONSE_NAME

    _commit_perfect_map(driver, map_id, encoder=CONSE_NAME)
    try:
        result = CliRunner().invoke(app, ["eval", "--map-id", map_id, "--gt", str(SAMPLE), "--json"])
        assert result.exit_code == 0, result.output
        assert result.output.strip(), (result.output, result.exception)
        d = json.loads(result.stdout.strip().splitlines()[-1])
        assert 0.0 <= d["semantic"]["mAcc"] <= 1.0 and d["semantic"]["n_classes"] >= 5
    finally:
        MapStore(driver).delete_map(map_id)
