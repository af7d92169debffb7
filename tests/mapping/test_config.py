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
