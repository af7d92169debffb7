"""``MapStore``: the one door to the graph. Per-frame transactional commits, history reads, rehydration, leases.

The driver is passed in (one per process, created by ``service.store.driver.create_driver``), never created
here. Every statement is a ``cypher/schema/*.cypher`` or ``cypher/store/*.cypher`` file; writes go through
``session.execute_write`` (one managed transaction per frame, retried by the driver on transient errors, safe
to retry because everything ``MERGE``s on deterministic ids), reads through ``session.execute_read``.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

import cypher
from service.errors import Conflict, InvalidInput, LeaseHeld, NotFound
from service.records import PREDICATES, FrameDelta, MapSpec, MapState, Merge, ObjectState, Predicate
from service.store import codec
from service.store.models import (
    CommitResult,
    FrameChanges,
    Lease,
    Lineage,
    MapSummary,
    MergeEvent,
    ObjectSnapshot,
    Observation,
    SegmentRef,
)

SCHEMA_VERSION = 2
"""Version of the graph model in ``cypher/README.md``; stored on the ``:SchemaVersion`` node and on each map.
2: the vector index is on ``Object.embedding_indexed`` (a copy refreshed on drift), no longer on the exact
``Object.embedding``; ``apply_schema`` migrates a version-1 database."""
SCHEMA_NODE_ID = "ssg"
VECTOR_INDEX = "object_embedding"
VECTOR_PROPERTY = "embedding_indexed"
EMBEDDING_REFRESH_COSINE = 0.99
"""The vector index holds ``Object.embedding_indexed``, a copy of the exact running-mean ``Object.embedding``
written after the object is created and again only when the cosine between the copy and the new exact
embedding falls below this. An object's embedding changes with every observation, and every index write is
an HNSW insert (about 1 ms of server CPU per 512-d vector, plus the background merges it causes), while an
observation of a known object moves its mean by far less than that. The commit only queues such objects
(``:IndexPending``); ``index_embeddings`` writes the copies. Text queries take candidates from the index plus
the queued objects and re-score them with the exact embedding, so only the candidate order can lag, by at
most this."""
_MAX_EMBEDDING_DIM = 4096  # Neo4j 5.26's limit for vector indexes
HNSW_M = 16
HNSW_EF_CONSTRUCTION = 32
"""HNSW build beam of the vector index. Every frame used to upsert ~30 embeddings inside its commit (now in the
indexer's batches beside it), and Lucene's default (100) made that the largest cost of a commit (about 1 ms of
server CPU per 512-d vector on a 10k-vector index). Measured on 9,000 clustered 512-d vectors: 100 -> 27 ms CPU
per 30-vector commit, recall@10 0.940; 32 -> 18 ms, recall@10 0.943; 16 -> 14 ms, recall@10 0.907."""


def frame_uid(map_id: str, frame_idx: int) -> str:
    """The deterministic key of a ``:Frame`` node."""
    return f"{map_id}:F{frame_idx}"


def object_seq(map_id: str, object_id: str) -> int | None:
    """The sequence number of an object id ``{map}:O{seq}``, or None when the id has another form."""
    prefix = f"{map_id}:O"
    if not object_id.startswith(prefix):
        return None
    tail = object_id[len(prefix) :]
    return int(tail) if tail.isdigit() else None


def _sort_key(object_id: str) -> tuple[int, str]:
    m = re.search(r":O(\d+)$", object_id)
    return (int(m.group(1)) if m else -1, object_id)


@dataclass(frozen=True)
class _Begin:
    last_frame: int | None
    lease_owner: str | None
    lease_expires: int | None
    now: int
    frame_hash: str | None


class MapStore:
    """Repository of maps in one Neo4j database.

    Args:
        driver: a ``neo4j.Driver`` owned by the caller.
        database: the database inside the DBMS.
    """

    def __init__(self, driver: Any, database: str = "neo4j") -> None:
        self._driver = driver
        self._database = database
        # Called with the name of each commit step after it ran, inside the transaction; tests set it to
        # inject a failure mid-commit. None in production.
        self._fault_hook: Callable[[str], None] | None = None
        # A map's spec never changes once stored (ensure_map refuses a different one), so commits cache it.
        self._specs: dict[str, MapSpec] = {}
        # Whether warm_up ran: the server's plan cache is shared, so once per store is enough.
        self._warmed = False

    # ------------------------------------------------------------------ schema

    def apply_schema(self, embedding_dim: int) -> None:
        """Create the constraints and indexes (idempotent) and record the schema version.

        Args:
            embedding_dim: dimension of the vision-language embeddings (the configured encoder's).

        Raises:
            InvalidInput: the dimension is not in 1..4096.
            Conflict: the vector index ``object_embedding`` exists with another dimension.
        """
        if not isinstance(embedding_dim, int) or not 1 <= embedding_dim <= _MAX_EMBEDDING_DIM:
            raise InvalidInput(
                f"embedding_dim must be an integer in 1..{_MAX_EMBEDDING_DIM}, got {embedding_dim!r}"
            )
        with self._session() as session:
            existing = session.run(cypher.load("schema/show_vector_index"), name=VECTOR_INDEX).single()
            if existing is not None and int(existing["dim"]) != embedding_dim:
                raise Conflict(
                    f"the vector index {VECTOR_INDEX!r} of this database has dimension {existing['dim']}, "
                    f"but the configured encoder gives {embedding_dim}-d embeddings; use a database made with "
                    f"this encoder (or drop the index and re-embed the objects)"
                )
            for statement in cypher.statements("schema/constraints"):
                session.run(statement).consume()
            if existing is None or list(existing["properties"]) != [VECTOR_PROPERTY]:
                # Schema 1 indexed the exact embedding: drop that index and give every object its indexed
                # copy before the index is made on it. Also when no index exists (a fresh database: nothing
                # to fill; a migration cut short after the drop: the rest of it).
                session.run(cypher.load("schema/drop_vector_index")).consume()
                session.run(cypher.load("schema/backfill_embedding_indexed")).consume()
            session.run(
                cypher.load("schema/vector_index"),
                dim=embedding_dim,
                hnsw_m=HNSW_M,
                ef_construction=HNSW_EF_CONSTRUCTION,
            ).consume()
            session.run(cypher.load("schema/await_indexes"), timeout_s=120).consume()
            session.execute_write(
                lambda tx: tx.run(
                    cypher.load("schema/set_version"),
                    id=SCHEMA_NODE_ID,
                    version=SCHEMA_VERSION,
                    dim=embedding_dim,
                ).consume()
            )

    def _schema_dim(self) -> int | None:
        rec = self._read(lambda tx: tx.run(cypher.load("schema/get_version"), id=SCHEMA_NODE_ID).single())
        return None if rec is None or rec["embedding_dim"] is None else int(rec["embedding_dim"])

    # ------------------------------------------------------------------ maps

    def ensure_map(self, spec: MapSpec) -> MapSpec:
        """Create the map, or return its stored spec when it exists with the same encoder, dims and voxel size.

        Raises:
            InvalidInput: an empty id or non-positive dims or voxel size.
            Conflict: the stored spec differs (the message names each difference), or the embedding dimension
                differs from the database's vector index.
        """
        if not spec.map_id or ":" in spec.map_id:
            raise InvalidInput(f"map id must be a non-empty string without ':', got {spec.map_id!r}")
        if spec.semantic_dim <= 0 or spec.dense_dim <= 0 or not spec.voxel_size > 0:
            raise InvalidInput(
                f"map {spec.map_id}: semantic_dim, dense_dim and voxel_size must be positive, got "
                f"{spec.semantic_dim}, {spec.dense_dim}, {spec.voxel_size}"
            )
        dim = self._schema_dim()
        if dim is not None and dim != spec.semantic_dim:
            raise Conflict(
                f"map {spec.map_id}: its encoder gives {spec.semantic_dim}-d embeddings but this database's "
                f"vector index has dimension {dim}"
            )
        rec = self._write(
            lambda tx: tx.run(
                cypher.load("store/ensure_map"),
                map_id=spec.map_id,
                name=spec.name,
                encoder=spec.encoder,
                semantic_dim=spec.semantic_dim,
                dense_dim=spec.dense_dim,
                voxel_size=float(spec.voxel_size),
                schema_version=SCHEMA_VERSION,
            ).single()
        )
        stored = _spec_from_record(rec)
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
        rows: list[dict[str, Any]] = []
        plan = _CommitPlan(
            frame_idx=0,
            delta_hash=_done(""),
            frame_props={},
            objects=rows,
            segments=rows,
            merges=rows,
            predicates=rows,
            predicates_removed=rows,
            next_object_seq=0,
        )
        layers, relations = _statement_params(map_id, plan, None)
        relations["delta_hash"] = ""
        # A uid no frame can have (frame ids end in a number), so the dry run never meets a committed frame.
        layers["frame_uid"] = relations["frame_uid"] = f"{map_id}:warm-up"
        with self._session() as session:
            tx = session.begin_transaction()
            try:
                rec = tx.run(cypher.load("store/commit_begin"), commit=layers).single()
                if rec is None:
                    raise NotFound(f"no map with id {map_id!r}")
                tx.run(cypher.load("store/commit_layers"), commit=layers).consume()
                tx.run(cypher.load("store/commit_relations"), commit=relations).consume()
            finally:
                tx.rollback()
        self._warmed = True

    def get_map(self, map_id: str) -> MapSpec:
        """The stored spec of a map. Raises NotFound."""
        rec = self._read(lambda tx: tx.run(cypher.load("store/get_map"), map_id=map_id).single())
        if rec is None:
            raise NotFound(f"no map with id {map_id!r}")
        return _spec_from_record(rec)

    def list_maps(self) -> list[MapSummary]:
        """Every map of the database, ordered by id."""
        rows = self._read(lambda tx: list(tx.run(cypher.load("store/list_maps"))))
        return [
            MapSummary(
                map_id=r["map_id"],
                name=r["name"] or "",
                encoder=r["encoder"],
                last_frame=r["last_frame"],
                n_objects=int(r["n_objects"]),
            )
            for r in rows
        ]

    def delete_map(self, map_id: str) -> bool:
        """Delete a map with all its frames, segments and objects (batched, several transactions).

        Returns:
            True when the map existed.
        """
        with self._session() as session:
            for layer in ("segments", "objects", "frames"):
                session.run(cypher.load(f"store/delete_map_{layer}"), map_id=map_id).consume()
            rec = session.run(cypher.load("store/delete_map_node"), map_id=map_id).single()
        self._specs.pop(map_id, None)
        return bool(rec and rec["existed"])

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

    def last_frame(self, map_id: str) -> int | None:
        """Index of the last committed frame (None before the first). Raises NotFound."""
        rec = self._read(lambda tx: tx.run(cypher.load("store/last_frame"), map_id=map_id).single())
        if rec is None:
            raise NotFound(f"no map with id {map_id!r}")
        return rec["last_frame"]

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
        plan = _plan_commit(map_id, spec, delta)
        t1 = time.perf_counter()
        with self._session() as session:
            result, statements_ms = session.execute_write(self._timed_commit_tx, map_id, plan, lease_owner)
        total_ms = (time.perf_counter() - t0) * 1e3
        plan_ms = (t1 - t0) * 1e3
        return dataclasses.replace(
            result,
            timings_ms=(
                ("plan", plan_ms),
                ("statements", statements_ms),
                ("commit", max(total_ms - plan_ms - statements_ms, 0.0)),
            ),
        )

    def _timed_commit_tx(
        self, tx: Any, map_id: str, plan: _CommitPlan, lease_owner: str | None
    ) -> tuple[CommitResult, float]:
        """``_commit_tx`` and the time its statements took (of the attempt that committed)."""
        t = time.perf_counter()
        result = self._commit_tx(tx, map_id, plan, lease_owner)
        return result, (time.perf_counter() - t) * 1e3

    def _step(self, name: str) -> None:
        if self._fault_hook is not None:
            self._fault_hook(name)

    def _commit_tx(self, tx: Any, map_id: str, plan: _CommitPlan, lease_owner: str | None) -> CommitResult:
        idx = plan.frame_idx
        uid = frame_uid(map_id, idx)
        rec = tx.run(
            cypher.load("store/commit_begin"), commit={"map_id": map_id, "frame_idx": idx, "frame_uid": uid}
        ).single()
        if rec is None:
            raise NotFound(f"no map with id {map_id!r}")
        begin = _Begin(
            rec["last_frame"], rec["lease_owner"], rec["lease_expires"], rec["now"], rec["frame_hash"]
        )
        if lease_owner is not None and not (
            begin.lease_owner == lease_owner
            and begin.lease_expires is not None
            and begin.lease_expires > begin.now
        ):
            if begin.lease_owner is None or begin.lease_expires is None or begin.lease_expires <= begin.now:
                why = "no live lease is held (acquire it first)"
            else:
                why = f"the live lease is held by {begin.lease_owner!r} for {(begin.lease_expires - begin.now) / 1000:.1f} s more"
            raise LeaseHeld(f"map {map_id}: writer {lease_owner!r} may not commit frame {idx}: {why}")
        if begin.frame_hash is not None:
            if plan.delta is not None and codec.same_delta(
                begin.frame_hash, plan.delta, plan.delta_hash.result()
            ):
                return CommitResult(frame_index=idx, applied=False)
            raise Conflict(
                f"map {map_id}: frame {idx} is already committed with different content; "
                f"a committed frame cannot change (send the identical delta or the next index)"
            )
        if begin.last_frame is not None and idx <= begin.last_frame:
            raise Conflict(
                f"map {map_id}: frame out of order: last committed is {begin.last_frame}, got {idx}; "
                f"frames must be committed in increasing index"
            )
        layers_params, relations_params = _statement_params(map_id, plan, begin.last_frame)
        layers = tx.run(cypher.load("store/commit_layers"), commit=layers_params).single()
        if layers["segments_written"] != len(plan.segments):
            missing = self._missing_objects(tx, map_id, {r["object_id"] for r in plan.segments})
            raise InvalidInput(
                f"map {map_id} frame {idx}: segments are assigned to objects that neither this delta nor the "
                f"map holds: {sorted(missing)}; put each new object's state in delta.objects"
            )
        self._step("segments")
        relations_params["delta_hash"] = plan.delta_hash.result()
        rel = tx.run(cypher.load("store/commit_relations"), commit=relations_params).single()
        if rel["merges_written"] != len(plan.merges):
            ids = {r["absorbed"] for r in plan.merges} | {r["into"] for r in plan.merges}
            raise InvalidInput(
                f"map {map_id} frame {idx}: merges name unknown objects: {sorted(self._missing_objects(tx, map_id, ids))}"
            )
        if rel["predicates_updated"] + rel["predicates_created"] != len(plan.predicates):
            ids = {r["subject"] for r in plan.predicates} | {r["object"] for r in plan.predicates}
            raise InvalidInput(
                f"map {map_id} frame {idx}: predicates name unknown objects: "
                f"{sorted(self._missing_objects(tx, map_id, ids))}"
            )
        self._step("relations")
        return CommitResult(frame_index=idx, applied=True, embeddings_queued=int(layers["embeddings_queued"]))

    @staticmethod
    def _missing_objects(tx: Any, map_id: str, ids: set[str]) -> set[str]:
        rows = tx.run(cypher.load("store/missing_objects"), ids=sorted(ids), map_id=map_id)
        return ids - {r["id"] for r in rows}

    # ------------------------------------------------------------------ history

    def frame_changes(self, map_id: str, frame_idx: int) -> FrameChanges:
        """What frame ``frame_idx`` of the map changed. Raises NotFound when that frame is not committed."""
        uid = frame_uid(map_id, frame_idx)

        def work(tx: Any) -> FrameChanges:
            info = tx.run(cypher.load("store/frame_info"), frame_uid=uid).single()
            if info is None:
                raise NotFound(f"map {map_id} has no committed frame {frame_idx}")
            segs = tx.run(cypher.load("store/frame_segments"), map_id=map_id, frame_idx=frame_idx)
            segments = sorted(
                (SegmentRef(r["segment_id"], r["frame_idx"], r["object_id"]) for r in segs),
                key=lambda s: _segment_sort_key(s.segment_id),
            )
            merges = [
                Merge(r["absorbed"], r["into"])
                for r in tx.run(cypher.load("store/frame_merges"), frame_uid=uid)
            ]
            added: list[Predicate] = []
            retired: list[tuple[str, str, str]] = []
            for r in tx.run(
                cypher.load("store/frame_predicates"),
                map_id=map_id,
                frame_idx=frame_idx,
                predicate_types=list(PREDICATES),
            ):
                if r["added"]:
                    added.append(
                        Predicate(r["subject"], r["predicate"], r["object"], float(r["score"]), r["source"])
                    )
                if r["retired"]:
                    retired.append((r["subject"], r["predicate"], r["object"]))
            return FrameChanges(
                frame_index=frame_idx,
                created=tuple(info["created"] or ()),
                updated=tuple(info["updated"] or ()),
                merged=tuple(merges),
                predicates_added=tuple(sorted(added, key=lambda p: (p.subject, p.predicate, p.object))),
                predicates_retired=tuple(sorted(retired)),
                segments=tuple(segments),
            )

        return self._read(work)

    def objects_as_of(self, map_id: str, frame_idx: int | None = None) -> list[ObjectSnapshot]:
        """The objects alive after frame ``frame_idx`` (None: now), ordered by object sequence number.

        For an index n, each object's geometry is aggregated from the segments with ``frame_idx <= n`` assigned
        to it or to objects merged into it by frame n: centroid = point-weighted mean of segment centroids,
        box = union of segment boxes, voxels = union of segment voxels, embedding = view-score-weighted mean of
        segment embeddings (float16 history), normalised; ``n_obs`` counts those segments. For None, it is
        each alive object's stored working state (what the mapper wrote last).

        Raises:
            NotFound: no such map.
        """
        self.get_map(map_id)
        if frame_idx is None:
            rows = self._read(lambda tx: list(tx.run(cypher.load("store/objects_current"), map_id=map_id)))
            out = [
                ObjectSnapshot(
                    id=r["id"],
                    first_frame=r["first_frame"],
                    last_frame=r["last_frame"],
                    n_obs=r["n_obs"],
                    centroid=np.asarray(r["centroid"], dtype=np.float32),
                    bbox_min=np.asarray(r["bbox_min"], dtype=np.float32),
                    bbox_max=np.asarray(r["bbox_max"], dtype=np.float32),
                    voxels=_sorted_cells(codec.voxels_from_bytes(r["voxels"])),
                    embedding=np.asarray(r["embedding"], dtype=np.float32),
                    absorbed=tuple(sorted(r["absorbed"], key=_sort_key)),
                )
                for r in rows
            ]
        else:
            rows = self._read(
                lambda tx: list(tx.run(cypher.load("store/objects_as_of"), map_id=map_id, n=frame_idx))
            )
            out = [snap for r in rows if (snap := _aggregate(r)) is not None]
        return sorted(out, key=lambda s: _sort_key(s.id))

    def lineage(self, object_id: str) -> Lineage:
        """An object's observations per frame (its own and those of objects merged into it) and its merges.

        Raises:
            NotFound: no such object.
        """
        rec = self._read(lambda tx: tx.run(cypher.load("store/lineage"), object_id=object_id).single())
        if rec is None:
            raise NotFound(f"no object with id {object_id!r}")
        obs = sorted(
            (Observation(frame_idx=int(f), segment_id=s, via=v) for f, s, v in rec["observations"]),
            key=lambda o: (o.frame_idx, _segment_sort_key(o.segment_id)),
        )
        absorbed = sorted(
            (MergeEvent(absorbed=a, into=b, frame=int(f)) for a, b, f in rec["absorbed"]),
            key=lambda m: (m.frame, _sort_key(m.absorbed)),
        )
        merged_into = (
            MergeEvent(absorbed=object_id, into=rec["merged_into"], frame=int(rec["merged_frame"]))
            if rec["merged_into"] is not None
            else None
        )
        return Lineage(
            object_id=object_id,
            map_id=rec["map_id"],
            first_frame=rec["first_frame"],
            retired_frame=rec["retired_frame"],
            observations=tuple(obs),
            absorbed=tuple(absorbed),
            merged_into=merged_into,
        )

    # ------------------------------------------------------------------ rehydration

    def load_state(self, map_id: str) -> MapState:
        """The working state a worker needs to continue the map, from the graph alone.

        Object arrays come back bit-exact (float32 / int32) as they were committed.

        Raises:
            NotFound: no such map.
        """

        def work(tx: Any) -> tuple[Any, list[Any], list[Any]]:
            m = tx.run(cypher.load("store/get_map"), map_id=map_id).single()
            if m is None:
                raise NotFound(f"no map with id {map_id!r}")
            objs = list(tx.run(cypher.load("store/load_state_objects"), map_id=map_id))
            preds = list(
                tx.run(
                    cypher.load("store/load_state_predicates"),
                    map_id=map_id,
                    predicate_types=list(PREDICATES),
                )
            )
            return m, objs, preds

        m, objs, preds = self._read(work)
        objects = sorted((_object_state(r) for r in objs), key=lambda o: _sort_key(o.id))
        predicates = sorted(
            (
                Predicate(r["subject"], r["predicate"], r["object"], float(r["score"]), r["source"])
                for r in preds
            ),
            key=lambda p: (_sort_key(p.subject), p.predicate, _sort_key(p.object)),
        )
        return MapState(
            spec=_spec_from_record(m),
            last_frame=m["last_frame"],
            objects=tuple(objects),
            predicates=tuple(predicates),
            next_object_seq=int(m["next_object_seq"] or 0),
        )

    # ------------------------------------------------------------------ lease

    def acquire_lease(self, map_id: str, owner: str, ttl_s: float = 30.0) -> Lease:
        """Take the map's single-writer lease: free, already ours (renewed), or expired (taken over).

        Raises:
            InvalidInput: empty owner or non-positive ttl.
            NotFound: no such map.
            LeaseHeld: another owner holds a live lease (the message says who and for how long).
        """
        ttl_ms = _ttl_ms(owner, ttl_s)
        rec = self._write(
            lambda tx: tx.run(
                cypher.load("store/lease_acquire"), map_id=map_id, owner=owner, ttl_ms=ttl_ms
            ).single()
        )
        if rec is None:
            raise NotFound(f"no map with id {map_id!r}")
        if not rec["granted"]:
            raise LeaseHeld(
                f"map {map_id}: the writer lease is held by {rec['prev_owner']!r} for "
                f"{(rec['prev_expires'] - rec['now']) / 1000:.1f} s more; retry after it expires or is released"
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
        ttl_ms = _ttl_ms(owner, ttl_s)
        rec = self._write(
            lambda tx: tx.run(
                cypher.load("store/lease_renew"), map_id=map_id, owner=owner, ttl_ms=ttl_ms
            ).single()
        )
        if rec is None:
            raise NotFound(f"no map with id {map_id!r}")
        if not rec["granted"]:
            holder = rec["holder"]
            raise LeaseHeld(
                f"map {map_id}: {owner!r} cannot renew the writer lease: "
                + ("nobody holds it (acquire it)" if holder is None else f"it is held by {holder!r}")
            )
        return Lease(map_id=map_id, owner=owner, expires_at_ms=int(rec["expires"]))

    def release_lease(self, map_id: str, owner: str) -> bool:
        """Give the lease back. Returns False when this owner did not hold it (nothing changes then)."""
        rec = self._write(
            lambda tx: tx.run(cypher.load("store/lease_release"), map_id=map_id, owner=owner).single()
        )
        if rec is None:
            raise NotFound(f"no map with id {map_id!r}")
        return bool(rec["released"])

    # ------------------------------------------------------------------ plumbing

    def _session(self) -> Any:
        return self._driver.session(database=self._database)

    def _read(self, work: Callable[[Any], Any]) -> Any:
        with self._session() as session:
            return session.execute_read(work)

    def _write(self, work: Callable[[Any], Any]) -> Any:
        with self._session() as session:
            return session.execute_write(work)


# ---------------------------------------------------------------------- helpers


@dataclass(frozen=True)
class _CommitPlan:
    """The delta validated and turned into query parameters (built before the transaction, so retries are cheap)."""

    frame_idx: int
    delta_hash: Future[str]
    """``codec.delta_hash`` of the delta, computed on a thread while the first statements run; read where it is
    needed: the already-committed check and the last statement, which stores it."""
    frame_props: dict[str, Any]
    objects: list[dict[str, Any]]
    segments: list[dict[str, Any]]
    merges: list[dict[str, Any]]
    predicates: list[dict[str, Any]]
    predicates_removed: list[dict[str, Any]]
    next_object_seq: int
    delta: FrameDelta | None = None
    """The delta itself, for comparing it with a frame committed under an older hash (``codec.same_delta``)."""


@functools.cache
def _hasher() -> ThreadPoolExecutor:
    """The thread that hashes deltas beside the commit (one for the process: commits are sequential per map)."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix="ssg-delta-hash")


def _done(value: str) -> Future[str]:
    f: Future[str] = Future()
    f.set_result(value)
    return f


def _statement_params(
    map_id: str, plan: _CommitPlan, last_frame: int | None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The one map parameter ``$commit`` of ``store/commit_layers`` and of ``store/commit_relations``.

    Everything goes in one map because the server's plan cache keys a plan by the query text and the types of
    its parameters, where an empty list, a list of maps and null are different types: as separate parameters,
    frames without merges, with merges, the first frame (no previous uid) and so on each compiled their own
    plan (150-400 ms each, about 17 compilations over the first 40 frames of a real map). A map parameter's
    entries are not part of the key, so each statement is compiled once.
    """
    idx = plan.frame_idx
    common = {"map_id": map_id, "frame_idx": idx, "frame_uid": frame_uid(map_id, idx)}
    layers = common | {
        "frame": plan.frame_props,
        "prev_uid": frame_uid(map_id, last_frame) if last_frame is not None else None,
        "objects": codec.Rows(plan.objects),
        "segments": codec.Rows(plan.segments),
        "refresh_score": (1.0 + EMBEDDING_REFRESH_COSINE) / 2.0,
    }
    # "delta_hash" is set right before the statement runs (_commit_tx): the hash then has the longest to run.
    relations = common | {
        "merges": plan.merges,
        "predicates": plan.predicates,
        "predicates_removed": plan.predicates_removed,
        "predicate_types": list(PREDICATES),
        "next_object_seq": plan.next_object_seq,
        "delta_hash": None,
    }
    return layers, relations


def _ttl_ms(owner: str, ttl_s: float) -> int:
    if not owner:
        raise InvalidInput("a lease owner must be a non-empty string")
    if not ttl_s > 0:
        raise InvalidInput(f"lease ttl must be positive seconds, got {ttl_s!r}")
    return max(1, round(ttl_s * 1000))


def _spec_from_record(r: Any) -> MapSpec:
    return MapSpec(
        map_id=r["map_id"],
        encoder=r["encoder"],
        semantic_dim=int(r["semantic_dim"]),
        dense_dim=int(r["dense_dim"]),
        voxel_size=float(r["voxel_size"]),
        name=r["name"] or "",
    )


def _segment_sort_key(segment_id: str) -> tuple[int, int, str]:
    m = re.search(r":F(\d+):S(\d+)$", segment_id)
    return (int(m.group(1)), int(m.group(2)), segment_id) if m else (-1, -1, segment_id)


def _sorted_cells(cells: np.ndarray) -> np.ndarray:
    if len(cells) == 0:
        return cells
    return np.unique(cells, axis=0).astype(np.int32)


def _check_dim(what: str, vec: np.ndarray, expected: int) -> None:
    if np.asarray(vec).reshape(-1).shape[0] != expected:
        raise InvalidInput(f"{what} has {np.asarray(vec).size} values, the map's spec expects {expected}")


def _plan_commit(map_id: str, spec: MapSpec, delta: FrameDelta) -> _CommitPlan:
    fr = delta.frame
    idx = int(fr.index)
    if idx < 0:
        raise InvalidInput(f"map {map_id}: frame index must be >= 0, got {idx}")
    where = f"map {map_id} frame {idx}"
    object_ids = [o.id for o in delta.objects]
    if len(set(object_ids)) != len(object_ids):
        raise InvalidInput(f"{where}: delta.objects lists an object twice")
    seqs = []
    for oid in object_ids:
        if object_seq(map_id, oid) is None:
            raise InvalidInput(f"{where}: object id {oid!r} is not of the form '{map_id}:O<seq>'")
    for cid in delta.created:
        seq = object_seq(map_id, cid)
        if seq is None:
            raise InvalidInput(f"{where}: created id {cid!r} is not of the form '{map_id}:O<seq>'")
        if cid not in object_ids:
            raise InvalidInput(f"{where}: created object {cid!r} has no state in delta.objects")
        seqs.append(seq)
    seg_prefix = f"{frame_uid(map_id, idx)}:S"
    for s in delta.segments:
        if not s.id.startswith(seg_prefix) or not s.id[len(seg_prefix) :].isdigit():
            raise InvalidInput(f"{where}: segment id {s.id!r} is not of the form '{seg_prefix}<j>'")
    if len({s.id for s in delta.segments}) != len(delta.segments):
        raise InvalidInput(f"{where}: two segments share an id")
    absorbed = {m.absorbed for m in delta.merges}
    for m in delta.merges:
        if m.absorbed == m.into:
            raise InvalidInput(f"{where}: object {m.absorbed!r} cannot merge into itself")
        if m.into in absorbed:
            raise InvalidInput(
                f"{where}: {m.into!r} is both merged into and absorbed in one frame; merge into the root"
            )
    triples = set()
    for p in delta.predicates:
        if p.predicate not in PREDICATES:
            raise InvalidInput(
                f"{where}: predicate type {p.predicate!r} is not one of {', '.join(PREDICATES)}"
            )
        if p.subject in absorbed or p.object in absorbed:
            raise InvalidInput(f"{where}: predicate {p.predicate} names an object merged away in this frame")
        key = (p.subject, p.predicate, p.object)
        if key in triples:
            raise InvalidInput(f"{where}: predicate {key} listed twice")
        triples.add(key)
    for t in delta.predicates_removed:
        if tuple(t) in triples:
            raise InvalidInput(f"{where}: predicate {tuple(t)} is both predicted and removed")
        if len(t) != 3 or t[1] not in PREDICATES:
            raise InvalidInput(
                f"{where}: removed predicate {t!r} must be (subject, TYPE, object) with TYPE in {PREDICATES}"
            )
    # Every object a row names must be an id of this map: the commit statements then find objects by id alone
    # (the uniqueness index is the only one that applies, whatever the statistics), with no map_id filter.
    referenced = [
        *((f"segment {s.id}", s.object_id) for s in delta.segments),
        *(("merge", oid) for m in delta.merges for oid in (m.absorbed, m.into)),
        *((f"predicate {p.predicate}", oid) for p in delta.predicates for oid in (p.subject, p.object)),
        *(("removed predicate", t[i]) for t in delta.predicates_removed for i in (0, -1)),
    ]
    for what, oid in referenced:
        if not isinstance(oid, str) or object_seq(map_id, oid) is None:
            raise InvalidInput(
                f"{where}: {what} names object {oid!r}, not an id of the form '{map_id}:O<seq>'"
            )

    created = set(delta.created)
    objects = []
    for o in delta.objects:
        _check_dim(f"{where}: object {o.id} semantic", o.semantic, spec.semantic_dim)
        _check_dim(f"{where}: object {o.id} dense", o.dense, spec.dense_dim)
        c = np.asarray(o.centroid, dtype=np.float32).reshape(3)
        objects.append(
            {
                "id": o.id,
                "cx": float(c[0]),
                "cy": float(c[1]),
                "cz": float(c[2]),
                "props": {
                    "map_id": map_id,
                    "first_frame": int(o.first_frame),
                    "last_frame": int(o.last_frame),
                    "retired_frame": None if o.retired_frame is None else int(o.retired_frame),
                    "n_obs": int(o.n_obs),
                    "weight": float(o.weight),
                    "bbox_min": codec.floats(o.bbox_min),
                    "bbox_max": codec.floats(o.bbox_max),
                    "descriptor": codec.floats(o.descriptor),
                    "embedding": codec.floats(o.semantic),
                    "dense": codec.f32_to_bytes(o.dense),
                    "voxels": codec.voxels_to_bytes(o.voxels),
                    "n_voxels": int(np.asarray(o.voxels).reshape(-1, 3).shape[0]),
                    "updated_frame": idx,
                },
            }
        )
    segments = []
    for s in delta.segments:
        _check_dim(f"{where}: segment {s.id} semantic", s.semantic, spec.semantic_dim)
        _check_dim(f"{where}: segment {s.id} dense", s.dense, spec.dense_dim)
        c = np.asarray(s.centroid, dtype=np.float32).reshape(3)
        segments.append(
            {
                "id": s.id,
                "object_id": s.object_id,
                "cx": float(c[0]),
                "cy": float(c[1]),
                "cz": float(c[2]),
                "props": {
                    "map_id": map_id,
                    "frame_idx": idx,
                    "bbox_min": codec.floats(s.bbox_min),
                    "bbox_max": codec.floats(s.bbox_max),
                    "descriptor": codec.floats(s.descriptor),
                    "n_points": int(s.n_points),
                    "view_score": float(s.view_score),
                    "pixel_box": [int(v) for v in s.pixel_box],
                    "dense": codec.f16_to_bytes(s.dense),
                    "semantic": codec.f16_to_bytes(s.semantic),
                    "voxels": codec.voxels_to_bytes(s.voxels),
                    "n_voxels": int(np.asarray(s.voxels).reshape(-1, 3).shape[0]),
                },
            }
        )
    frame_props = {
        "map_id": map_id,
        "idx": idx,
        "t": float(fr.timestamp),
        "pose": np.asarray(fr.T_world_cam, dtype=np.float64).reshape(16).tolist(),
        "K": np.asarray(fr.K, dtype=np.float64).reshape(9).tolist(),
        "width": int(fr.width),
        "height": int(fr.height),
        "n_segments": len(delta.segments),
        "created": list(delta.created),
        "updated": [oid for oid in object_ids if oid not in created],
    }
    return _CommitPlan(
        frame_idx=idx,
        # Hashed on a thread from here on: while the transaction begins and its first statements run, this
        # thread waits on the socket without the GIL. (Started before the encoding above, it made both slower:
        # the two threads' Python parts took turns at the GIL.)
        delta_hash=_hasher().submit(codec.delta_hash, delta),
        frame_props=frame_props,
        objects=objects,
        segments=segments,
        merges=[{"absorbed": m.absorbed, "into": m.into} for m in delta.merges],
        predicates=[
            {
                "k": k,  # the row's position: commit_relations creates the rows it did not refresh
                "subject": p.subject,
                "predicate": p.predicate,
                "object": p.object,
                "score": float(p.score),
                "source": p.source,
            }
            for k, p in enumerate(delta.predicates)
        ],
        predicates_removed=[
            {"subject": a, "predicate": t, "object": b} for a, t, b in delta.predicates_removed
        ],
        next_object_seq=max(seqs) + 1 if seqs else 0,
        delta=delta,
    )


def _object_state(r: Any) -> ObjectState:
    return ObjectState(
        id=r["id"],
        first_frame=int(r["first_frame"]),
        last_frame=int(r["last_frame"]),
        n_obs=int(r["n_obs"]),
        weight=float(r["weight"]),
        centroid=np.asarray(r["centroid"], dtype=np.float32),
        bbox_min=np.asarray(r["bbox_min"], dtype=np.float32),
        bbox_max=np.asarray(r["bbox_max"], dtype=np.float32),
        descriptor=np.asarray(r["descriptor"], dtype=np.float32),
        dense=codec.f32_from_bytes(r["dense"]),
        semantic=np.asarray(r["embedding"], dtype=np.float32),
        voxels=codec.voxels_from_bytes(r["voxels"]),
        retired_frame=None,
    )


def _aggregate(r: Any) -> ObjectSnapshot | None:
    segs: Sequence[Any] = r["segments"]
    if not segs:
        return None
    frames = np.array([s[0] for s in segs], dtype=np.int64)
    n_points = np.array([s[1] for s in segs], dtype=np.float64)
    views = np.array([s[2] for s in segs], dtype=np.float64)
    cents = np.array([[s[3], s[4], s[5]] for s in segs], dtype=np.float64)
    wsum = n_points.sum()
    centroid = (cents * n_points[:, None]).sum(0) / wsum if wsum > 0 else cents.mean(0)
    bmin = np.min(np.array([s[6] for s in segs], dtype=np.float64), axis=0)
    bmax = np.max(np.array([s[7] for s in segs], dtype=np.float64), axis=0)
    sem = np.stack([codec.f16_from_bytes(s[8]).astype(np.float64) for s in segs])
    emb = (sem * views[:, None]).sum(0) if views.sum() > 0 else sem.mean(0)
    norm = np.linalg.norm(emb)
    if norm > 0:
        emb = emb / norm
    voxels = _sorted_cells(np.concatenate([codec.voxels_from_bytes(s[9]) for s in segs]))
    return ObjectSnapshot(
        id=r["id"],
        first_frame=int(r["first_frame"]),
        last_frame=int(frames.max()),
        n_obs=len(segs),
        centroid=centroid.astype(np.float32),
        bbox_min=bmin.astype(np.float32),
        bbox_max=bmax.astype(np.float32),
        voxels=voxels,
        embedding=emb.astype(np.float32),
        absorbed=tuple(sorted(r["absorbed"], key=_sort_key)),
    )
