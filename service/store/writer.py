"""``MapStore``: the write side of the graph. Schema, maps, per-frame commits, leases, rehydration.

The driver is passed in (``service.runtime.Runtime`` creates the process's one), never created here. Every
statement is a ``cypher/schema/*.cypher`` or ``cypher/store/*.cypher`` file; writes go through
``session.execute_write`` (one managed transaction per frame, retried by the driver on transient errors, safe to
retry because everything ``MERGE``s on deterministic ids or is created after a check in the same transaction).
Reads of a map's content belong to ``service.store.reader.MapReader``; the writer reads only what it needs to
write: a map's spec, its last frame, and the working state a worker resumes from.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
import uuid
from collections.abc import Callable, Sequence
from typing import TypeVar

import numpy as np
from neo4j import Bookmarks, Driver, ManagedTransaction, Record, Session
from neo4j.api import BookmarkManager

import cypher
from service.errors import Conflict, InvalidInput, LeaseHeld, NotFound
from service.ids import ObjectId
from service.records import (
    PREDICATES,
    BestView,
    FrameDelta,
    MapSpec,
    MapState,
    ObjectState,
    Predicate,
    SourceIdentity,
)
from service.store import commit, rows, schema
from service.store.models import CommitResult, Lease, MapDeletion
from service.store.reader import read_last_frame, read_spec

T = TypeVar("T")

SCHEMA_VERSION = schema.SCHEMA_VERSION


class MapStore:
    """The write side of the maps in one Neo4j database.

    Writes run in write transactions (``execute_write``: the leader of a cluster); the few reads run in read
    transactions, after this store's own writes when ``bookmarks`` is given (``Runtime`` gives its manager).

    Args:
        driver: the process's driver, owned by the caller.
        database: the database inside the DBMS.
        bookmarks: the process's bookmark manager (None: each session's own bookmarks only).
    """

    def __init__(
        self, driver: Driver, database: str = "neo4j", *, bookmarks: BookmarkManager | None = None
    ) -> None:
        self._driver = driver
        self._database = database
        self._bookmarks = bookmarks
        self._fault_hook: commit.FaultHook | None = None
        """Tests set it to inject a failure mid-commit (``commit.FaultHook``); None in production."""
        self._specs: dict[str, MapSpec] = {}
        """A map's spec never changes once stored (``ensure_map`` refuses another one), so commits cache it."""
        self._warmed = False
        """Whether ``warm_up`` ran: the server's plan cache is shared, so once per store is enough."""

    @property
    def database(self) -> str:
        return self._database

    # ------------------------------------------------------------------ schema and maps

    def apply_schema(self, embedding_dim: int) -> None:
        """Create the constraints and indexes (idempotent) and record the schema version (``store.schema``)."""
        with self._session() as session:
            schema.apply_schema(session, embedding_dim)

    def ensure_map(self, spec: MapSpec) -> MapSpec:
        """Create the map, or return its stored spec when it exists with the same encoder, dims and voxel size.

        Raises:
            InvalidInput: an empty id (or one with ':') or non-positive dims or voxel size.
            Conflict: the stored spec differs (the message names each difference), or the embedding dimension
                differs from the database's vector index.
        """
        _check_spec(spec)
        dim = self._read(schema.schema_dim)
        if dim is not None and dim != spec.semantic_dim:
            raise Conflict(
                f"map {spec.map_id}: its encoder gives {spec.semantic_dim}-d embeddings but this database's "
                f"vector index has dimension {dim}"
            )
        rec = self._write(lambda tx: _ensure_map(tx, spec))
        stored = rows.map_spec(rec)
        diffs = [
            f"{field} stored {getattr(stored, field)!r}, given {getattr(spec, field)!r}"
            for field in ("encoder", "semantic_dim", "dense_dim", "voxel_size")
            if getattr(stored, field) != getattr(spec, field)
        ]
        if diffs:
            raise Conflict(f"map {spec.map_id} exists with another spec: " + "; ".join(diffs))
        if not self._warmed:
            self.warm_up(spec.map_id)
        return stored

    def warm_up(self, map_id: str) -> None:
        """Have the server compile the three commit statements now, in a transaction that is rolled back.

        The first commit after a server start (or after its plan cache dropped the statements) otherwise pays
        the compilation, 150-400 ms; ``ensure_map`` calls this once per store. Nothing is written: the dry run
        takes the map's write lock for a moment and creates a frame node that the rollback discards.

        Raises:
            NotFound: no such map.
        """
        plan = commit.dry_run_plan(map_id)
        with self._session() as session:
            tx = session.begin_transaction()
            try:
                rec = tx.run(cypher.load("store/commit_begin"), commit=commit.begin_params(plan)).single()
                if rec is None:
                    raise NotFound(f"no map with id {map_id!r}")
                tx.run(cypher.load("store/commit_layers"), commit=commit.layers_params(plan, None)).consume()
                tx.run(
                    cypher.load("store/commit_relations"), commit=commit.relations_params(plan, "")
                ).consume()
            finally:
                tx.rollback()
        self._warmed = True

    def get_map(self, map_id: str) -> MapSpec:
        """The stored spec of a map. Raises NotFound."""
        return self._read(lambda tx: read_spec(tx, map_id)[0])

    def last_frame(self, map_id: str) -> int | None:
        """Index of the last committed frame (None before the first). Raises NotFound."""
        return self._read(lambda tx: read_last_frame(tx, map_id))

    def delete_map(
        self, map_id: str, *, batch: int = 2000, owner: str | None = None, force: bool = False
    ) -> MapDeletion:
        """Delete a map with all its frames, segments and objects, ``batch`` nodes per transaction.

        The deleter first takes the map's writer lease (as ``owner``, default a name of its own), so that a
        live worker is refused (LeaseHeld) rather than deleted under, and no worker writes during the deletion.
        An interrupted deletion leaves a part of the map; running it again deletes the rest. ``force`` deletes
        without the lease (a test's or a benchmark's own map, whatever its writers left).

        Raises:
            InvalidInput: ``batch`` is not a positive integer.
            LeaseHeld: a live writer holds the map.
        """
        if not isinstance(batch, int) or batch < 1:
            raise InvalidInput(f"batch must be a positive integer, got {batch!r}")
        with contextlib.suppress(NotFound):  # no :Map node: delete what a half-done deletion left
            if not force:
                self.acquire_lease(map_id, owner or f"delete@{uuid.uuid4().hex[:8]}", ttl_s=600.0)
        counts: dict[str, int] = {}
        with self._session() as session:
            for layer in ("segments", "versions", "objects", "frames"):
                rec = session.run(
                    cypher.load(f"store/delete_map_{layer}"), map_id=map_id, batch=batch
                ).single()
                counts[layer] = int(rec["deleted"]) if rec is not None else 0
            rec = session.run(cypher.load("store/delete_map_node"), map_id=map_id).single()
        self._specs.pop(map_id, None)
        return MapDeletion(
            map_id=map_id,
            existed=bool(rec and rec["existed"]),
            frames=counts["frames"],
            segments=counts["segments"],
            objects=counts["objects"],
            object_versions=counts["versions"],
        )

    def claim_source(self, map_id: str, source: SourceIdentity) -> SourceIdentity:
        """Record the recording the map is made from (the first time) and check that ``source`` is it.

        Raises:
            NotFound: no such map.
            Conflict: the map was made from another recording (the message names both).
        """
        params = {
            "map_id": map_id,
            "format": source.format,
            "path": source.path,
            "fingerprint": source.fingerprint,
            "intrinsics": list(source.intrinsics),
            "size": list(source.size),
        }
        text = cypher.load("store/claim_source")
        rec = self._write(lambda tx: tx.run(text, params).single())
        if rec is None:
            raise NotFound(f"no map with id {map_id!r}")
        stored = SourceIdentity(
            format=rec["format"],
            path=rec["path"],
            fingerprint=rec["fingerprint"],
            intrinsics=tuple(float(v) for v in rec["intrinsics"]),  # type: ignore[arg-type]
            size=tuple(int(v) for v in rec["size"]),  # type: ignore[arg-type]
        )
        if not stored.same_recording(source):
            raise Conflict(
                f"map {map_id} was made from {stored.describe()}, but this source is {source.describe()}; "
                f"expected the same recording: use another --map-id, or delete the map first "
                f"(ssg maps delete {map_id})"
            )
        return stored

    def index_embeddings(self, map_id: str, limit: int = 1000) -> int:
        """Write the vector index's copy for up to ``limit`` of the map's queued objects; returns how many.

        A commit does not write ``embedding_indexed`` itself: it queues each object whose copy is missing or has
        drifted (label ``:IndexPending``) and this copies the exact embedding of a batch in one transaction, off
        the commit path (``service.store.indexer.EmbeddingIndexer`` calls it from the worker). Until then text
        queries score the queued objects exactly (``api/text_query_index``). Idempotent; writes no map content.

        Raises:
            InvalidInput: ``limit`` is not a positive integer.
        """
        if not isinstance(limit, int) or limit < 1:
            raise InvalidInput(f"limit must be a positive integer, got {limit!r}")
        rec = self._write(
            lambda tx: tx.run(cypher.load("store/index_embeddings"), map_id=map_id, limit=limit).single()
        )
        return int(rec["indexed"]) if rec is not None else 0

    # ------------------------------------------------------------------ commit

    def commit_frame(self, map_id: str, delta: FrameDelta, *, lease_owner: str | None = None) -> CommitResult:
        """Write one frame's change in one managed write transaction.

        Idempotent: the same delta for an already committed (map, frame index) changes nothing and returns
        ``applied=False``. Frame indices must increase but may skip.

        Raises:
            NotFound: no such map (``ensure_map`` first).
            InvalidInput: the delta is malformed (ids of another form, an unknown predicate type, a reference
                to an object that neither the delta nor the map holds, dimensions unlike the map's).
            Conflict: a different delta for a committed index, or an index not after the last committed one.
            LeaseHeld: ``lease_owner`` is given and does not hold the map's live lease.
        """
        spec = self._specs.get(map_id) or self.get_map(map_id)
        self._specs[map_id] = spec
        t0 = time.perf_counter()  # after the spec lookup (a read, once per map): not part of the commit
        plan = commit.plan_commit(map_id, spec, delta)
        t1 = time.perf_counter()
        attempts = [0]
        with self._session() as session:
            result, statements_ms = session.execute_write(self._timed_commit_tx, plan, lease_owner, attempts)
        total_ms = (time.perf_counter() - t0) * 1e3
        plan_ms = (t1 - t0) * 1e3
        return dataclasses.replace(
            result,
            attempts=attempts[0],
            timings_ms=(
                ("plan", plan_ms),
                ("statements", statements_ms),
                ("commit", max(total_ms - plan_ms - statements_ms, 0.0)),
            ),
        )

    def _timed_commit_tx(
        self, tx: ManagedTransaction, plan: commit.CommitPlan, lease_owner: str | None, attempts: list[int]
    ) -> tuple[CommitResult, float]:
        """``commit.commit_tx`` and the time its statements took (of the attempt that committed); counts the
        driver's attempts in ``attempts[0]``."""
        attempts[0] += 1
        t = time.perf_counter()
        result = commit.commit_tx(tx, plan, lease_owner, self._fault_hook)
        return result, (time.perf_counter() - t) * 1e3

    # ------------------------------------------------------------------ rehydration

    def load_state(self, map_id: str) -> MapState:
        """The working state a worker needs to continue the map, from the graph alone.

        Object arrays come back bit-exact (float32 / int32) as they were committed.

        Raises:
            NotFound: no such map.
        """
        m, objs, preds = self._read(lambda tx: _load_state(tx, map_id))
        objects = sorted((rows.object_state(r) for r in objs), key=lambda o: ObjectId.sort_key(o.id))
        predicates = sorted(
            (rows.predicate(r) for r in preds),
            key=lambda p: (ObjectId.sort_key(p.subject), p.predicate, ObjectId.sort_key(p.object)),
        )
        return MapState(
            spec=rows.map_spec(m),
            last_frame=m["last_frame"],
            objects=tuple(objects),
            predicates=tuple(predicates),
            next_object_seq=int(m["next_object_seq"] or 0),
            up=rows.map_up(m),
        )

    def load_recent_state(
        self, map_id: str, since: int
    ) -> tuple[MapState, tuple[str, ...], np.ndarray, np.ndarray]:
        """``load_state`` for a mapper with eviction (``service.mapping.eviction``): only the objects seen at or
        after frame ``since`` and the live predicates with an end among them; of the other alive objects, their
        ids and boxes ((K, 3) float32 lowest and highest corners) as stored.

        Raises:
            NotFound: no such map.
        """
        m, objs, preds, idle = self._read(lambda tx: _load_recent_state(tx, map_id, since))
        state = MapState(
            spec=rows.map_spec(m),
            last_frame=m["last_frame"],
            objects=tuple(
                sorted((rows.object_state(r) for r in objs), key=lambda o: ObjectId.sort_key(o.id))
            ),
            predicates=tuple(
                sorted(
                    (rows.predicate(r) for r in preds),
                    key=lambda p: (ObjectId.sort_key(p.subject), p.predicate, ObjectId.sort_key(p.object)),
                )
            ),
            next_object_seq=int(m["next_object_seq"] or 0),
            up=rows.map_up(m),
        )
        lo = np.array([r["bbox_min"] for r in idle], dtype=np.float32).reshape(-1, 3)
        hi = np.array([r["bbox_max"] for r in idle], dtype=np.float32).reshape(-1, 3)
        return state, tuple(r["id"] for r in idle), lo, hi

    def load_objects(self, map_id: str, ids: Sequence[str]) -> tuple[list[ObjectState], list[Predicate]]:
        """The stored working state of some alive objects (as ``load_state`` gives it) and the live predicates
        with an end among them: what the mapper's eviction reads back (``service.mapping.eviction``).

        Ids of other maps, retired or unknown objects are left out.
        """
        if not ids:
            return [], []
        objs = self._read(lambda tx: _load_objects(tx, map_id, list(ids)))
        seen: dict[tuple[str, str, str], Predicate] = {}
        for r in objs:
            for v in r["predicates"]:
                p = rows.predicate_list(v)
                seen[(p.subject, p.predicate, p.object)] = p
        return [rows.object_state(r) for r in objs], [seen[k] for k in sorted(seen)]

    # ------------------------------------------------------------------ thumbnails

    def keep_thumbnails(self, map_id: str, views: Sequence[BestView], *, lease_owner: str) -> int:
        """Store each object's crop when its view quality beats the kept one; returns how many were written.

        One write transaction, after the frame's commit (a crash between them loses only crops that a later,
        better view replaces). Only the holder of the map's live lease writes: another owner writes nothing.
        """
        if not views:
            return 0
        payload = [
            {"object_id": v.object_id, "jpeg": v.jpeg, "score": float(v.view_score), "frame": v.frame_idx,
             "segment_id": v.segment_id}
            for v in views
        ]  # fmt: skip
        text = cypher.load("store/keep_thumbnails")

        def work(tx: ManagedTransaction) -> int:
            rec = tx.run(text, map_id=map_id, owner=lease_owner, rows=payload).single()
            return int(rec["written"]) if rec is not None else 0

        return self._write(work)

    def thumbnail_scores(self, map_id: str) -> dict[str, float]:
        """The view quality of each kept crop of a map (object id -> score)."""
        text = cypher.load("store/thumbnail_scores")
        return self._read(lambda tx: {r["id"]: float(r["score"]) for r in tx.run(text, map_id=map_id)})

    # ------------------------------------------------------------------ lease

    def acquire_lease(self, map_id: str, owner: str, ttl_s: float = 30.0) -> Lease:
        """Take the map's single-writer lease: free, already ours (renewed), or expired (taken over).

        Raises:
            InvalidInput: empty owner or non-positive ttl.
            NotFound: no such map.
            LeaseHeld: another owner holds a live lease (the message says who and for how long).
        """
        rec = self._lease("lease_acquire", map_id, owner, _ttl_ms(owner, ttl_s))
        if not rec["granted"]:
            left_s = (rec["prev_expires"] - rec["now"]) / 1000
            raise LeaseHeld(
                f"map {map_id}: the writer lease is held by {rec['prev_owner']!r} for "
                f"{left_s:.1f} s more; retry after it expires or is released",
                holder=rec["prev_owner"],
                expires_in_s=left_s,
            )
        prev = rec["prev_owner"]
        taken_over = prev if prev is not None and prev != owner else None
        return Lease(
            map_id=map_id, owner=owner, expires_at_ms=int(rec["expires"]), taken_over_from=taken_over
        )

    def renew_lease(self, map_id: str, owner: str, ttl_s: float = 30.0) -> Lease:
        """Extend the lease this owner holds.

        Raises:
            NotFound: no such map.
            LeaseHeld: this owner does not hold the lease (released, or taken over after it expired).
        """
        rec = self._lease("lease_renew", map_id, owner, _ttl_ms(owner, ttl_s))
        if not rec["granted"]:
            holder = rec["holder"]
            raise LeaseHeld(
                f"map {map_id}: {owner!r} cannot renew the writer lease: "
                + ("nobody holds it (acquire it)" if holder is None else f"it is held by {holder!r}")
            )
        return Lease(map_id=map_id, owner=owner, expires_at_ms=int(rec["expires"]))

    def release_lease(self, map_id: str, owner: str) -> bool:
        """Give the lease back. Returns False when this owner did not hold it (nothing changes then)."""
        return bool(self._lease("lease_release", map_id, owner, None)["released"])

    def _lease(self, statement: str, map_id: str, owner: str, ttl_ms: int | None) -> Record:
        params: dict[str, object] = {"map_id": map_id, "owner": owner}
        if ttl_ms is not None:
            params["ttl_ms"] = ttl_ms
        text = cypher.load(f"store/{statement}")
        rec = self._write(lambda tx: tx.run(text, params).single())
        if rec is None:
            raise NotFound(f"no map with id {map_id!r}")
        return rec

    # ------------------------------------------------------------------ plumbing

    def _session(self) -> Session:
        return self._driver.session(database=self._database, bookmark_manager=self._bookmarks)

    def _read(self, work: Callable[[ManagedTransaction], T]) -> T:
        """A read transaction after this process's own writes, giving no bookmark back: a read's bookmark is
        the database's latest commit, whoever made it, and fed into the manager it would make this worker's
        next commit wait for the other writers' commits in flight (``Runtime.read_session``, the same rule)."""
        if self._bookmarks is None:
            with self._driver.session(database=self._database) as session:
                return session.execute_read(work)
        start = Bookmarks.from_raw_values(self._bookmarks.get_bookmarks())
        with self._driver.session(database=self._database, bookmarks=start) as session:
            return session.execute_read(work)

    def _write(self, work: Callable[[ManagedTransaction], T]) -> T:
        with self._session() as session:
            return session.execute_write(work)


def _check_spec(spec: MapSpec) -> None:
    if not spec.map_id or ":" in spec.map_id:
        raise InvalidInput(f"map id must be a non-empty string without ':', got {spec.map_id!r}")
    if spec.semantic_dim <= 0 or spec.dense_dim <= 0 or not spec.voxel_size > 0:
        raise InvalidInput(
            f"map {spec.map_id}: semantic_dim, dense_dim and voxel_size must be positive, got "
            f"{spec.semantic_dim}, {spec.dense_dim}, {spec.voxel_size}"
        )


def _ensure_map(tx: ManagedTransaction, spec: MapSpec) -> Record:
    rec = tx.run(
        cypher.load("store/ensure_map"),
        map_id=spec.map_id,
        name=spec.name,
        encoder=spec.encoder,
        semantic_dim=spec.semantic_dim,
        dense_dim=spec.dense_dim,
        voxel_size=float(spec.voxel_size),
        schema_version=SCHEMA_VERSION,
    ).single()
    assert rec is not None  # MERGE always returns the map
    return rec


def _load_state(tx: ManagedTransaction, map_id: str) -> tuple[Record, list[Record], list[Record]]:
    _, m = read_spec(tx, map_id)
    objs = list(tx.run(cypher.load("store/load_state_objects"), map_id=map_id))
    preds = list(
        tx.run(cypher.load("store/load_state_predicates"), map_id=map_id, predicate_types=list(PREDICATES))
    )
    return m, objs, preds


def _load_recent_state(
    tx: ManagedTransaction, map_id: str, since: int
) -> tuple[Record, list[Record], list[Record], list[Record]]:
    _, m = read_spec(tx, map_id)
    objs = list(tx.run(cypher.load("store/load_recent_objects"), map_id=map_id, since=since))
    preds = list(
        tx.run(
            cypher.load("store/load_recent_predicates"),
            map_id=map_id,
            since=since,
            predicate_types=list(PREDICATES),
        )
    )
    idle = list(tx.run(cypher.load("store/load_idle_boxes"), map_id=map_id, since=since))
    return m, objs, preds, idle


def _load_objects(tx: ManagedTransaction, map_id: str, ids: list[str]) -> list[Record]:
    return list(
        tx.run(cypher.load("store/load_objects"), map_id=map_id, ids=ids, predicate_types=list(PREDICATES))
    )


def _ttl_ms(owner: str, ttl_s: float) -> int:
    if not owner:
        raise InvalidInput("a lease owner must be a non-empty string")
    if not ttl_s > 0:
        raise InvalidInput(f"lease ttl must be positive seconds, got {ttl_s!r}")
    return max(1, round(ttl_s * 1000))
