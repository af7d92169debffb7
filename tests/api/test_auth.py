"""The auth matrix: each caller (no key, bad key, revoked key, each role) against each endpoint class and binding."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.api.security import KeyStore, KeyVerifier, Role, hash_key, is_loopback
from service.errors import InvalidInput, NotFound
from tests.api.conftest import make_settings


def _frame_parts() -> dict[str, object]:
    rgb = np.zeros((16, 16, 3), dtype=np.uint8)
    depth = np.full((16, 16), 1000, dtype=np.uint16)
    K = [[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]]
    return {
        "files": {
            "rgb": ("c.png", cv2.imencode(".png", rgb)[1].tobytes()),
            "depth": ("d.png", cv2.imencode(".png", depth)[1].tobytes()),
        },
        "data": {"pose": json.dumps(np.eye(4).tolist()), "intrinsics": json.dumps(K), "depth_scale": "1000"},
    }


def _call(c: TestClient, kind: str, map_id: str, headers: dict[str, str]) -> int:
    if kind == "open":
        # The API's description (no map data) is open, like the health checks.
        codes = {c.get(path, headers=headers).status_code for path in ("/health", "/docs", "/openapi.json")}
        assert len(codes) == 1, codes
        return codes.pop()
    if kind == "read":
        codes = {
            c.get(f"/maps/{map_id}", headers=headers).status_code,
            c.get(f"/maps/{map_id}/objects", headers=headers).status_code,
            c.post("/cypher", json={"query": "RETURN 1 AS x"}, headers=headers).status_code,
            c.post(f"/maps/{map_id}/query/text", json={"text": "mug"}, headers=headers).status_code,
            c.get("/metrics", headers=headers).status_code,
        }
        assert len(codes) == 1, codes
        return codes.pop()
    if kind == "write":
        return c.post(f"/maps/{map_id}/frames", headers=headers, **_frame_parts()).status_code
    return c.get("/admin/keys", headers=headers).status_code


OK = {"open": 200, "read": 200, "write": 202, "admin": 200}
# caller -> endpoint class -> status, when reads need a key (not loopback, open_reads unset)
CLOSED = {
    "none": {"open": 200, "read": 401, "write": 401, "admin": 401},
    "bad": {"open": 200, "read": 401, "write": 401, "admin": 401},
    "revoked": {"open": 200, "read": 401, "write": 401, "admin": 401},
    "read": {"open": 200, "read": 200, "write": 403, "admin": 403},
    "write": {"open": 200, "read": 200, "write": 202, "admin": 403},
    "admin": OK,
}


@pytest.mark.parametrize(
    ("host", "open_reads", "reads_without_key"),
    [
        ("127.0.0.1", None, True),
        ("0.0.0.0", None, False),
        ("0.0.0.0", True, True),
        ("127.0.0.1", False, False),
    ],
)
def test_auth_matrix(driver, tmp_path: Path, seeded, keys, host, open_reads, reads_without_key) -> None:
    store = KeyStore(tmp_path / "keys.json")
    revoked_key, revoked = store.add(Role.admin, name="old")
    store.revoke(revoked.key_id)
    callers = {
        "none": {},
        "bad": {"Authorization": "Bearer ssg_not-a-key"},
        "revoked": {"Authorization": f"Bearer {revoked_key}"},
        **{role: {"Authorization": f"Bearer {key}"} for role, key in keys.items()},
    }
    from tests.api.conftest import FakeTextEncoder

    app = create_app(
        make_settings(tmp_path, host=host, open_reads=open_reads),
        driver=driver,
        text_encoder_factory=lambda n: FakeTextEncoder(),
    )
    with TestClient(app) as c:
        for caller, headers in callers.items():
            for kind in ("open", "read", "write", "admin"):
                expected = CLOSED[caller][kind]
                if caller == "none" and kind == "read" and reads_without_key:
                    expected = 200
                got = _call(c, kind, seeded.map_id, headers)
                assert got == expected, (host, open_reads, caller, kind, got)


def test_401_says_bearer_and_malformed_header(client) -> None:
    r = client.get("/admin/keys")
    assert r.status_code == 401 and r.headers["WWW-Authenticate"] == "Bearer"
    r = client.get("/admin/keys", headers={"Authorization": "Basic abc"})
    assert r.status_code == 401 and "Bearer" in r.json()["detail"]


def test_keys_are_stored_hashed(tmp_path: Path) -> None:
    store = KeyStore(tmp_path / "k.json")
    key, rec = store.add(Role.write, name="robot")
    text = (tmp_path / "k.json").read_text()
    assert key not in text and hash_key(key) in text
    assert (tmp_path / "k.json").stat().st_mode & 0o777 == 0o600
    verifier = KeyVerifier(store)
    assert verifier.role_of(key) is Role.write
    store.revoke(rec.key_id)
    assert verifier.role_of(key) is None
    with pytest.raises(NotFound):
        store.revoke("nope")


def test_production_refuses_to_start_without_keys(tmp_path: Path) -> None:
    from pydantic import SecretStr

    settings = make_settings(tmp_path).model_copy(update={"env": "production"})
    settings.neo4j.password = SecretStr("a-long-production-secret")
    with pytest.raises(InvalidInput, match="API key"):
        create_app(settings)
    KeyStore(tmp_path / "keys.json").add(Role.admin)
    create_app(settings)


def test_loopback_detection() -> None:
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.2")


def test_cors_is_configurable(driver, tmp_path: Path) -> None:
    app = create_app(make_settings(tmp_path, cors_origins=["https://ui.example"]), driver=driver)
    with TestClient(app) as c:
        r = c.get("/health", headers={"Origin": "https://ui.example"})
        assert r.headers.get("access-control-allow-origin") == "https://ui.example"
        r = c.get("/health", headers={"Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in r.headers


def test_store_down_is_503_and_health_stays_up(tmp_path: Path, monkeypatch) -> None:
    from neo4j import GraphDatabase

    from tests.api.conftest import _free_port  # type: ignore[attr-defined]

    dead = GraphDatabase.driver(f"bolt://127.0.0.1:{_free_port()}", connection_timeout=1.0)
    settings = make_settings(tmp_path)
    settings = settings.model_copy(update={"neo4j": settings.neo4j.model_copy(update={"read_retry_s": 0.2})})
    app = create_app(settings, driver=dead)
    with TestClient(app) as c:
        assert c.get("/health").status_code == 200
        for path in ("/ready", "/maps", "/maps/x/objects"):
            r = c.get(path)
            assert r.status_code == 503, (path, r.text)
            assert r.json()["error"] == "StoreUnavailable"
        r = c.post("/cypher", json={"query": "RETURN 1 AS x"})
        assert r.status_code == 503
        assert "ssg_worker_lag_frames" in c.get("/metrics").text
    dead.close()


def test_delete_map_needs_the_admin_role_and_reports_what_it_deleted(driver, client, auth, map_id) -> None:
    from tests.api.conftest import seed_map
    from tests.api.test_spool import _frame

    seed_map(driver, map_id)
    spool = client.app.state.spool
    spool.put(map_id, _frame(0))  # a frame the worker has not mapped yet
    assert client.delete(f"/maps/{map_id}").status_code == 401
    for role in ("read", "write"):
        assert client.delete(f"/maps/{map_id}", headers=auth[role]).status_code == 403
    assert spool.map_dir(map_id).is_dir()
    r = client.delete(f"/maps/{map_id}", headers=auth["admin"])
    assert r.status_code == 200, r.text
    counts = {"frames": 3, "segments": 6, "objects": 5, "object_versions": 7}
    assert r.json() == {"map_id": map_id, **counts, "spool_frames": 1, "dead_letter_frames": 0}
    assert client.get(f"/maps/{map_id}").status_code == 404 and not spool.map_dir(map_id).exists()
    r = client.delete(f"/maps/{map_id}", headers=auth["admin"])
    assert r.status_code == 404 and "no map" in r.json()["detail"]
    # A map only in the spool (never mapped) is deleted too; keep_spool leaves the folder.
    spool.put(map_id, _frame(1))
    r = client.delete(f"/maps/{map_id}", headers=auth["admin"], params={"keep_spool": "true"})
    assert r.status_code == 404 and spool.map_dir(map_id).is_dir()
    r = client.delete(f"/maps/{map_id}", headers=auth["admin"])
    assert r.status_code == 200 and (r.json()["frames"], r.json()["spool_frames"]) == (0, 1)
    assert not spool.map_dir(map_id).exists()
