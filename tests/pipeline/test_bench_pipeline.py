"""``ssg bench pipeline``'s size option and its per-preset timing (segmenter steps included)."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.bench.pipeline import _parse_size, override, time_presets
from service.errors import InvalidInput
from service.pipeline.config import preset
from service.sources import open_source

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"


def test_sizes_parse_and_bad_ones_are_refused() -> None:
    assert _parse_size("320x240") == (320, 240)
    assert _parse_size("640X480") == (640, 480)
    for bad in ("640", "axb", "8x8"):
        with pytest.raises(InvalidInput, match="--size"):
            _parse_size(bad)


def test_time_presets_reports_stages_and_frames_per_second() -> None:
    frames = list(open_source(f"sim:{SAMPLE}"))[:3]
    figures, rows, pipe = time_presets(frames, ["oracle"], threads=1)
    fig = figures["oracle"]
    assert fig["size"] == [320, 240] and fig["fps"] > 0 and fig["segments_mean"] > 0
    assert {"segment", "dense", "total"} <= set(fig["stage_ms_mean"])
    assert rows[-1][:3] == ["oracle", "320x240", "segments/frame"]
    assert pipe is not None and pipe.config.segmenter.type == "oracle"


def test_set_overrides_dotted_keys_and_refuses_unknown_ones() -> None:
    cfg = override(
        preset("mobilesam"), ["segmenter.image_size=512", "torch_threads=2", "refine.enabled=false"]
    )
    assert cfg.segmenter.image_size == 512 and cfg.torch_threads == 2 and cfg.refine.enabled is False
    for bad, msg in (
        ("segmenter.image_sise=512", "no key 'image_sise'"),
        ("voxel_size.x=1", "not a section"),
        ("segmenter.image_size", "KEY=VALUE"),
        ("segmenter.image_size=300", "multiple of 64"),
    ):
        with pytest.raises(InvalidInput, match=msg):
            override(preset("mobilesam"), [bad])


def test_mapping_set_reaches_the_mapper_config_and_refuses_unknown_keys() -> None:
    from service.bench.queries import mapping_override

    cfg = mapping_override(["mapping.stage2.min_near=0.9", "mapping.stage1.threshold=0.4"])
    assert cfg.stage2.min_near == 0.9 and cfg.stage1.threshold == 0.4 and cfg.refinement == "active"
    assert mapping_override([]).stage2.min_near is None
    for bad, msg in (
        ("mapping.stage2.min_neer=0.9", "no key 'min_neer'"),
        ("mapping.stage2.min_near=2", "refuses"),
        ("stage2.min_near=0.9", "starts with 'mapping.'"),
    ):
        with pytest.raises(InvalidInput, match=msg):
            mapping_override([bad])


def test_mapping_set_starts_from_the_presets_mapping_defaults() -> None:
    from service.bench.queries import mapping_override

    # The offline preset maps with the IPP network (PRESET_MAPPING); the others with the rules.
    assert mapping_override([], "offline").predicates.type == "gnn"
    assert mapping_override([], "oracle").predicates.type == "rules"
    cfg = mapping_override(["mapping.stage2.min_near=0.9"], "offline")
    assert cfg.predicates.type == "gnn" and cfg.stage2.min_near == 0.9 and cfg.refinement == "active"


def test_bench_mapping_set_of_a_pipeline_key_reaches_the_quality_runs_pipeline() -> None:
    from service.bench.mapping import perceive

    plain, _, _ = perceive(f"sim:{SAMPLE}", "oracle", frames=2)
    # The preset's own value changes nothing; at most 8 pixels (and at least 61): no mask is left.
    kept, _, _ = perceive(f"sim:{SAMPLE}", "oracle", frames=2, sets=["filters.min_area=0.0008"])
    none, _, _ = perceive(f"sim:{SAMPLE}", "oracle", frames=2, sets=["filters.max_area=0.0001"])
    assert [len(g.segments) for g in kept] == [len(g.segments) for g in plain]
    assert min(len(g.segments) for g in plain) > 0
    assert [len(g.segments) for g in none] == [0, 0]
    with pytest.raises(InvalidInput, match="no key 'min_aera'"):
        perceive(f"sim:{SAMPLE}", "oracle", frames=1, sets=["filters.min_aera=0.5"])
