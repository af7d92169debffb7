"""``ssg keys add|list|revoke`` through the real CLI app."""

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
