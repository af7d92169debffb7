"""``ssg eval`` reads the map from the configured database (``NEO4J_DATABASE``), like every other command."""

from __future__ import annotations

import json
from typing import Any

import pytest
from typer.testing import CliRunner

from service.cli import app
from service.store.writer import MapStore

from .test_eval_cli import SAMPLE, _commit_perfect_map

pytestmark = [pytest.mark.neo4j, pytest.mark.usefixtures("cli_env")]


class _RecordingDriver:
    """The session's driver, noting which database each session asks for and opening it on ``neo4j``.

    Neo4j Community holds one user database, so a second one cannot be made here: this stands for it.
    """

    def __init__(self, driver: Any) -> None:
        self._driver = driver
        self.databases: list[str | None] = []

    def session(self, **config: Any) -> Any:
        self.databases.append(config.get("database"))
        return self._driver.session(**{**config, "database": "neo4j"})

    def close(self) -> None:
        """The session's driver is not closed by the command."""


def test_ssg_eval_reads_the_configured_database(driver, map_id: str, monkeypatch) -> None:
    from service.config import get_settings

    _commit_perfect_map(driver, map_id, encoder="one-hot")
    try:
        monkeypatch.setenv("NEO4J_DATABASE", "maps")
        get_settings.cache_clear()
        recording = _RecordingDriver(driver)
        monkeypatch.setattr("service.store.driver.create_driver", lambda *a, **k: recording)
        result = CliRunner().invoke(
            app, ["eval", "--map-id", map_id, "--gt", str(SAMPLE), "--json", "--no-semantic"]
        )
        assert result.exit_code == 0, result.output
        assert json.loads(result.stdout.strip().splitlines()[-1])["instances"]["f1@0.5"] == 1.0
        assert recording.databases and set(recording.databases) == {"maps"}
    finally:
        MapStore(driver).delete_map(map_id)


def test_ssg_eval_on_a_database_that_does_not_exist_names_it(map_id: str, monkeypatch) -> None:
    from service.config import get_settings

    monkeypatch.setenv("NEO4J_DATABASE", "nosuchdb")
    get_settings.cache_clear()
    result = CliRunner().invoke(app, ["eval", "--map-id", map_id, "--gt", str(SAMPLE), "--no-semantic"])
    assert result.exit_code != 0 and "nosuchdb" in str(result.exception)
