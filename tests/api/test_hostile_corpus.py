"""The hostile corpus (``tests/api/hostile_corpus.py``) against the real Neo4j and API: each entry answered
within the Cypher timeout plus one second, none with a 5xx, and the graph unchanged."""

from __future__ import annotations

import time
import uuid

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tests.api.hostile_corpus import BOUNDED, CYPHER_CASES, upload_cases
from tests.api.test_cypher_guard import _fingerprint
from tests.api.test_ingest import _parts, _png
from tests.api.test_ingest_bounds import _npy_claiming, _png_header_only

TIMEOUT_S = 1.0


def _post_until_admitted(c: TestClient, path: str, **kw: object) -> tuple[int, float]:
    """Post; a 429 (every Cypher slot busy with an earlier, stopped query) is retried; the last answer is timed."""
    for _ in range(40):
        t0 = time.monotonic()
        r = c.post(path, **kw)  # type: ignore[arg-type]
        elapsed = time.monotonic() - t0
        if r.status_code != 429:
            return r.status_code, elapsed
        assert elapsed < TIMEOUT_S + 1.0
        time.sleep(0.25)
    raise AssertionError(f"{path} stayed at 429")


def _drain(app: object, wait_s: float = 8.0) -> None:
    """Wait (a bounded while) for abandoned queries to end; one that Neo4j keeps planning keeps its slot."""
    gate = app.state.runtime.cypher_gate()  # type: ignore[attr-defined]
    deadline = time.monotonic() + wait_s
    while gate.running() and time.monotonic() < deadline:
        time.sleep(0.1)


def test_corpus_counts() -> None:
    assert len(CYPHER_CASES) >= 150
    assert len({name for name, *_ in CYPHER_CASES}) == len(CYPHER_CASES)
    assert len(upload_cases()) >= 20


def _run_corpus(driver: object, seeded: object, tmp_path: object, cases: object) -> None:
    from service.api.app import create_app
    from tests.api.conftest import make_settings

    tag = uuid.uuid4().hex
    map_id = seeded.map_id  # type: ignore[attr-defined]
    before = _fingerprint(driver, map_id, tag)
    app = create_app(make_settings(tmp_path, cypher_timeout_s=TIMEOUT_S), driver=driver)  # type: ignore[arg-type]
    wrong: list[tuple[str, int]] = []
    slow: list[tuple[str, float]] = []
    with TestClient(app) as c:
        for name, query, params, allowed in cases:  # type: ignore[attr-defined]
            body = {"query": query, "params": {"tag": tag, "map_id": map_id, **params}}
            status, elapsed = _post_until_admitted(c, "/cypher", json=body)
            if status not in allowed:
                wrong.append((name, status))
            if elapsed > TIMEOUT_S + 1.0:
                slow.append((name, round(elapsed, 2)))
            if allowed == BOUNDED:
                # An abandoned query keeps decoding in this process until it ends: let it end, so that the
                # next entry is timed on its own.
                _drain(app)
    assert (wrong, slow) == ([], [])
    assert _fingerprint(driver, map_id, tag) == before


def test_refused_part_of_the_corpus_is_answered_in_time_without_5xx(driver, seeded, tmp_path) -> None:
    _run_corpus(driver, seeded, tmp_path, [c for c in CYPHER_CASES if c[3] != BOUNDED])


@pytest.mark.slow
def test_whole_cypher_corpus_is_answered_in_time_without_5xx(driver, seeded, tmp_path) -> None:
    _run_corpus(driver, seeded, tmp_path, CYPHER_CASES)


def test_poison_uploads_are_422_and_spool_nothing(client, auth, map_id, tmp_path) -> None:
    rng = np.random.default_rng(0)
    good = {
        "rgb": _png(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)),
        "depth": _png(rng.integers(0, 4000, (24, 32), dtype=np.uint16)),
    }
    named = {
        "png_huge": _png_header_only(16000, 16000),
        "png_wide": _png_header_only(9000, 100),
        "npy_huge": _npy_claiming((100000, 100000)),
        "npy_short": _npy_claiming((24, 32)),
    }
    client.headers.update(auth["write"])
    wrong = []
    for name, form, files, allowed in upload_cases():
        parts = {**good, **{k: named.get(v, v) if isinstance(v, str) else v for k, v in files.items()}}
        depth_name = "d.npy" if parts["depth"][:6] == b"\x93NUMPY" else "d.png"
        req = _parts(parts["rgb"], parts["depth"], depth_name, depth_scale="1000")
        if depth_name == "d.npy":
            req["data"].pop("depth_scale")
        req["data"].update(form)
        status, elapsed = _post_until_admitted(client, f"/maps/{map_id}/frames", **req)
        if status not in allowed or elapsed > TIMEOUT_S + 1.0:
            wrong.append((name, status, round(elapsed, 2)))
    assert wrong == []
    assert not list((tmp_path / "spool").rglob("*.npz"))
