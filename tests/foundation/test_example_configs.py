"""The example config of each preset ships with the package, loads, validates, and is the preset."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from service.configs import example_path, render
from service.errors import InvalidInput
from service.mapping.config import load_mapping_config, preset_mapping, read_config_file
from service.pipeline.config import PRESETS, PipelineConfig, preset

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", PRESETS)
def test_example_config_loads_validates_and_is_the_preset(name: str) -> None:
    path = example_path(name)
    assert path.name == f"{name}.toml" and path.is_file()
    raw = read_config_file(path)
    assert set(raw) == {"pipeline", "mapping"}
    assert PipelineConfig.parse(raw["pipeline"], where=str(path)) == preset(name)
    assert load_mapping_config(path) == preset_mapping(name)
    assert load_mapping_config(path, name) == preset_mapping(name)  # the file over its own preset: the same
    assert path.read_text(encoding="utf-8") == render(name), f"{path} is stale: run python -m service.configs"


def test_example_configs_are_package_data_and_unknown_presets_are_refused() -> None:
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert "configs/*.toml" in data["service"]
    with pytest.raises(InvalidInput, match="unknown preset 'fast'"):
        example_path("fast")
