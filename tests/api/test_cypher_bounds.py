"""Bounds of the read-only Cypher endpoint: size, nesting, procedure arguments, answer bytes, time, concurrency."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest

from service.errors import AnswerTooLarge, Overloaded, QueryRefused, QueryTimeout
from service.store.cypher_guard import (
    MAX_NESTING,
    MAX_QUERY_CHARS,
    MAX_VECTOR_K,
    CypherGate,
    check_lexical,
    nesting_depth,
    strip_literals,
)
from tests.api.hostile import RUNAWAY_QUERY


def _deep(kind: str, n: int) -> str:
    if kind == "paren":
        return "RETURN " + "(" * n + "1" + ")" * n + " AS x"
    if kind == "list":
        return "RETURN " + "[" * n + "1" + "]" * n + " AS x"
    if kind == "map":
        return "RETURN " + "{a: " * n + "1" + "}" * n + " AS x"
    return "RETURN " + "CASE WHEN true THEN " * n + "1" + " END" * n + " AS x"


@pytest.mark.parametrize("kind", ["paren", "list", "map", "case"])
def test_deep_nesting_is_refused_by_the_guard(kind: str) -> None:
    check_lexical(_deep(kind, MAX_NESTING - 1))
    with pytest.raises(QueryRefused, match=f"levels deep; expected at most {MAX_NESTING}"):
        check_lexical(_deep(kind, {"paren": 4000, "list": 4000, "map": 1500, "case": 400}[kind]))


def test_nesting_ignores_brackets_in_strings_and_comments() -> None:
    assert nesting_depth(strip_literals("RETURN '((((((' AS x // ((((((((\n")) == 0
    assert nesting_depth(strip_literals("RETURN [(1), {a: [2]}] AS x")) == 3
    assert nesting_depth(strip_literals("RETURN CASE WHEN true THEN [1] END AS x")) == 2


def test_long_query_is_refused() -> None:
    q = "RETURN 1 AS x" + " " * MAX_QUERY_CHARS
    with pytest.raises(QueryRefused, match=f"expected at most {MAX_QUERY_CHARS}"):
        check_lexical(q)


@pytest.mark.parametrize("terminator", ["\r", "\u2028", "\u2029", "\u0085"])
def test_line_comment_ends_at_every_line_terminator(terminator: str) -> None:
    with pytest.raises(QueryRefused, match="CYPHER is refused"):
        check_lexical(f"//x{terminator}CYPHER runtime=slotted MATCH (n:Map) RETURN n.id")


@pytest.mark.parametrize(
    "query",
    [
        "MATCH (n) WITH n AS `x`CREATE (m:Hostile) RETURN m",
        "MATCH (`n`)SET n.pwned = 1",
        "MATCH (n) RETURN n AS `a`UNION MATCH (m) DETACH DELETE m",
    ],
)
def test_quoted_name_does_not_hide_the_next_keyword(query: str) -> None:
    with pytest.raises(QueryRefused, match="is refused"):
        check_lexical(query)


def test_quoted_names_still_read_as_names() -> None:
    check_lexical("MATCH (`create`:Object) RETURN `create`.id AS `set`")
    check_lexical("CALL `db`.`labels`() YIELD label RETURN label")


@pytest.mark.parametrize(
    ("args", "params", "ok"),
    [
        ("'object_semantic', 5, $v", {}, True),
        ("'object_semantic', $k, $v", {"k": MAX_VECTOR_K}, True),
        ("'object_semantic', 100000000, $v", {}, False),
        ("'object_semantic', $k, $v", {"k": 10**8}, False),
        ("'object_semantic', $k, $v", {"k": "5"}, False),
        ("'object_semantic', $k, $v", {}, False),
        ("'object_semantic', toInteger(1e8), $v", {}, False),
        ("'object_semantic', 0, $v", {}, False),
        ("'object_semantic', 10 * 10000000, $v", {}, False),
    ],
)
@pytest.mark.parametrize("name", ["db.index.vector.queryNodes", "`db`.`index`.`vector`.`queryNodes`"])
def test_vector_query_k_is_bounded(name: str, args: str, params: dict[str, Any], ok: bool) -> None:
    q = f"CALL {name}({args}) YIELD node, score RETURN node.id, score"
    if ok:
        check_lexical(q, params)
    else:
        with pytest.raises(QueryRefused, match="k must be an integer"):
            check_lexical(q, params)


class _BlockingSession:
    """A session whose transactions wait for ``release`` (a query Neo4j does not answer)."""

    def __init__(self, release: threading.Event) -> None:
        self.release = release

    def __enter__(self) -> _BlockingSession:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def execute_read(self, work: Any) -> Any:
        self.release.wait(30)
        raise QueryRefused("released")


def test_gate_answers_by_its_deadline_and_bounds_concurrency() -> None:
    release = threading.Event()
    gate = CypherGate(lambda: _BlockingSession(release), max_concurrent=2)  # type: ignore[arg-type,return-value]
    try:
        with ThreadPoolExecutor(2) as pool:
            futures = [
                pool.submit(
                    gate.run, "RETURN 1 AS x", {}, timeout_s=0.2, row_limit=1, max_bytes=100, deadline_s=0.3
                )
                for _ in range(2)
            ]
            time.sleep(0.1)
            with pytest.raises(Overloaded, match="2 Cypher queries are already running"):
                gate.run("RETURN 1 AS x", {}, timeout_s=0.2, row_limit=1, max_bytes=100)
            for f in futures:
                with pytest.raises(QueryTimeout, match=r"no answer within 0\.3 s"):
                    f.result()
            # Abandoned queries keep their slots until they really end.
            with pytest.raises(Overloaded):
                gate.run("RETURN 1 AS x", {}, timeout_s=0.2, row_limit=1, max_bytes=100)
        release.set()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            try:
                gate.run("RETURN 1 AS x", {}, timeout_s=0.2, row_limit=1, max_bytes=100)
            except Overloaded:
                time.sleep(0.05)
                continue
            except QueryRefused as exc:
                assert "released" in str(exc)
                break
        else:
            pytest.fail("the slots were not freed after the queries ended")
    finally:
        release.set()
        gate.close()


def _app(driver: object, tmp_path: Any, **api: object) -> Any:
    from service.api.app import create_app
    from tests.api.conftest import make_settings

    return create_app(make_settings(tmp_path, **api), driver=driver)


def test_deep_nesting_answers_400_through_the_api(client) -> None:
    for kind, n in (("paren", 4000), ("list", 4000), ("map", 1500), ("case", 400)):
        t0 = time.monotonic()
        r = client.post("/cypher", json={"query": _deep(kind, n)})
        assert r.status_code == 400, r.text
        assert "levels deep" in r.json()["detail"]
        assert time.monotonic() - t0 < 1.0


def test_answer_byte_bound(driver, tmp_path) -> None:
    from fastapi.testclient import TestClient

    with TestClient(_app(driver, tmp_path, cypher_max_bytes=100_000)) as c:
        r = c.post(
            "/cypher",
            json={
                "query": "UNWIND range(1, 1000) AS i RETURN i, reduce(s = 'x', j IN range(1, 12) | s + s) AS s"
            },
        )
        small = c.post("/cypher", json={"query": "UNWIND range(1, 10) AS i RETURN i"})
    assert r.status_code == 400, r.text
    assert r.json()["error"] == "AnswerTooLarge"
    assert "passed 100,000 bytes at row 25" in r.json()["detail"]
    assert small.status_code == 200 and len(small.json()["rows"]) == 10
    assert issubclass(AnswerTooLarge, QueryRefused)


def test_health_answers_while_hostile_queries_hold_every_cypher_slot(driver, tmp_path) -> None:
    from fastapi.testclient import TestClient

    timeout_s = 1.0

    def hostile(c: Any) -> tuple[int, float, float]:
        t0 = time.monotonic()
        r = c.post("/cypher", json={"query": RUNAWAY_QUERY})
        server_s = float(r.headers["Server-Timing"].removeprefix("app;dur=")) / 1e3
        return r.status_code, server_s, time.monotonic() - t0

    app = _app(driver, tmp_path, cypher_timeout_s=timeout_s, cypher_concurrency=3)
    with TestClient(app) as c, ThreadPoolExecutor(45) as pool:
        futures = [pool.submit(hostile, c) for _ in range(45)]
        time.sleep(0.2)
        health_times = []
        for _ in range(5):
            t0 = time.monotonic()
            assert c.get("/health").status_code == 200
            health_times.append(time.monotonic() - t0)
        assert c.get("/maps").status_code == 200
        answers = [f.result() for f in futures]
    statuses = [status for status, _, _ in answers]
    assert max(health_times) < 1.0
    assert sorted(set(statuses)) == [429, 504]
    # The bound is the server's (its Server-Timing header): the runaway read would run for hours, so a few seconds
    # past the timeout proves it was cancelled. 45 client threads share this process (and its GIL) with the
    # server, so on a loaded machine the server's own figure reached 2.05 s for a 1 s timeout, and the client-side
    # figure is bounded only loosely.
    assert max(server_s for _, server_s, _ in answers) < timeout_s + 3.0
    assert max(client_s for _, _, client_s in answers) < timeout_s + 8.0


def test_out_of_range_parameter_on_a_remembered_query_is_400(client) -> None:
    q = "RETURN $p AS remembered_x"
    assert client.post("/cypher", json={"query": q, "params": {"p": [[1]]}}).status_code == 200
    r = client.post("/cypher", json={"query": q, "params": {"p": 2**70}})
    assert r.status_code == 400 and "64-bit" in r.json()["detail"]
