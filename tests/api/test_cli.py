"""``ssg keys add|list|revoke`` and ``ssg maps delete``'s spool removal through the real CLI app."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from service.api.security import KeyStore, KeyVerifier, Role
from service.cli import app
from service.config import get_settings


@pytest.fixture
def keys_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    path = tmp_path / "keys.json"
    monkeypatch.setenv("SSG_API__API_KEYS_FILE", str(path))
    get_settings.cache_clear()
    yield path
    get_settings.cache_clear()


def test_keys_add_list_revoke(keys_path: Path) -> None:
    runner = CliRunner()
    added = runner.invoke(app, ["keys", "add", "--role", "write", "--name", "robot"])
    assert added.exit_code == 0, added.output
    key = added.stdout.strip().splitlines()[0]
    assert key.startswith("ssg_")
    verifier = KeyVerifier(KeyStore(keys_path))
    assert verifier.role_of(key) is Role.write
    key_id = KeyStore(keys_path).load()[0].key_id
    listed = runner.invoke(app, ["keys", "list"])
    assert key_id in listed.stdout and "robot" in listed.stdout and key not in listed.stdout
    assert runner.invoke(app, ["keys", "revoke", key_id]).exit_code == 0
    assert verifier.role_of(key) is None
    assert "revoked" in runner.invoke(app, ["keys", "list"]).stdout
    bad = runner.invoke(app, ["keys", "add", "--role", "boss"])
    assert bad.exit_code != 0 and "read, write, admin" in str(bad.exception)


@pytest.mark.neo4j
def test_maps_delete_removes_the_spool_folder_too(
    driver: object,
    neo4j_server: tuple[str, object],
    map_id: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from service.spool import Spool
    from tests.api.conftest import seed_map
    from tests.api.test_spool import _frame

    monkeypatch.setenv("NEO4J_URI", neo4j_server[0])
    monkeypatch.setenv("SSG_API__SPOOL_DIR", str(tmp_path / "spool"))
    get_settings.cache_clear()
    spool = Spool(tmp_path / "spool")
    runner = CliRunner()
    try:
        seed_map(driver, map_id)
        spool.put(map_id, _frame(0))
        kept = runner.invoke(app, ["maps", "delete", map_id, "--yes", "--keep-spool"])
        assert kept.exit_code == 0, kept.output
        assert kept.stdout.splitlines() == [
            f"map {map_id} deleted: 3 frames, 6 segments, 5 objects, 7 object versions"
        ]
        spool.put(map_id, _frame(1))
        assert spool.map_dir(map_id).is_dir()
        # The map is gone from the store; its spool (two frames waiting) is all that is left of it.
        done = runner.invoke(app, ["maps", "delete", map_id, "--yes"])
        assert done.exit_code == 0, done.output
        assert done.stdout.splitlines() == [
            f"map {map_id}: spool folder removed (2 frames waiting, 0 in dead letter)"
        ]
        assert not spool.map_dir(map_id).exists()
        missing = runner.invoke(app, ["maps", "delete", map_id, "--yes"])
        assert missing.exit_code == 1 and missing.stdout.splitlines() == [
            f"map {map_id}: no such map, nothing deleted"
        ]
    finally:
        get_settings.cache_clear()
