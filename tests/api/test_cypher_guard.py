"""The read-only Cypher endpoint: every hostile query is refused or stopped and the graph stays unchanged."""

from __future__ import annotations

import time
import uuid

import pytest
from neo4j import READ_ACCESS

from service.errors import QueryRefused, QueryTimeout
from service.store.cypher_guard import check_lexical, check_plan, explain, run_read, strip_literals
from tests.api.hostile import HOSTILE_QUERIES, RUNAWAY_QUERY


def _fingerprint(driver: object, map_id: str, tag: str) -> dict[str, object]:
    """What any hostile query could have changed: the map's nodes, rels and properties, tagged nodes, schema."""
    with driver.session() as s:  # type: ignore[attr-defined]
        rec = s.run(
            "MATCH (n) WHERE n.map_id = $map_id "
            "OPTIONAL MATCH (n)-[r]-() "
            "WITH collect(DISTINCT n) AS ns, collect(DISTINCT r) AS rs "
            "RETURN size(ns) AS nodes, size(rs) AS rels, "
            "reduce(a = 0, n IN ns | a + size(keys(n))) AS node_props, "
            "reduce(a = 0, r IN rs | a + size(keys(r))) AS rel_props, "
            "[n IN ns WHERE n.pwned IS NOT NULL | n.id] AS pwned",
            map_id=map_id,
        ).single()
        tagged = s.run("MATCH (n) WHERE n.tag = $tag RETURN count(n) AS n", tag=tag).single()["n"]
        labels = sorted(r["label"] for r in s.run("CALL db.labels() YIELD label RETURN label"))
        keys = sorted(
            r["k"] for r in s.run("CALL db.propertyKeys() YIELD propertyKey RETURN propertyKey AS k")
        )
        indexes = sorted(r["name"] for r in s.run("SHOW INDEXES YIELD name RETURN name"))
        constraints = sorted(r["name"] for r in s.run("SHOW CONSTRAINTS YIELD name RETURN name"))
    return {
        **dict(rec),
        "tagged": tagged,
        "hostile_labels": [label for label in labels if label.startswith("Hostile")],
        "hostile_keys": [k for k in keys if k.startswith("hostile")],
        "indexes": indexes,
        "constraints": constraints,
    }


def test_hostile_queries_are_refused_and_graph_unchanged(client, seeded, driver) -> None:
    tag = uuid.uuid4().hex
    before = _fingerprint(driver, seeded.map_id, tag)
    assert before["nodes"] > 0 and before["rels"] > 0
    for q in HOSTILE_QUERIES:
        r = client.post("/cypher", json={"query": q, "params": {"tag": tag, "map_id": seeded.map_id}})
        assert r.status_code == 400, (q, r.status_code, r.text)
        body = r.json()
        assert body["error"] == "QueryRefused" and body["detail"], q
    after = _fingerprint(driver, seeded.map_id, tag)
    assert after == before
    assert after["tagged"] == 0 and after["pwned"] == []
    assert "hostile_guard_idx" not in after["indexes"]


def test_runaway_query_times_out_with_504(client, driver, tmp_path) -> None:
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from tests.api.conftest import make_settings

    app = create_app(make_settings(tmp_path, cypher_timeout_s=1.0), driver=driver)
    with TestClient(app) as c:
        t0 = time.monotonic()
        r = c.post("/cypher", json={"query": RUNAWAY_QUERY})
        elapsed = time.monotonic() - t0
    assert r.status_code == 504, r.text
    assert r.json()["error"] == "QueryTimeout"
    assert elapsed < 10


@pytest.mark.parametrize(
    "query",
    [
        "MATCH (o:Object) WHERE o.map_id = $map_id RETURN o.id AS id ORDER BY id",
        "CALL db.labels() YIELD label RETURN label",
        "SHOW INDEXES YIELD name RETURN name",
        "MATCH (o:Object {map_id: $map_id}) RETURN {create: 1, set: o.n_obs} AS m LIMIT 1",
        "MATCH (start:Object {map_id: $map_id}) RETURN start.id LIMIT 1",
        "MATCH (o:Object {map_id: $map_id}) WHERE o.id CONTAINS 'CREATE' RETURN o",
        "MATCH (o:Object {map_id: $map_id}) RETURN point.distance(o.centroid, point({x: 0, y: 0, z: 0})) AS d",
    ],
)
def test_read_queries_run(client, seeded, query) -> None:
    r = client.post("/cypher", json={"query": query, "params": {"map_id": seeded.map_id}})
    assert r.status_code == 200, r.text
    assert r.json()["truncated"] is False


def test_row_limit_truncates(driver, tmp_path) -> None:
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from tests.api.conftest import make_settings

    app = create_app(make_settings(tmp_path, cypher_row_limit=10), driver=driver)
    with TestClient(app) as c:
        r = c.post("/cypher", json={"query": "UNWIND range(1, 100000) AS i RETURN i"})
        exact = c.post("/cypher", json={"query": "UNWIND range(1, 10) AS i RETURN i"})
    assert r.status_code == 200
    body = r.json()
    assert body["truncated"] is True and body["row_limit"] == 10
    assert body["rows"] == [[i] for i in range(1, 11)]
    assert exact.json()["truncated"] is False and len(exact.json()["rows"]) == 10


def test_neo4j_errors_are_400_with_its_message(client) -> None:
    r = client.post("/cypher", json={"query": "MATCH (n RETURN n"})
    assert r.status_code == 400
    assert "Neo4j refused the query" in r.json()["detail"]
    r = client.post("/cypher", json={"query": "RETURN $missing AS x"})
    assert r.status_code == 400
    r = client.post("/cypher", json={"query": "RETURN $p AS x", "params": {"p": 2**70}})
    assert r.status_code == 400 and "64-bit" in r.json()["detail"]
    r = client.post("/cypher", json={"query": "RETURN 1/0 AS x"})
    assert r.status_code == 400 and "/ by zero" in r.json()["detail"]


def test_lexical_guard_ignores_comments_and_strings() -> None:
    assert strip_literals("RETURN 'CREATE' AS x // DELETE") == "RETURN '' AS x  "
    check_lexical("MATCH (n) WHERE n.name = 'LOAD CSV FROM x' RETURN n /* SET */")
    with pytest.raises(QueryRefused, match="unterminated string"):
        check_lexical("RETURN 'abc")


def test_planner_guard_catches_what_the_lexical_guard_does_not(driver) -> None:
    # Second layer on its own: EXPLAIN of writes, LOAD CSV and write procedures is refused.
    with driver.session(default_access_mode=READ_ACCESS) as s:
        for q in (
            "CREATE (n:Hostile)",
            "LOAD CSV FROM 'file:///etc/passwd' AS l RETURN l",
            "CALL db.createLabel('Hostile')",
        ):
            qt, plan = explain(s, q, {})
            with pytest.raises(QueryRefused):
                check_plan(qt, plan)
        qt, plan = explain(s, "MATCH (n:Object) RETURN n LIMIT 1", {})
        check_plan(qt, plan)


def test_read_mode_stops_a_write_that_passed_both_guards(driver) -> None:
    # Third layer on its own: the READ transaction refuses a write even when no guard looked at it.
    tag = uuid.uuid4().hex
    with (
        driver.session(default_access_mode=READ_ACCESS) as s,
        pytest.raises(Exception, match="read access mode"),
    ):
        s.execute_read(lambda tx: list(tx.run("CREATE (n:Hostile {tag: $tag})", tag=tag)))
    with driver.session() as s:
        assert s.run("MATCH (n {tag: $tag}) RETURN count(n) AS n", tag=tag).single()["n"] == 0


def test_run_read_timeout_raises_query_timeout(driver) -> None:
    with driver.session(default_access_mode=READ_ACCESS) as s, pytest.raises(QueryTimeout):
        run_read(s, RUNAWAY_QUERY, {}, timeout_s=0.5, row_limit=10)


def test_explain_verdict_is_remembered_per_query_text(driver, monkeypatch) -> None:
    from service.store import cypher_guard

    calls: list[str] = []
    real = cypher_guard.explain

    def counting(session, query, params, **kw):
        calls.append(query)
        return real(session, query, params, **kw)

    monkeypatch.setattr(cypher_guard, "explain", counting)
    monkeypatch.setattr(cypher_guard, "_VERDICTS", cypher_guard._ReadOnlyVerdicts(capacity=1))
    q = f"RETURN $x AS x, '{uuid.uuid4().hex}' AS tag"
    with driver.session(default_access_mode=READ_ACCESS) as s:
        assert run_read(s, q, {"x": 1}, timeout_s=5, row_limit=10).rows[0][0] == 1
        assert run_read(s, q, {"x": 2}, timeout_s=5, row_limit=10).rows[0][0] == 2
        assert calls == [q]
        run_read(s, "RETURN 1 AS y", {}, timeout_s=5, row_limit=10)  # evicts q (capacity 1)
        run_read(s, q, {"x": 3}, timeout_s=5, row_limit=10)
        assert calls == [q, "RETURN 1 AS y", q]
        # A refused query is never remembered: it is refused again.
        for _ in range(2):
            with pytest.raises(QueryRefused):
                run_read(s, "LOAD CSV FROM 'file:///x' AS l RETURN l", {}, timeout_s=5, row_limit=10)
