"""Mapping config files: TOML / JSON / YAML, a [mapping] section beside [pipeline], clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.errors import InvalidInput
from service.mapping.config import GnnPredicateConfig, load_mapping_config


def test_toml_with_mapping_and_pipeline_sections(tmp_path: Path) -> None:
    p = tmp_path / "worker.toml"
    p.write_text(
        '[pipeline]\nvoxel_size = 0.03\n\n[mapping]\nrefinement = "full"\nmax_voxels = 500\n'
        '[mapping.stage2]\nfull_every = 7\n[mapping.predicates]\ntype = "gnn"\ncheckpoint = "ipp.safetensors"\n'
    )
    cfg = load_mapping_config(p)
    assert cfg.refinement == "full" and cfg.max_voxels == 500 and cfg.stage2.full_every == 7
    assert isinstance(cfg.predicates, GnnPredicateConfig) and cfg.predicates.checkpoint == Path(
        "ipp.safetensors"
    )


def test_json_and_yaml_mapping_files(tmp_path: Path) -> None:
    j = tmp_path / "m.json"
    j.write_text('{"refinement": "none", "stage1": {"threshold": 0.6}}')
    assert load_mapping_config(j).stage1.threshold == 0.6
    y = tmp_path / "m.yaml"
    y.write_text("mapping:\n  spurious:\n    enabled: false\n")
    assert load_mapping_config(y).spurious.enabled is False


def test_bad_files_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(InvalidInput, match="does not exist"):
        load_mapping_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("refinement = \n")
    with pytest.raises(InvalidInput, match="not valid toml"):
        load_mapping_config(bad)
    unknown = tmp_path / "unknown.json"
    unknown.write_text('{"refinment": "active"}')
    with pytest.raises(InvalidInput, match="refinment"):
        load_mapping_config(unknown)
    mode = tmp_path / "mode.json"
    mode.write_text('{"refinement": "sometimes"}')
    with pytest.raises(InvalidInput, match="refinement"):
        load_mapping_config(mode)


def test_bridge_guard_is_a_count_or_off(tmp_path: Path) -> None:
    five = tmp_path / "five.toml"
    five.write_text("[stage2]\nbridge_min_obs = 5\n")
    assert load_mapping_config(five).stage2.bridge_min_obs == 5
    off = tmp_path / "off.json"
    off.write_text('{"stage2": {"bridge_min_obs": null}}')
    assert load_mapping_config(off).stage2.bridge_min_obs is None
    zero = tmp_path / "zero.json"
    zero.write_text('{"stage2": {"bridge_min_obs": 0}}')
    with pytest.raises(InvalidInput, match="bridge_min_obs"):
        load_mapping_config(zero)


def test_preset_mapping_defaults_and_a_file_over_them(tmp_path: Path) -> None:
    from service.mapping.config import RulesPredicateConfig, preset_mapping
    from service.mapping.predicates.gnn import default_checkpoint

    # The offline preset predicts with the packaged IPP network; the others (and no preset) with the rules.
    offline = preset_mapping("offline")
    assert isinstance(offline.predicates, GnnPredicateConfig) and offline.predicates.checkpoint is None
    assert default_checkpoint().is_file() and default_checkpoint().name == "ipp_gnn.safetensors"
    for name in ("oracle", "mobilesam", "paper", None):
        assert isinstance(preset_mapping(name).predicates, RulesPredicateConfig), name
    # Stage 2's cannot-link is on for ground-truth segments only (the other presets over-segment).
    assert (
        preset_mapping("oracle").stage2.cannot_link and preset_mapping("oracle").stage2.cannot_link_runs == 32
    )
    assert [n for n in ("offline", "mobilesam", "paper", None) if preset_mapping(n).stage2.cannot_link] == []
    assert load_mapping_config(None, "offline") == offline
    # A file's keys win; a key of the same model is merged into the preset's, another type replaces it.
    same = tmp_path / "same.toml"
    same.write_text("[mapping]\nmax_voxels = 900\n[mapping.predicates]\nthreshold = 0.4\n")
    cfg = load_mapping_config(same, "offline")
    assert cfg.max_voxels == 900
    assert isinstance(cfg.predicates, GnnPredicateConfig) and cfg.predicates.threshold == 0.4
    other = tmp_path / "other.toml"
    other.write_text('[mapping.predicates]\ntype = "rules"\nclose_by_m = 0.15\n')
    rules = load_mapping_config(other, "offline").predicates
    assert isinstance(rules, RulesPredicateConfig) and rules.close_by_m == 0.15
    # Without a preset, a predicates table that names no model is refused, as before.
    with pytest.raises(InvalidInput, match="predicates"):
        load_mapping_config(same)


def test_prune_section_reads_its_keys_and_refuses_a_zero_count(tmp_path: Path) -> None:
    p = tmp_path / "prune.toml"
    p.write_text("[mapping.prune]\nenabled = true\nmin_observations = 3\nmin_cells = 100\ngrace_frames = 4\n")
    pr = load_mapping_config(p).prune
    assert (pr.enabled, pr.min_observations, pr.min_cells, pr.grace_frames) == (True, 3, 100, 4)
    zero = tmp_path / "zero.json"
    zero.write_text('{"prune": {"min_observations": 0}}')
    with pytest.raises(InvalidInput, match="min_observations"):
        load_mapping_config(zero)
