"""One frame's commit: validate the delta, encode it into statement parameters, run the three statements.

``plan_commit`` runs before the transaction (so a driver retry re-runs only the statements) and starts the
delta's content hash on a thread; ``commit_tx`` is the body of the one managed write transaction. The
statements are ``cypher/store/commit_begin``, ``commit_layers`` and ``commit_relations`` (``cypher/README.md``,
"Writes").
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from neo4j import ManagedTransaction, Record

import cypher
from service.errors import Conflict, InvalidInput, LeaseHeld, NotFound
from service.ids import FrameUid, ObjectId, SegmentId
from service.records import (
    OBJECT_KINDS,
    PREDICATES,
    RETIRED_REASONS,
    UP_SOURCES,
    FrameDelta,
    MapSpec,
    MapUp,
    ObjectDescription,
)
from service.store import codec, rows
from service.store.models import CommitResult
from service.store.schema import EMBEDDING_REFRESH_COSINE

Params = dict[str, Any]


@dataclass(frozen=True)
class CommitPlan:
    """A validated delta as query parameters (built before the transaction, so retries are cheap)."""

    map_id: str
    frame_idx: int
    delta_hash: Future[str]
    """``codec.delta_hash`` of the delta, computed on a thread while the first statements run; read by the
    already-committed check and by the last statement, which stores it."""
    frame_props: rows.Row
    objects: list[rows.Row]
    segments: list[rows.Row]
    merges: list[rows.Row]
    predicates: list[rows.Row]
    predicates_removed: list[rows.Row]
    next_object_seq: int
    up: MapUp | None
    """The map's up axis when the frame set or changed it."""
    frame_uid: str
    """The key of the frame's node (``FrameUid``)."""


def plan_commit(map_id: str, spec: MapSpec, delta: FrameDelta) -> CommitPlan:
    """Validate a delta against its map's spec and encode it; the delta's hash starts on a thread.

    Raises:
        InvalidInput: the delta is malformed (the message names the frame, the field and the expected form).
    """
    frame_idx = int(delta.frame.frame_idx)
    if frame_idx < 0:
        raise InvalidInput(f"map {map_id}: frame index must be >= 0, got {frame_idx}")
    where = f"map {map_id} frame {frame_idx}"
    created_seqs = _check_ids(map_id, frame_idx, where, delta)
    _check_merges(where, delta)
    _check_reasons(where, delta)
    _check_predicates(where, delta)
    _check_references(map_id, where, delta)
    _check_dims(where, spec, delta)
    about = _descriptions(where, delta)
    return CommitPlan(
        map_id=map_id,
        frame_idx=frame_idx,
        frame_props=rows.frame_props(map_id, delta),
        objects=[rows.object_row(map_id, frame_idx, o, about.get(o.id)) for o in delta.objects],
        segments=[rows.segment_row(map_id, frame_idx, s) for s in delta.segments],
        merges=rows.merge_rows(delta),
        predicates=rows.predicate_rows(delta),
        predicates_removed=rows.removed_predicate_rows(delta),
        next_object_seq=max(created_seqs) + 1 if created_seqs else 0,
        up=_check_up(where, delta.up),
        frame_uid=str(FrameUid(map_id, frame_idx)),
        # Hashed on a thread from here on: while the transaction begins and its first statements run, this
        # thread waits on the socket without the GIL. (Started before the encoding above, it made both slower:
        # the two threads' Python parts took turns at the GIL.)
        delta_hash=_hasher().submit(codec.delta_hash, delta),
    )


def _check_ids(map_id: str, frame_idx: int, where: str, delta: FrameDelta) -> list[int]:
    """Object and segment ids of this map and frame, each once; returns the created objects' sequence numbers."""
    object_ids = [o.id for o in delta.objects]
    if len(set(object_ids)) != len(object_ids):
        raise InvalidInput(f"{where}: delta.objects lists an object twice")
    for oid in object_ids:
        if ObjectId.find(oid, map_id) is None:
            raise InvalidInput(f"{where}: object id {oid!r} is not of the form '{map_id}:O<seq>'")
    seqs = []
    for cid in delta.created:
        found = ObjectId.find(cid, map_id)
        if found is None:
            raise InvalidInput(f"{where}: created id {cid!r} is not of the form '{map_id}:O<seq>'")
        if cid not in object_ids:
            raise InvalidInput(f"{where}: created object {cid!r} has no state in delta.objects")
        seqs.append(found.seq)
    for s in delta.segments:
        try:
            SegmentId.parse(s.id, map_id, frame_idx)
        except InvalidInput as exc:
            raise InvalidInput(f"{where}: {exc}") from None
    if len({s.id for s in delta.segments}) != len(delta.segments):
        raise InvalidInput(f"{where}: two segments share an id")
    return seqs


def _check_merges(where: str, delta: FrameDelta) -> None:
    absorbed = {m.absorbed for m in delta.merges}
    for m in delta.merges:
        if m.absorbed == m.into:
            raise InvalidInput(f"{where}: object {m.absorbed!r} cannot merge into itself")
        if m.into in absorbed:
            raise InvalidInput(
                f"{where}: {m.into!r} is both merged into and absorbed in one frame; merge into the root"
            )


def _check_reasons(where: str, delta: FrameDelta) -> None:
    """A retired state's reason is one of ``RETIRED_REASONS``; an alive one has none."""
    for o in delta.objects:
        why = o.retired_reason
        if why is not None and (o.retired_frame is None or why not in RETIRED_REASONS):
            raise InvalidInput(
                f"{where}: object {o.id} has retired_reason {why!r}; expected one of {RETIRED_REASONS} "
                f"on a retired state (retired_frame set), none while alive"
            )


def _check_predicates(where: str, delta: FrameDelta) -> None:
    absorbed = {m.absorbed for m in delta.merges}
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


def _check_references(map_id: str, where: str, delta: FrameDelta) -> None:
    """Every object a row names is an id of this map: the statements then find objects by id alone.

    (The uniqueness index is the only one that applies, whatever the statistics; no map_id filter.)
    """
    referenced: Iterable[tuple[str, object]] = (
        *((f"segment {s.id}", s.object_id) for s in delta.segments),
        *(("merge", oid) for m in delta.merges for oid in (m.absorbed, m.into)),
        *((f"predicate {p.predicate}", oid) for p in delta.predicates for oid in (p.subject, p.object)),
        *(("removed predicate", t[i]) for t in delta.predicates_removed for i in (0, -1)),
    )
    for what, oid in referenced:
        if ObjectId.find(oid, map_id) is None:
            raise InvalidInput(
                f"{where}: {what} names object {oid!r}, not an id of the form '{map_id}:O<seq>'"
            )


def _descriptions(where: str, delta: FrameDelta) -> dict[str, ObjectDescription]:
    """The delta's descriptions by object id, each of an alive object the delta writes."""
    alive = {o.id for o in delta.objects if o.retired_frame is None}
    out: dict[str, ObjectDescription] = {}
    for d in delta.descriptions:
        if d.object_id not in alive or d.object_id in out:
            raise InvalidInput(
                f"{where}: description of {d.object_id} must describe an alive object of the delta's objects, once"
            )
        if d.kind not in OBJECT_KINDS or len(d.labels) != len(d.label_scores):
            raise InvalidInput(
                f"{where}: description of {d.object_id}: kind must be one of {OBJECT_KINDS} (got {d.kind!r}) "
                f"and labels and label_scores of equal length"
            )
        out[d.object_id] = d
    return out


def _check_up(where: str, up: MapUp | None) -> MapUp | None:
    if up is None:
        return None
    ax = np.asarray(up.axis, np.float64)
    if ax.shape != (3,) or not np.isfinite(ax).all() or abs(float(np.linalg.norm(ax)) - 1.0) > 1e-3:
        raise InvalidInput(f"{where}: up axis {up.axis!r} must be a unit 3-vector")
    if up.source not in UP_SOURCES or up.frame_idx < 0:
        raise InvalidInput(f"{where}: up source must be one of {UP_SOURCES} with a frame >= 0, got {up!r}")
    return up


def _check_dims(where: str, spec: MapSpec, delta: FrameDelta) -> None:
    for kind, items in (("object", delta.objects), ("segment", delta.segments)):
        for x in items:
            _check_dim(f"{where}: {kind} {x.id} semantic", x.semantic, spec.semantic_dim)
            _check_dim(f"{where}: {kind} {x.id} dense", x.dense, spec.dense_dim)


def _check_dim(what: str, vec: np.ndarray, expected: int) -> None:
    if np.asarray(vec).reshape(-1).shape[0] != expected:
        raise InvalidInput(f"{what} has {np.asarray(vec).size} values, the map's spec expects {expected}")


@functools.cache
def _hasher() -> ThreadPoolExecutor:
    """The thread that hashes deltas beside the commit (one for the process: commits are sequential per map)."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix="ssg-delta-hash")


# ---------------------------------------------------------------------- statement parameters


def begin_params(plan: CommitPlan) -> Params:
    """``$commit`` of ``store/commit_begin``."""
    return {"map_id": plan.map_id, "frame_idx": plan.frame_idx, "frame_uid": plan.frame_uid}


def layers_params(plan: CommitPlan, last_frame: int | None) -> Params:
    """``$commit`` of ``store/commit_layers``: the frame node, the objects' states, the segments.

    Everything goes in one map parameter because the server's plan cache keys a plan by the query text and
    the types of its parameters, where an empty list, a list of maps and null are different types: as
    separate parameters, frames without merges, with merges, the first frame (no previous uid) and so on each
    compiled their own plan (150-400 ms each). A map parameter's entries are not part of the key, so each
    statement is compiled once.
    """
    return begin_params(plan) | {
        "frame": plan.frame_props,
        "prev_uid": str(FrameUid(plan.map_id, last_frame)) if last_frame is not None else None,
        "objects": codec.Rows(plan.objects),
        "segments": codec.Rows(plan.segments),
        "refresh_score": (1.0 + EMBEDDING_REFRESH_COSINE) / 2.0,
    }


def relations_params(plan: CommitPlan, delta_hash: str) -> Params:
    """``$commit`` of ``store/commit_relations``: the frame's hash, merges, predicates, the map's counters."""
    return begin_params(plan) | {
        "merges": plan.merges,
        "predicates": plan.predicates,
        "predicates_removed": plan.predicates_removed,
        "predicate_types": list(PREDICATES),
        "next_object_seq": plan.next_object_seq,
        "delta_hash": delta_hash,
        "up": None if plan.up is None else [float(v) for v in plan.up.axis],
        "up_source": None if plan.up is None else plan.up.source,
        "up_frame": None if plan.up is None else int(plan.up.frame_idx),
    }


# ---------------------------------------------------------------------- the transaction

FaultHook = Callable[[str], None]
"""Called with the name of each commit step after it ran, inside the transaction (tests inject failures)."""


def commit_tx(
    tx: ManagedTransaction, plan: CommitPlan, lease_owner: str | None, fault_hook: FaultHook | None = None
) -> CommitResult:
    """The body of a frame's managed write transaction (safe to retry: it re-checks everything).

    Raises:
        NotFound, LeaseHeld, Conflict, InvalidInput: see ``MapStore.commit_frame``.
    """
    rec = tx.run(cypher.load("store/commit_begin"), commit=begin_params(plan)).single()
    if rec is None:
        raise NotFound(f"no map with id {plan.map_id!r}")
    _check_lease(plan, rec, lease_owner)
    if rec["frame_hash"] is not None:
        if rec["frame_hash"] == plan.delta_hash.result():
            return CommitResult(frame_idx=plan.frame_idx, applied=False)
        raise Conflict(
            f"map {plan.map_id}: frame {plan.frame_idx} is already committed with different content; "
            f"a committed frame cannot change (send the identical delta or the next index)"
        )
    last = rec["last_frame"]
    if last is not None and plan.frame_idx <= last:
        raise Conflict(
            f"map {plan.map_id}: frame out of order: last committed is {last}, got {plan.frame_idx}; "
            f"frames must be committed in increasing index"
        )
    layers = tx.run(cypher.load("store/commit_layers"), commit=layers_params(plan, last)).single()
    _check_written(tx, plan, "segments", layers, ("segments_written",), ("object_id",))
    if fault_hook is not None:
        fault_hook("segments")
    rel = tx.run(
        cypher.load("store/commit_relations"), commit=relations_params(plan, plan.delta_hash.result())
    ).single()
    _check_written(tx, plan, "merges", rel, ("merges_written",), ("absorbed", "into"))
    _check_written(
        tx, plan, "predicates", rel, ("predicates_updated", "predicates_created"), ("subject", "object")
    )
    if fault_hook is not None:
        fault_hook("relations")
    assert layers is not None
    return CommitResult(
        frame_idx=plan.frame_idx, applied=True, embeddings_queued=int(layers["embeddings_queued"])
    )


def _check_lease(plan: CommitPlan, rec: Record, owner: str | None) -> None:
    held_by, expires, now = rec["lease_owner"], rec["lease_expires"], rec["now"]
    live = held_by is not None and expires is not None and expires > now
    if owner is None or (live and held_by == owner):
        return
    if not live:
        why = "no live lease is held (acquire it first)"
    else:
        why = f"the live lease is held by {held_by!r} for {(expires - now) / 1000:.1f} s more"
    raise LeaseHeld(f"map {plan.map_id}: writer {owner!r} may not commit frame {plan.frame_idx}: {why}")


_UNKNOWN = {
    "segments": "segments are assigned to objects that neither this delta nor the map holds: {}; put each new "
    "object's state in delta.objects",
    "merges": "merges name unknown objects: {}",
    "predicates": "predicates name unknown objects: {}",
}


def _check_written(
    tx: ManagedTransaction,
    plan: CommitPlan,
    what: str,
    rec: Record | None,
    counts: tuple[str, ...],
    id_keys: tuple[str, ...],
) -> None:
    """A statement wrote every row of ``what``, or some row names an object the map does not hold."""
    planned: list[rows.Row] = getattr(plan, what)
    if rec is not None and sum(int(rec[c]) for c in counts) == len(planned):
        return
    ids = {r[k] for r in planned for k in id_keys}
    found = {
        r["id"] for r in tx.run(cypher.load("store/missing_objects"), ids=sorted(ids), map_id=plan.map_id)
    }
    detail = _UNKNOWN[what].format(sorted(ids - found))
    raise InvalidInput(f"map {plan.map_id} frame {plan.frame_idx}: {detail}")


def dry_run_plan(map_id: str) -> CommitPlan:
    """An empty plan under a frame uid no frame can have, for ``MapStore.warm_up``."""
    done: Future[str] = Future()
    done.set_result("")
    return CommitPlan(
        map_id=map_id,
        frame_idx=0,
        delta_hash=done,
        frame_props={},
        objects=[],
        segments=[],
        merges=[],
        predicates=[],
        predicates_removed=[],
        next_object_seq=0,
        up=None,
        # Frame uids end in a number, so the dry run never meets a committed frame.
        frame_uid=f"{map_id}:warm-up",
    )
