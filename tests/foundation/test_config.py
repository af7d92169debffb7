"""Settings: Neo4j's own variable names, nesting, production refusal of default secrets."""

from __future__ import annotations

import pytest

from service.config import Settings, check_production, get_settings
from service.errors import InvalidInput


def test_neo4j_variables_are_honoured(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NEO4J_URI", "bolt://db.example:7687")
    monkeypatch.setenv("NEO4J_USER", "mapper")
    monkeypatch.setenv("NEO4J_PASSWORD", "s3cret-pass")
    s = Settings()
    assert s.neo4j.uri == "bolt://db.example:7687"
    assert s.neo4j.user == "mapper"
    assert s.neo4j.password is not None and s.neo4j.password.get_secret_value() == "s3cret-pass"
    assert "s3cret-pass" not in repr(s)


def test_neo4j_username_is_the_same_setting_as_neo4j_user(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NEO4J_USER", raising=False)
    monkeypatch.setenv("NEO4J_USERNAME", "aura-user")
    assert Settings().neo4j.user == "aura-user"


def test_nested_settings_use_prefix_and_double_underscore(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SSG_API__PORT", "9123")
    monkeypatch.setenv("SSG_LOCAL_NEO4J__BOLT_PORT", "7999")
    s = Settings()
    assert s.api.port == 9123
    assert s.local_neo4j.bolt_port == 7999


def test_get_settings_is_cached_until_cleared(monkeypatch: pytest.MonkeyPatch) -> None:
    get_settings.cache_clear()
    first = get_settings()
    assert get_settings() is first
    monkeypatch.setenv("SSG_API__PORT", "8111")
    get_settings.cache_clear()
    assert get_settings().api.port == 8111
    get_settings.cache_clear()


@pytest.mark.parametrize("password", [None, "neo4j", "password", "short"])
def test_production_refuses_default_or_missing_password(
    monkeypatch: pytest.MonkeyPatch, password: str | None
) -> None:
    monkeypatch.setenv("SSG_ENV", "production")
    monkeypatch.delenv("NEO4J_PASSWORD", raising=False)
    if password is not None:
        monkeypatch.setenv("NEO4J_PASSWORD", password)
    with pytest.raises(InvalidInput, match="NEO4J_PASSWORD"):
        check_production(Settings())


def test_production_accepts_a_real_password_and_development_needs_none(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("SSG_ENV", "production")
    monkeypatch.setenv("NEO4J_PASSWORD", "a-long-unique-password")
    check_production(Settings())
    monkeypatch.setenv("SSG_ENV", "development")
    monkeypatch.delenv("NEO4J_PASSWORD")
    check_production(Settings())


def test_ssg_home_holds_keys_spool_and_local_neo4j_data_unless_one_is_moved(
    monkeypatch: pytest.MonkeyPatch, tmp_path
) -> None:
    from service.api.security import keys_file
    from service.config import PROJECT_ROOT

    default = Settings()
    assert default.home == PROJECT_ROOT / "var"
    assert default.api.spool_dir == PROJECT_ROOT / "var" / "spool"
    assert default.local_neo4j.data_dir == PROJECT_ROOT / "var" / "neo4j"
    assert Settings(home=tmp_path / "h").api.spool_dir == tmp_path / "h" / "spool"
    monkeypatch.setenv("SSG_HOME", str(tmp_path))
    s = Settings()
    assert (s.home, s.api.spool_dir, s.local_neo4j.data_dir, keys_file(s)) == (
        tmp_path,
        tmp_path / "spool",
        tmp_path / "neo4j",
        tmp_path / "api_keys.json",
    )
    monkeypatch.setenv("SSG_API__SPOOL_DIR", "/elsewhere/spool")
    monkeypatch.setenv("SSG_LOCAL_NEO4J__DATA_DIR", "/elsewhere/neo4j")
    monkeypatch.setenv("SSG_API__API_KEYS_FILE", "/elsewhere/keys.json")
    s = Settings()
    assert (str(s.api.spool_dir), str(s.local_neo4j.data_dir), str(keys_file(s))) == (
        "/elsewhere/spool",
        "/elsewhere/neo4j",
        "/elsewhere/keys.json",
    )
