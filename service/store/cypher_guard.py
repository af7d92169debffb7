"""Read-only Cypher for LLM agents: a lexical guard, a planner guard, and bounded execution.

A query runs only when all three layers agree:

1. the **lexical guard** (:func:`check_lexical`) reads the query with comments and string literals blanked out
   and refuses write clauses, ``LOAD CSV``, ``CALL {...} IN TRANSACTIONS``, ``USE``, admin commands, query
   options, several statements, backslash escapes outside strings, procedures outside :data:`ALLOWED_PROCEDURES`
   and namespaced functions outside :data:`ALLOWED_FUNCTION_NAMESPACES`;
2. the **planner guard** (:func:`check_plan`) runs ``EXPLAIN`` and refuses anything whose summary's
   ``query_type`` is not ``"r"`` or whose plan holds an operator outside the read set (``LOAD CSV`` is planned
   as a read, so the query type alone is not enough);
3. **execution** (:func:`run_read`) happens in a READ access-mode managed transaction with a server-side timeout,
   streaming rows and stopping at the row limit, so even a query that slipped past both guards cannot write.
"""

from __future__ import annotations

import base64
import json
import re
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from typing import Any

from neo4j import Session, unit_of_work
from neo4j.exceptions import Neo4jError

from service.errors import AnswerTooLarge, Overloaded, QueryRefused, QueryTimeout

ALLOWED_PROCEDURES: frozenset[str] = frozenset(
    {
        "db.index.vector.queryNodes",
        "db.labels",
        "db.relationshipTypes",
        "db.propertyKeys",
        "db.schema.visualization",
        "db.schema.nodeTypeProperties",
        "db.schema.relTypeProperties",
    }
)
"""Procedures an agent may ``CALL``: the vector index query and schema introspection, all read-only."""

ALLOWED_FUNCTION_NAMESPACES: tuple[str, ...] = (
    "point.",
    "vector.similarity.",
    "date.",
    "datetime.",
    "localdatetime.",
    "localtime.",
    "time.",
    "duration.",
)
"""Prefixes of namespaced functions that are pure computations (no file, network or database admin access)."""

_WRITE_KEYWORDS = (
    "CREATE",
    "MERGE",
    "DELETE",
    "DETACH",
    "SET",
    "REMOVE",
    "DROP",
    "FOREACH",
    "GRANT",
    "DENY",
    "REVOKE",
    "ALTER",
    "RENAME",
    "USE",
    "EXPLAIN",
    "PROFILE",
    "CYPHER",
)
_ADMIN_PHRASES = re.compile(
    r"\b(?:START|STOP)\s+DATABASE\b|\bTERMINATE\s+TRANSACTIONS?\b|\b(?:ENABLE|DEALLOCATE|REALLOCATE)\s+"
    r"(?:SERVER|DATABASES?)\b"
)
_SHOW_ALLOWED = re.compile(
    r"^SHOW\s+(?:(?:ALL|RANGE|TEXT|POINT|VECTOR|FULLTEXT|LOOKUP)\s+)?(?:INDEX|INDEXES|CONSTRAINT|CONSTRAINTS)\b"
)
_READ_OPERATORS_DENIED = ("LoadCSV", "Transaction", "Create", "Merge", "Delete", "Set", "Remove", "Foreach")
_ALLOWED_SHOW_OPERATORS = ("ShowIndexes", "ShowConstraints")
_IDENT = r"(?:[A-Za-z_][A-Za-z0-9_]*|`[^`]*`)"
_NAME = rf"{_IDENT}(?:\s*\.\s*{_IDENT})*"
_CALL_PROC = re.compile(rf"\bCALL\s+({_NAME})", re.IGNORECASE)
_FUNCTION = re.compile(rf"(?<![\w.`$])({_IDENT}(?:\s*\.\s*{_IDENT})+)\s*\(")
_KEYWORD = re.compile(r"(?<![\w.`$:])([A-Za-z_][A-Za-z0-9_]*)(?![\w`])")
_LINE_END = re.compile("[\n\r\u0085\u2028\u2029]")
"""Line terminators that end a ``//`` comment in Neo4j's lexer (and a few more: ending early is the safe side)."""
_NESTING_WORD = re.compile(r"(?<![\w.`$])(CASE|END)(?![\w`])", re.IGNORECASE)

MAX_QUERY_CHARS = 10_000
"""Longest query text the guard lets through (Neo4j's planner time grows with the pattern count)."""
MAX_NESTING = 32
"""Deepest nesting of ``( [ {`` and ``CASE`` the guard lets through (Neo4j's parser recurses on each level)."""
MAX_VECTOR_K = 1000
"""Largest ``k`` of ``db.index.vector.queryNodes`` (a huge k makes Neo4j allocate k results up front)."""


def strip_literals(query: str) -> str:
    """The query with comments removed and string literals and quoted names replaced by blanks.

    Raises:
        QueryRefused: an unterminated string, quoted name or comment.
    """
    out: list[str] = []
    i, n = 0, len(query)
    while i < n:
        c = query[i]
        if c == "/" and query.startswith("//", i):
            # Neo4j ends a line comment at any line terminator, not only at \n.
            m = _LINE_END.search(query, i)
            i = n if m is None else m.start()
            out.append(" ")
        elif c == "/" and query.startswith("/*", i):
            j = query.find("*/", i + 2)
            if j < 0:
                raise QueryRefused("unterminated /* comment; expected every /* to be closed by */")
            i = j + 2
            out.append(" ")
        elif c in "'\"":
            j = i + 1
            while j < n and query[j] != c:
                j += 2 if query[j] == "\\" else 1
            if j >= n:
                raise QueryRefused(
                    f"unterminated string literal starting at offset {i}; expected a closing {c}"
                )
            out.append("''")
            i = j + 1
        elif c == "`":
            j = query.find("`", i + 1)
            if j < 0:
                raise QueryRefused(f"unterminated `quoted name` starting at offset {i}")
            # Keep quoted names as a neutral identifier so that `db`.`labels` still reads as a dotted name.
            name = query[i + 1 : j]
            # Spaces around it so that a keyword written directly after a quoted name (`x`CREATE) stays visible.
            out.append(" `" + re.sub(r"[^A-Za-z0-9_.]", "_", name) + "` ")
            i = j + 1
        else:
            out.append(c)
            i += 1
    return "".join(out)


def _dotted(name: str) -> str:
    return ".".join(part.strip().strip("`") for part in name.split("."))


def nesting_depth(code: str) -> int:
    """The deepest nesting of brackets and ``CASE ... END`` in ``code`` (comments and literals stripped)."""
    depth = best = 0
    words = {m.start(): m.group(1).upper() for m in _NESTING_WORD.finditer(code)}
    for i, c in enumerate(code):
        word = words.get(i)
        if c in "([{" or word == "CASE":
            depth += 1
            best = max(best, depth)
        elif c in ")]}" or word == "END":
            depth = max(0, depth - 1)
    return best


def _top_level_args(code: str, start: int) -> list[str]:
    """The comma-separated arguments of a call whose ``(`` ends just before ``start``."""
    args: list[str] = []
    depth, begin = 0, start
    for i in range(start, len(code)):
        c = code[i]
        if c in "([{":
            depth += 1
        elif c in ")]}":
            if depth == 0:
                args.append(code[begin:i].strip())
                return args
            depth -= 1
        elif c == "," and depth == 0:
            args.append(code[begin:i].strip())
            begin = i + 1
    args.append(code[begin:].strip())
    return args


def check_procedure_args(code: str, params: Mapping[str, Any]) -> None:
    """Refuse procedure arguments that would make Neo4j allocate without bound (the vector query's ``k``).

    Raises:
        QueryRefused: ``k`` is not an integer literal or parameter in ``1..MAX_VECTOR_K``.
    """
    for match in _FUNCTION.finditer(code):
        if _dotted(match.group(1)).lower() != "db.index.vector.querynodes":
            continue
        args = _top_level_args(code, match.end())
        arg = args[1] if len(args) > 1 else ""
        value: Any
        if re.fullmatch(r"\d+", arg):
            value = int(arg)
        elif re.fullmatch(r"\$\s*[A-Za-z_][A-Za-z0-9_]*", arg):
            value = params.get(arg[1:].strip())
        else:
            raise QueryRefused(
                f"db.index.vector.queryNodes: k must be an integer literal or a $parameter, got {arg[:40]!r}"
            )
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_VECTOR_K:
            raise QueryRefused(
                f"db.index.vector.queryNodes: k must be an integer in 1..{MAX_VECTOR_K}, got {value!r}"
            )


def check_lexical(query: str, params: Mapping[str, Any] | None = None) -> None:
    """Refuse queries that are not plain read queries, or too large or deep to parse safely, by their text.

    Raises:
        QueryRefused: with what was found and what is allowed.
    """
    if not query.strip():
        raise QueryRefused("empty query; expected one read-only Cypher statement")
    if len(query) > MAX_QUERY_CHARS:
        raise QueryRefused(
            f"the query is {len(query)} characters long; expected at most {MAX_QUERY_CHARS} "
            "(pass data as $parameters, not in the text)"
        )
    code = strip_literals(query)
    depth = nesting_depth(code)
    if depth > MAX_NESTING:
        raise QueryRefused(
            f"the query nests brackets or CASE {depth} levels deep; expected at most {MAX_NESTING}"
        )
    check_procedure_args(code, params or {})
    if "\\" in code:
        raise QueryRefused(
            "backslash escapes outside string literals are refused; write names and keywords plainly"
        )
    if any(ord(ch) > 127 and not ch.isspace() for ch in code):
        raise QueryRefused(
            "non-ASCII characters outside string literals and `quoted names` are refused; keywords and names must be ASCII"
        )
    body = code.strip()
    if ";" in body.rstrip(";").rstrip():
        raise QueryRefused("several statements in one request are refused; expected exactly one statement")
    upper = re.sub(r"\s+", " ", body.upper())
    if re.search(r"\bLOAD\s+CSV\b", upper):
        raise QueryRefused("LOAD CSV is refused: the query service never reads files or URLs")
    if re.search(r"\bIN\s+(?:\d+\s+)?(?:CONCURRENT\s+)?TRANSACTIONS\b", upper):
        raise QueryRefused("CALL {...} IN TRANSACTIONS is refused; expected a single read transaction")
    if re.search(r"\bPERIODIC\s+COMMIT\b", upper):
        raise QueryRefused("USING PERIODIC COMMIT is refused; expected a single read transaction")
    if _ADMIN_PHRASES.search(upper):
        raise QueryRefused("administration commands are refused; expected a read-only query")
    for match in _KEYWORD.finditer(code):
        word = match.group(1).upper()
        # A word directly followed by ':' is a map key ({create: 1}), not a clause.
        if code[match.end() :].lstrip().startswith(":"):
            continue
        if word in _WRITE_KEYWORDS:
            raise QueryRefused(
                f"{word} is refused: only read queries (MATCH, OPTIONAL MATCH, WITH, UNWIND, RETURN, "
                "CALL of allowed procedures, read-only subqueries) may run"
            )
        if word == "SHOW" and not _SHOW_ALLOWED.match(upper[upper.find("SHOW") :]):
            raise QueryRefused(
                "only SHOW INDEXES and SHOW CONSTRAINTS are allowed; see GET /schema for the model"
            )
    procedure_starts: set[int] = set()
    for match in _CALL_PROC.finditer(code):
        name = _dotted(match.group(1))
        procedure_starts.add(match.start(1))
        if name not in ALLOWED_PROCEDURES:
            raise QueryRefused(
                f"procedure {name} is not allowed; expected one of {', '.join(sorted(ALLOWED_PROCEDURES))}"
            )
    for match in _FUNCTION.finditer(code):
        if match.start(1) in procedure_starts:
            continue
        name = _dotted(match.group(1))
        if not name.startswith(ALLOWED_FUNCTION_NAMESPACES):
            raise QueryRefused(
                f"function {name} is not allowed; namespaced functions must start with one of "
                f"{', '.join(ALLOWED_FUNCTION_NAMESPACES)} (plain built-in functions are fine)"
            )


def _walk_plan(plan: Mapping[str, Any]) -> list[tuple[str, str]]:
    ops: list[tuple[str, str]] = []
    stack = [plan]
    while stack:
        node = stack.pop()
        op = str(node.get("operatorType", "")).split("@")[0]
        details = str((node.get("args") or {}).get("Details", ""))
        ops.append((op, details))
        stack.extend(node.get("children") or [])
    return ops


def check_plan(query_type: str | None, plan: Mapping[str, Any] | None) -> None:
    """Refuse a query whose ``EXPLAIN`` summary is not a pure read.

    Raises:
        QueryRefused: the query type is not ``"r"`` or the plan holds a forbidden operator.
    """
    if query_type != "r":
        kinds = {"w": "a write", "rw": "a read-write", "s": "a schema or admin"}
        raise QueryRefused(
            f"EXPLAIN reports {kinds.get(query_type or '', repr(query_type))} query; expected a read-only query (type 'r')"
        )
    for op, details in _walk_plan(plan or {}):
        if op.startswith(_READ_OPERATORS_DENIED):
            raise QueryRefused(f"the plan holds a {op} operator; expected read operators only")
        if op.startswith("Show") and op not in _ALLOWED_SHOW_OPERATORS:
            raise QueryRefused(f"the plan holds {op}; only SHOW INDEXES and SHOW CONSTRAINTS are allowed")
        if op == "ProcedureCall":
            name = details.split("(", 1)[0].strip()
            if name not in ALLOWED_PROCEDURES:
                raise QueryRefused(
                    f"the plan calls procedure {name}; expected one of {sorted(ALLOWED_PROCEDURES)}"
                )
        if op.startswith("AdministrationCommand") or op.startswith("SystemProcedure"):
            raise QueryRefused("administration commands are refused; expected a read-only query")


class _ReadOnlyVerdicts:
    """Query texts that EXPLAIN already found read-only, so that a repeated query costs one round trip.

    Parameters cannot change a query's clauses, procedures or operators, so the verdict holds for the text.
    Bounded (least recently used first out) and shared by the threads of the process.
    """

    def __init__(self, capacity: int = 2048) -> None:
        self.capacity = capacity
        self._texts: OrderedDict[str, None] = OrderedDict()
        self._lock = threading.Lock()

    def known_read_only(self, query: str) -> bool:
        with self._lock:
            if query in self._texts:
                self._texts.move_to_end(query)
                return True
            return False

    def remember(self, query: str) -> None:
        with self._lock:
            self._texts[query] = None
            self._texts.move_to_end(query)
            while len(self._texts) > self.capacity:
                self._texts.popitem(last=False)


_VERDICTS = _ReadOnlyVerdicts()


@dataclass(frozen=True)
class CypherResult:
    """Rows of a read-only query, JSON-ready, cut at the row limit."""

    columns: list[str]
    rows: list[list[Any]]
    truncated: bool
    """True when the query had more rows than the limit; only the first ``limit`` are returned."""


class _RowLimitReached(Exception):
    """Raised inside the unit of work to stop streaming; the transaction rolls back without pulling the rest."""

    def __init__(self, columns: list[str], rows: list[list[Any]]) -> None:
        super().__init__("row limit reached")
        self.columns = columns
        self.rows = rows


def to_json(value: Any) -> Any:
    """Convert a driver value (nodes, relationships, paths, points, temporal values, bytes) to JSON types."""
    from neo4j.graph import Node, Path, Relationship
    from neo4j.spatial import Point

    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, Node):
        return {
            "element_id": value.element_id,
            "labels": sorted(value.labels),
            "properties": {k: to_json(v) for k, v in value.items()},
        }
    if isinstance(value, Relationship):
        return {
            "element_id": value.element_id,
            "type": value.type,
            "start": value.start_node.element_id if value.start_node is not None else None,
            "end": value.end_node.element_id if value.end_node is not None else None,
            "properties": {k: to_json(v) for k, v in value.items()},
        }
    if isinstance(value, Path):
        return {
            "nodes": [to_json(n) for n in value.nodes],
            "relationships": [to_json(r) for r in value.relationships],
        }
    if isinstance(value, Point):
        coords = list(value)
        out: dict[str, Any] = {"srid": value.srid, "x": coords[0], "y": coords[1]}
        if len(coords) > 2:
            out["z"] = coords[2]
        return out
    if isinstance(value, bytes | bytearray):
        # Packed arrays (voxels, dense features) are returned as base64 so that nothing is lost.
        return {"base64": base64.b64encode(bytes(value)).decode("ascii"), "n_bytes": len(value)}
    if isinstance(value, Mapping):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_json(v) for v in value]
    if hasattr(value, "iso_format"):
        return value.iso_format()
    return str(value)


def explain(
    session: Session, query: str, params: Mapping[str, Any], *, timeout_s: float | None = None
) -> tuple[str | None, Mapping[str, Any] | None]:
    """The query type and plan that ``EXPLAIN`` reports, in a READ transaction (nothing executes).

    ``timeout_s`` is the server-side transaction timeout of the EXPLAIN (planning a long pattern chain takes time).

    Raises:
        QueryRefused: Neo4j cannot plan the query (syntax error, unknown function), with Neo4j's message.
        QueryTimeout: planning ran past ``timeout_s``.
    """

    @unit_of_work(timeout=timeout_s)
    def work(tx: Any) -> tuple[str | None, Mapping[str, Any] | None]:
        summary = tx.run("EXPLAIN " + query, dict(params)).consume()
        return summary.query_type, summary.plan

    try:
        return session.execute_read(work)
    except Neo4jError as exc:
        if _timed_out(exc):
            raise QueryTimeout(
                f"planning the query ran past its {timeout_s:g} s limit; expected a shorter query"
            ) from exc
        raise QueryRefused(f"Neo4j refused the query: {exc.message or exc}") from exc
    except (ValueError, OverflowError, TypeError) as exc:
        # The driver cannot encode a parameter (an integer beyond 64 bits, for instance).
        raise QueryRefused(
            f"a parameter cannot be sent to Neo4j: {exc}; expected JSON values within 64-bit range"
        ) from exc


def _timed_out(exc: Neo4jError) -> bool:
    code = exc.code or ""
    return "TransactionTimedOut" in code or "Terminated" in code


def run_read(
    session: Session,
    query: str,
    params: Mapping[str, Any],
    *,
    timeout_s: float,
    row_limit: int,
    max_bytes: int = 16_000_000,
) -> CypherResult:
    """Guard, then run ``query`` in a READ transaction with a timeout, returning at most ``row_limit`` rows.

    The EXPLAIN and the run each carry the server-side transaction timeout ``timeout_s``; fetching stops when the
    JSON of the rows fetched so far passes ``max_bytes`` (the transaction rolls back without pulling the rest).

    Raises:
        QueryRefused: a guard refused the query, or Neo4j reported an error (its message is kept).
        AnswerTooLarge: the answer passed ``max_bytes``.
        QueryTimeout: the query ran past ``timeout_s`` and the server stopped it.
    """
    check_lexical(query, params)
    if not _VERDICTS.known_read_only(query):
        query_type, plan = explain(session, query, params, timeout_s=timeout_s)
        check_plan(query_type, plan)
        _VERDICTS.remember(query)

    @unit_of_work(timeout=timeout_s)
    def work(tx: Any) -> CypherResult:
        result = tx.run(query, dict(params))
        columns = list(result.keys())
        rows: list[list[Any]] = []
        n_bytes = 0
        for record in result:
            if len(rows) >= row_limit:
                raise _RowLimitReached(columns, rows)
            row = [to_json(v) for v in record.values()]
            n_bytes += len(json.dumps(row, default=str))
            if n_bytes > max_bytes:
                raise AnswerTooLarge(
                    f"the answer passed {max_bytes:,} bytes at row {len(rows) + 1}; fetching stopped and no rows "
                    "are returned; expected a smaller answer (add LIMIT, return fewer or smaller properties)"
                )
            rows.append(row)
        return CypherResult(columns=columns, rows=rows, truncated=False)

    try:
        return session.execute_read(work)
    except _RowLimitReached as stop:
        return CypherResult(columns=stop.columns, rows=stop.rows, truncated=True)
    except (ValueError, OverflowError, TypeError) as exc:
        # A parameter the driver cannot encode, on a query text whose verdict was remembered (no EXPLAIN ran).
        raise QueryRefused(
            f"a parameter cannot be sent to Neo4j: {exc}; expected JSON values within 64-bit range"
        ) from exc
    except Neo4jError as exc:
        if _timed_out(exc):
            raise QueryTimeout(
                f"the query ran past its {timeout_s:g} s limit and was stopped; expected a query that finishes "
                "in time (add LIMIT, filter on map_id, use indexes)"
            ) from exc
        raise QueryRefused(f"Neo4j refused the query: {exc.message or exc}") from exc


class CypherGate:
    """At most ``max_concurrent`` agents' queries at once, each answered by its deadline, on threads of its own.

    A query runs on one of the gate's threads in a session of its own; the caller waits ``deadline_s`` at most
    and then gets :class:`QueryTimeout` even if Neo4j has not answered (a parser or planner that never returns).
    A slot is freed only when its query really ends (the server-side transaction timeout stops it), so a flood of
    hostile queries holds ``max_concurrent`` slots at most and every caller beyond them gets :class:`Overloaded`
    at once: the API's other endpoints keep their threads and their Neo4j connections.

    Args:
        open_session: opens the READ session a query runs in (closed when the query ends).
        max_concurrent: queries running at once at most.
    """

    def __init__(self, open_session: Callable[[], Session], max_concurrent: int = 4) -> None:
        self._open_session = open_session
        self.max_concurrent = max_concurrent
        self._slots = threading.BoundedSemaphore(max_concurrent)
        self._pool = ThreadPoolExecutor(max_workers=max_concurrent, thread_name_prefix="cypher")
        self._running = 0
        self._count_lock = threading.Lock()

    def running(self) -> int:
        """Queries holding a slot now (abandoned ones included until they end)."""
        with self._count_lock:
            return self._running

    def run(
        self,
        query: str,
        params: Mapping[str, Any],
        *,
        timeout_s: float,
        row_limit: int,
        max_bytes: int,
        deadline_s: float | None = None,
    ) -> CypherResult:
        """:func:`run_read` under the gate; the answer comes by ``deadline_s`` (default ``timeout_s + 0.25``).

        Raises:
            Overloaded: ``max_concurrent`` queries are running.
            QueryTimeout: no answer by the deadline.
            QueryRefused, AnswerTooLarge: as :func:`run_read`.
        """
        if not self._slots.acquire(blocking=False):
            raise Overloaded(
                f"{self.max_concurrent} Cypher queries are already running; retry in a moment",
                retry_after_s=1.0,
            )

        with self._count_lock:
            self._running += 1

        def job() -> CypherResult:
            try:
                with self._open_session() as session:
                    return run_read(
                        session, query, params, timeout_s=timeout_s, row_limit=row_limit, max_bytes=max_bytes
                    )
            finally:
                with self._count_lock:
                    self._running -= 1
                self._slots.release()

        try:
            future = self._pool.submit(job)
        except BaseException:
            with self._count_lock:
                self._running -= 1
            self._slots.release()
            raise
        wait_s = timeout_s + 0.25 if deadline_s is None else deadline_s
        try:
            return future.result(timeout=wait_s)
        except FutureTimeout as exc:
            raise QueryTimeout(
                f"no answer within {wait_s:g} s (guard, EXPLAIN, run and fetch together); the query was "
                "abandoned and the server stops it at its transaction timeout"
            ) from exc

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
