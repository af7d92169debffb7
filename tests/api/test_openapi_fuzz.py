"""Schemathesis over the OpenAPI spec: generated requests (authorised as admin) never get a 500."""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, given, settings

from service.api.app import create_app
from service.api.security import KeyStore, Role
from tests.api.conftest import FakeTextEncoder, make_settings, seed_map

EXAMPLES_PER_OPERATION = 12


def test_no_server_errors(driver, tmp_path: Path) -> None:
    key, _ = KeyStore(tmp_path / "keys.json").add(Role.admin, name="fuzz")
    headers = {"Authorization": f"Bearer {key}"}
    real = seed_map(driver, f"fuzz-{uuid.uuid4().hex[:8]}")  # a real map: half the cases are pointed at it
    turn = [0]
    app = create_app(
        make_settings(tmp_path, cypher_timeout_s=2.0, spool_max_frames=4),
        driver=driver,
        text_encoder_factory=lambda name: FakeTextEncoder(name=name),
    )
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    failures: list[tuple[str, str, int, str]] = []
    seen: dict[str, set[int]] = {}
    slow: list[tuple[float, str, str, str]] = []
    operations = [r.ok() for r in schema.get_all_operations()]
    assert len(operations) >= 18

    def checker(op: object):
        @given(case=op.as_strategy())  # type: ignore[attr-defined]
        @settings(
            max_examples=EXAMPLES_PER_OPERATION,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            derandomize=True,
            database=None,
        )
        def check(case) -> None:
            turn[0] += 1
            params = case.path_parameters or {}
            if turn[0] % 2 == 0 and "map_id" in params:
                params["map_id"] = real.map_id
            if turn[0] % 2 == 0 and "object_id" in params:
                params["object_id"] = real.mug
            t0 = time.monotonic()
            try:
                response = case.call(headers=headers, timeout=60)
            finally:
                slow.append((time.monotonic() - t0, case.method, case.formatted_path, str(case.body)[:200]))
            seen.setdefault(f"{case.method} {case.path}", set()).add(response.status_code)
            if response.status_code >= 500 and response.status_code not in (503, 504):
                failures.append((case.method, case.formatted_path, response.status_code, response.text[:300]))

        return check

    # DELETE /maps/{map_id} last: pointed at the real map, it deletes it (and with it the test's map).
    operations.sort(key=lambda op: op.method.upper() == "DELETE")  # type: ignore[attr-defined]
    for op in operations:
        checker(op)()
    assert failures == []
    # The cases pointed at the real map reached the code behind the 404s.
    for op in (
        "GET /maps/{map_id}/objects",
        "GET /objects/{object_id}",
        "POST /maps/{map_id}/query/text",
        "DELETE /maps/{map_id}",
    ):
        assert 200 in seen[op], (op, seen[op])
    assert max(slow)[0] < 30, sorted(slow, reverse=True)[:3]
    assert len(seen) == len(operations)
