"""Local graphs on disk, ``ssg pipeline`` and the DBSCAN comparison of ``ssg bench pipeline``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from service.bench.pipeline import dbscan_comparison
from service.cli import app
from service.errors import InvalidInput
from service.pipeline.config import preset
from service.pipeline.graph_io import load_local_graph, save_local_graph
from service.pipeline.pipeline import Pipeline
from service.pipeline.segmenters import OracleSegmenter
from service.sources import open_source

from .fakes import ColourEncoder, FakeVL

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"


def test_local_graph_round_trips_through_npz(tmp_path: Path) -> None:
    pipe = Pipeline(preset("oracle"), OracleSegmenter(), ColourEncoder(), FakeVL())
    g = pipe.process(next(iter(open_source(f"sim:{SAMPLE}"))))
    path = save_local_graph(tmp_path / "g.npz", g, voxel_size=0.02, encoder="fake-vl")
    back, header = load_local_graph(path)
    assert header["format"] == "ssg-local-graph" and header["version"] == 2 and header["encoder"] == "fake-vl"
    assert len(back.segments) == len(g.segments) > 0
    np.testing.assert_array_equal(back.touching, g.touching)
    assert back.timings_ms == g.timings_ms and back.frame_idx == g.frame_idx
    for a, b in zip(g.segments, back.segments, strict=True):
        np.testing.assert_array_equal(a.mask, b.mask)
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.voxels, b.voxels)
        np.testing.assert_array_equal(a.descriptor, b.descriptor)
        np.testing.assert_array_equal(a.semantic, b.semantic)
        assert a.pixel_box == b.pixel_box and a.view_score == pytest.approx(b.view_score)
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(InvalidInput):
        load_local_graph(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", header=np.array('{"format": "x", "version": 9}'))
    with pytest.raises(InvalidInput, match="expected ssg-local-graph"):
        load_local_graph(tmp_path / "other.npz")


def test_ssg_pipeline_command_prints_frames_and_writes_graphs(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        app,
        [
            "pipeline",
            "--source",
            f"sim:{SAMPLE}",
            "--preset",
            "oracle",
            "--frames",
            "2",
            "--out",
            str(tmp_path),
            "--threads",
            "1",
        ],
    )
    assert result.exit_code == 0, result.output
    lines = [ln for ln in result.output.splitlines() if ln.startswith("frame")]
    assert len(lines) == 2 and "segments" in lines[0] and "dbscan=" in lines[0] and "total=" in lines[0]
    files = sorted(tmp_path.glob("frame_*.npz"))
    assert [f.name for f in files] == ["frame_000000.npz", "frame_000001.npz"]
    g, header = load_local_graph(files[0])
    assert header["encoder"] == "conse-effnetlite0-minilm" and len(g.segments) >= 5
    assert g.segments[0].semantic.shape == (384,)


def test_ssg_pipeline_rejects_an_unknown_preset() -> None:
    result = CliRunner().invoke(app, ["pipeline", "--source", f"sim:{SAMPLE}", "--preset", "fast"])
    assert result.exit_code != 0
    assert "unknown pipeline preset" in str(result.exception)


def test_dbscan_comparison_agrees_with_sklearn() -> None:
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.normal(0, 0.05, (300, 3)), rng.normal(1, 0.05, (200, 3))]).astype(np.float32)
    seg = np.repeat([0, 1], [300, 200])
    out = dbscan_comparison([(pts, seg)], eps=0.03, min_points=4, repeat=1)
    assert out["label_agreement_with_sklearn"] > 0.99
    assert out["points_per_frame"] == 500 and out["segments_per_frame"] == 2
    assert out["torch_ms"] > 0 and out["open3d_ms"] > 0 and out["sklearn_ms"] > 0 and out["cells_ms"] > 0
    assert out["torch_cpu_ms"] >= 0 and 0.5 < out["kept_agreement_cells_vs_points"] <= 1.0
