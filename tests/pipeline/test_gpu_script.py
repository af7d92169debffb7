"""The GPU benchmark script of the paper preset runs end to end on CPU at a toy size."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "gpu_paper_preset.py"


def _script():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("gpu_paper_preset", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_gpu_paper_preset_script_runs_tiny_on_cpu(tmp_path: Path) -> None:
    module = _script()
    out = tmp_path / "gpu.json"
    figures = module.main(
        ["--device", "cpu", "--tiny", "--frames", "1", "--workdir", str(tmp_path / "ck"), "--json", str(out)]
    )
    stages = figures["stage_ms_mean"]
    for name in ("segment", "dense", "semantic", "dbscan", "voxelize", "geometry", "total"):
        assert stages[name] >= 0
    assert figures["segments_mean"] >= 1
    assert figures["fps"] > 0 and figures["segmenter"] in ("sam", "fastsam")
    assert figures["encoder"] == "maskclip-clip-vit-b16-random" and figures["dims"] == [32, 16]
    saved = json.loads(out.read_text())
    assert saved["benchmark"] == "gpu_paper_preset" and saved["figures"]["frames"] == 1


def test_gpu_paper_preset_script_runs_the_mobilesam_path_tiny_on_cpu(tmp_path: Path) -> None:
    figures = _script().main(
        ["--device", "cpu", "--tiny", "--frames", "1", "--segmenter", "mobilesam", "--workdir", str(tmp_path)]
    )
    assert figures["segmenter"] == "mobilesam" and figures["segments_mean"] >= 1
    assert {"segment.encoder", "segment.decoder", "segment.select"} <= set(figures["stage_ms_mean"])
