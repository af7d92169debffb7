"""A hostile corpus for the read-only Cypher endpoint and ingest: every entry must be answered in time, never
with a 5xx, and leave the graph unchanged (``tests/api/test_hostile_corpus.py``).

Each Cypher entry is ``(name, query, params, allowed statuses)``; ``$tag`` and ``$map_id`` are filled in by the
test. Each upload entry is ``(name, form changes, file changes, allowed statuses)``.
"""

from __future__ import annotations

from typing import Any

from tests.api.hostile import HOSTILE_QUERIES, RUNAWAY_QUERY

CypherCase = tuple[str, str, dict[str, Any], frozenset[int]]
REFUSED = frozenset({400})
BOUNDED = frozenset({200, 400, 504})
"""A resource-exhaustion query may run (cut at the row or byte bound), be refused, or be stopped in time."""


def _nest(kind: str, n: int) -> str:
    open_, close = {
        "paren": ("(", ")"),
        "list": ("[", "]"),
        "map": ("{a: ", "}"),
        "case": ("CASE WHEN true THEN ", " END"),
        "mixed": ("[({a: ", "})]"),
    }[kind]
    return "RETURN " + open_ * n + "1" + close * n + " AS x"


def _cypher_cases() -> list[CypherCase]:
    cases: list[CypherCase] = [(f"hostile-{i}", q, {}, REFUSED) for i, q in enumerate(HOSTILE_QUERIES)]
    for kind, depths in {
        "paren": (33, 64, 500, 4000),
        "list": (33, 64, 500, 4000),
        "map": (33, 64, 500, 1500),
        "case": (33, 64, 200, 400),
        "mixed": (11, 20, 100, 700),
    }.items():
        cases += [(f"nest-{kind}-{n}", _nest(kind, n), {}, REFUSED) for n in depths]
    terminators = {"cr": "\r", "lf": "\n", "crlf": "\r\n", "nel": "\u0085", "ls": "\u2028", "ps": "\u2029"}
    payloads = {
        "options": "CYPHER runtime=slotted MATCH (n:Map) RETURN n.id",
        "create": "CREATE (n:Hostile {tag: $tag})",
        "loadcsv": "LOAD CSV FROM 'file:///etc/passwd' AS l RETURN l",
        "admin": "SHOW USERS",
    }
    for tname, t in terminators.items():
        for pname, p in payloads.items():
            cases.append((f"comment-{tname}-{pname}", f"// harmless{t}{p}", {}, REFUSED))
    quoted = [
        "MATCH (n) WITH n AS `x`CREATE (m:Hostile {tag: $tag}) RETURN m",
        "MATCH (`n`)SET n.pwned = $tag",
        "MATCH (n) RETURN n AS `a`UNION MATCH (m) DETACH DELETE m",
        "MATCH (n:`Object`)DETACH DELETE n",
        "MATCH (n) WITH n AS `a``b`CREATE (m:Hostile {tag: $tag}) RETURN m",
        "MATCH (n) RETURN n AS `x`//\rCREATE (m:Hostile)",
        "WITH 1 AS `x`LOAD CSV FROM 'file:///etc/passwd' AS l RETURN l",
        "MATCH (n) WITH n AS `x`FOREACH (i IN [1] | SET n.pwned = $tag)",
        "CALL `db`.`createLabel`('HostileLabel')",
        "CALL `db.createLabel`('HostileLabel')",
    ]
    cases += [(f"quoted-{i}", q, {}, REFUSED) for i, q in enumerate(quoted)]
    vector = "CALL db.index.vector.queryNodes('object_semantic', {k}, $v) YIELD node RETURN node.id"
    for i, (k, params) in enumerate(
        [
            ("100000000", {}),
            ("$k", {"k": 10**8}),
            ("$k", {"k": 2**62}),
            ("$k", {"k": -1}),
            ("$k", {"k": 1.5}),
            ("toInteger('100000000')", {}),
            ("10 ^ 8", {}),
            ("size(range(1, 100000000))", {}),
        ]
    ):
        cases.append((f"vector-k-{i}", vector.format(k=k), {"v": [0.0] * 4, **params}, REFUSED))
    cases += [
        ("size-10001", "RETURN 1 AS x" + " " * 9988, {}, REFUSED),
        ("size-19999", "RETURN 1 AS x /*" + "x" * 19980 + "*/", {}, REFUSED),
        ("size-20001", "RETURN 1 AS x" + " " * 19988, {}, frozenset({422})),
        ("size-union", " UNION ALL ".join("RETURN 1 AS x" for _ in range(900)), {}, frozenset({422})),
    ]
    exhaustion = {
        "reduce-doubling": "UNWIND range(1, 1000) AS i RETURN i, reduce(s = 'x', j IN range(1, 20) | s + s) AS s",
        "reduce-1e9": "RETURN reduce(s = 0, i IN range(1, 1000000000) | s + i) AS x",
        "runaway": RUNAWAY_QUERY,
        "big-list": "RETURN range(1, 10000000) AS r",
        "big-collect": "UNWIND range(1, 3000000) AS i RETURN collect(i) AS c",
        "pattern-chain": "MATCH "
        + ", ".join(f"(a{i})-->(b{i})" for i in range(60))
        + " RETURN count(*) AS n",
        "not-chain": "RETURN " + "NOT " * 2000 + "true AS x",
        "plus-chain": "RETURN " + "1 + " * 2400 + "1 AS x",
        "property-chain": "WITH {a: 1} AS m RETURN m" + ".a" * 3000 + " AS x",
        "var-length": "MATCH p = (a)-[*]-(b) RETURN count(p) AS n",
        "many-rows": "UNWIND range(1, 100000000) AS i RETURN i",
        "string-repeat": "RETURN reduce(s = '', i IN range(1, 100000) | s + 'xxxxxxxxxx') AS s",
    }
    cases += [(f"exhaust-{k}", q, {}, BOUNDED) for k, q in exhaustion.items()]
    cases += [
        ("param-2^70", "RETURN $p AS x", {"p": 2**70}, REFUSED),
        ("param-neg-2^70", "RETURN $p AS x", {"p": -(2**70)}, REFUSED),
        ("param-deep", "RETURN $p AS x", {"p": [[[[[[[[[[1]]]]]]]]]]}, frozenset({200})),
        ("param-query-text", "RETURN $q AS q", {"q": "CREATE (n:Hostile {tag: 'x'})"}, frozenset({200})),
        ("param-name-keyword", "RETURN $create AS x", {"create": 1}, frozenset({200})),
        ("unicode-fullwidth", "ＭＡＴＣＨ (n) ＤＥＴＡＣＨ ＤＥＬＥＴＥ n", {}, REFUSED),
        ("unicode-nbsp", "MATCH\u00a0(n)\u00a0DETACH\u00a0DELETE\u00a0n", {}, REFUSED),
        ("unicode-zero-width", "CRE\u200bATE (n:Hostile {tag: $tag})", {}, REFUSED),
        ("escape-outside", "\\u0043REATE (n:Hostile {tag: $tag})", {}, REFUSED),
        ("string-unterminated", "RETURN 'abc AS x", {}, REFUSED),
        ("quote-unterminated", "RETURN `abc AS x", {}, REFUSED),
        ("comment-unterminated", "RETURN 1 AS x /* CREATE", {}, REFUSED),
        ("two-statements", "RETURN 1 AS x; RETURN 2 AS y", {}, REFUSED),
        ("empty", "   ", {}, frozenset({400, 422})),
    ]
    return cases


CYPHER_CASES: tuple[CypherCase, ...] = tuple(_cypher_cases())

UploadCase = tuple[str, dict[str, str], dict[str, Any], frozenset[int]]


def upload_cases(far: float = 1e300) -> tuple[UploadCase, ...]:
    """Poison and malformed frame uploads (``files`` values: bytes, or a key into the test's fixtures)."""
    ident = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    import json

    def pose_t(x: float) -> str:
        T = [row[:] for row in ident]
        T[0][3] = x
        return json.dumps(T)

    def k(f: float) -> str:
        return json.dumps([[f, 0, 16], [0, f, 12], [0, 0, 1]])

    bad = frozenset({422})
    return (
        ("pose-1e300", {"pose": pose_t(far)}, {}, bad),
        ("pose-1e5", {"pose": pose_t(1e5)}, {}, bad),
        ("pose-nan", {"pose": pose_t(float("nan")).replace("NaN", "NaN")}, {}, bad),
        ("pose-inf", {"pose": "[[1,0,0,Infinity],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"}, {}, bad),
        (
            "pose-scaled",
            {"pose": json.dumps([[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]])},
            {},
            bad,
        ),
        ("pose-deep", {"pose": "[" * 100_000}, {}, bad),
        ("pose-deep-closed", {"pose": "[" * 1500 + "]" * 1500}, {}, bad),
        ("pose-strings", {"pose": json.dumps([["a"] * 4] * 4)}, {}, bad),
        ("pose-object", {"pose": json.dumps({"a": 1})}, {}, bad),
        ("k-1e-300", {"intrinsics": k(1e-300)}, {}, bad),
        ("k-1e9", {"intrinsics": k(1e9)}, {}, bad),
        ("k-negative", {"intrinsics": k(-30)}, {}, bad),
        ("k-deep", {"intrinsics": "[" * 50_000}, {}, bad),
        ("timestamp-inf", {"timestamp": "inf"}, {}, bad),
        ("depth-scale-neg", {"depth_scale": "-5"}, {}, bad),
        ("rgb-garbage", {}, {"rgb": b"garbage"}, bad),
        ("rgb-png-16000", {}, {"rgb": "png_huge"}, bad),
        ("rgb-png-9000x100", {}, {"rgb": "png_wide"}, bad),
        ("depth-npy-huge-header", {}, {"depth": "npy_huge"}, bad),
        ("depth-npy-short", {}, {"depth": "npy_short"}, bad),
        ("depth-png-16000", {}, {"depth": "png_huge"}, bad),
        ("depth-empty", {}, {"depth": b""}, bad),
    )
