"""The mapping worker: frames -> pipeline -> mapper -> one Neo4j transaction per frame, crash-safe.

A ``Worker`` takes the map's writer lease, rehydrates the mapper from the store (``load_state``), skips the
frames already committed, and for each further frame runs perception, association and ``commit_frame``;
``WorkerOptions`` says how (lease, retries, frame limit, progress, commit hook).

Perception runs one frame ahead (``WorkerOptions.pipeline_depth``): a thread perceives frame n+1 while frame n
is associated and committed on the calling thread (``service.prefetch``, a bounded queue: perception waits when
the commits fall behind); with ``mapping.eviction.read_ahead``, once frame n is associated, frame n+1's start,
if perceived already, runs beside frame n's commit (``Mapper.prefetch``: the read-back of its evicted objects). Frames are still associated and committed in source order, and a frame is
acknowledged (to the spool, ``on_commit``) only once committed, so a result still in the queue when the process
dies is simply perceived again by the next run.

Crash safety rests on three facts: the mapper is a pure function of the stored state and the frames it is
fed (so a restarted worker rebuilds exactly the deltas an uninterrupted one would have made), frames are
committed in index order, one transaction each, and ``commit_frame`` is idempotent per frame index (a delta
whose commit outcome is unknown is simply sent again). When Neo4j is unreachable the worker waits with
exponential backoff and retries the same delta; it never skips a frame.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np

from service.errors import Conflict, InvalidInput, LeaseHeld, PoisonFrame
from service.lease import WriterLease, default_owner
from service.mapping.config import MappingConfig
from service.mapping.eviction import IdleBoxes, StoreLoader, resume_since
from service.mapping.labels import Vocabulary, vocabulary_from_config
from service.mapping.mapper import Mapper
from service.pipeline.config import PRESETS
from service.pipeline.protocols import TextEncoder
from service.pipeline.thumbnails import BestViews
from service.prefetch import Prefetch
from service.records import Frame, FrameDelta, LocalGraph, MapSpec, MapState, SourceIdentity
from service.retry import RetryPolicy, _transient_errors, with_retry
from service.sources import SourceOptions
from service.store.indexer import EmbeddingIndexer

T = TypeVar("T")
log = logging.getLogger(__name__)

MAX_CONSECUTIVE_POISON = 5
"""Frames in a row that fail in perception or association before the worker stops instead of moving more to
dead letter: so many in a row point at the worker (a model, a setting), not at the frames."""
_POISON = (InvalidInput, ValueError, ArithmeticError, IndexError, TypeError, RuntimeError)
"""What perception, association or a commit's validation raise on a frame that will fail the same way again."""


class FramePipeline(Protocol):
    """What the worker needs of the perception pipeline (``service.pipeline.pipeline.Pipeline``)."""

    @property
    def semantic_dim(self) -> int: ...

    @property
    def dense_dim(self) -> int: ...

    @property
    def encoder_name(self) -> str: ...

    @property
    def voxel_size(self) -> float: ...

    def process(self, frame: Frame) -> LocalGraph: ...


@runtime_checkable
class HasTextEncoder(Protocol):
    """A pipeline that gives the text encoder of its embedding space (object labels need it)."""

    def text_encoder(self) -> TextEncoder: ...


@dataclass
class WorkerReport:
    """What a run did."""

    map_id: str
    frames_seen: int = 0
    frames_committed: int = 0
    frames_skipped: int = 0
    """Frames at or before the last committed index (already in the map)."""
    commits_already_applied: int = 0
    """Commits answered "already applied" (a retried commit whose first try had landed)."""
    frames_dead_lettered: int = 0
    """Frames moved to the spool's dead-letter folder (``PoisonFrame``)."""
    retries: int = 0
    """Retries of store calls: the worker's own (backoff while Neo4j is away) and the driver's inside a commit's
    managed transaction (``CommitResult.attempts`` - 1)."""
    objects: int = 0
    last_frame: int | None = None
    elapsed_s: float = 0.0
    backend_ms: list[float] = field(default_factory=list)
    """Association + refinement + predicates + commit, per committed frame."""
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    embeddings_indexed: int = 0
    """Vector-index copies the run's ``EmbeddingIndexer`` wrote (off the commit path)."""
    freshness_ms: list[float] = field(default_factory=list)
    """From reading a frame off the source to its commit, per committed frame."""

    def frames_per_s(self) -> float:
        return self.frames_committed / self.elapsed_s if self.elapsed_s > 0 else 0.0

    def summary(self) -> str:
        p = (
            (lambda q: float(np.percentile(self.backend_ms, q)))
            if self.backend_ms
            else (lambda q: float("nan"))
        )
        return (
            f"map {self.map_id}: {self.frames_committed} frames committed, {self.frames_skipped} already in the map, "
            f"{self.objects} objects, last frame {self.last_frame}, {self.frames_per_s():.2f} frames/s, "
            f"backend p50 {p(50):.1f} ms p95 {p(95):.1f} ms, "
            + (f"{self.frames_dead_lettered} frames to dead letter, " if self.frames_dead_lettered else "")
            + f"{self.retries} retries"
        )


def build_pipeline(
    preset: str, config_file: Path | None = None, up: tuple[float, float, float] | str | None = None
) -> FramePipeline:
    """The perception pipeline of a preset (``service.pipeline.config.PRESETS``); ``up`` (the map's resolved
    ``mapping.up``) is the support split's where its config leaves it unset.

    Raises:
        InvalidInput: unknown preset.
    """
    if preset not in PRESETS:
        raise InvalidInput(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    from service.pipeline.config import PipelineConfig
    from service.pipeline.config import preset as pipeline_preset
    from service.pipeline.pipeline import Pipeline

    cfg = pipeline_preset(preset)
    if config_file is not None:
        from service.mapping.config import read_config_file

        section = read_config_file(config_file).get("pipeline")
        if section is not None:
            cfg = PipelineConfig.parse(section, where=f"{config_file} [pipeline]")
    if up is not None and cfg.support_split.up is None:
        cfg = cfg.model_copy(update={"support_split": cfg.support_split.model_copy(update={"up": up})})
    return Pipeline.from_config(cfg)


def open_frames(
    source_spec: str,
    *,
    spool_dir: Path | None = None,
    follow: bool = False,
    options: SourceOptions | None = None,
) -> Iterable[Frame]:
    """A frame source: ``spool:MAP_ID`` (the API's ingest spool) or anything ``service.sources.open_source`` reads.

    Raises:
        InvalidInput: a bad source, or source ``options`` given for the spool (its frames are mapped as ingested).
    """
    options = options or SourceOptions()
    if source_spec.startswith("spool:"):
        from service.config import get_settings
        from service.spool import SpoolSource

        if not options.is_default():
            raise InvalidInput(
                f"{source_spec}: the source options (--stride, --start, --end, --depth-scale, -o) apply to "
                "recordings; spooled frames are mapped as they were ingested"
            )
        map_id = source_spec.partition(":")[2]
        return SpoolSource(spool_dir or get_settings().api.spool_dir, map_id, follow=follow)
    return options.open(source_spec)


def _progress(enabled: bool, total: int | None) -> Any:
    """The progress bar, on a terminal only (elsewhere ``WorkerOptions.log_every`` log lines say the same)."""
    from tqdm import tqdm

    shown = enabled and sys.stderr.isatty()
    return tqdm(total=total, unit="frame", disable=not shown, dynamic_ncols=True, leave=True)


@dataclass(frozen=True)
class WorkerOptions:
    """How a worker runs: everything but what it maps (map, pipeline, mapping settings) and where it writes."""

    name: str = ""
    """A new map's human-readable name (default: its id)."""
    owner: str | None = None
    """The writer's lease owner name (default: ``default_owner()``)."""
    lease_ttl_s: float = 30.0
    """Lease lifetime; renewed every third of it."""
    lease_wait_s: float | None = None
    """How long to wait for another writer's live lease (default: one ttl plus 5 s, enough for the lease of a
    killed worker to expire)."""
    retry: RetryPolicy = field(default_factory=RetryPolicy)
    """Backoff while the store is away."""
    frames: int | None = None
    """Stop after this many frames of the source (counting skipped ones); ``None``: all."""
    progress: bool = False
    """Show a progress bar (when stderr is a terminal)."""
    log_every: int = 50
    """When stderr is not a terminal, log a progress line every this many committed frames."""
    on_commit: Callable[[int], None] | None = None
    """Called with each committed frame index (tests use it to kill the process mid-run)."""
    pipeline_depth: int = 2
    """Frames perceived ahead of the commits at most (on a perception thread); 0: perceive, associate and
    commit one frame after the other on the calling thread."""
    source: SourceIdentity | None = None
    """The recording the frames come from (``service.sources.identity.identify``): recorded on a new map, and
    a map made from another recording is refused (Conflict). None: not checked (the ingest spool)."""

    def __post_init__(self) -> None:
        if self.pipeline_depth < 0:
            raise InvalidInput(f"pipeline_depth must be >= 0, got {self.pipeline_depth}")

    @property
    def lease_wait(self) -> float:
        return self.lease_ttl_s + 5.0 if self.lease_wait_s is None else self.lease_wait_s


class Worker:
    """One writer of one map: opened (schema, map, lease, rehydrated mapper), stepped frame by frame, closed.

    ``step(frame)`` is the loop body: skip a frame already in the map, else perceive, associate, commit (with
    retries and lease renewal) and account for it. ``run(frames)`` is open, step over a source, close.

    Args:
        store: the write side (``MapStore``).
        map_id: the map to write.
        pipeline: the perception pipeline (its encoder and dims make the map's spec).
        mapping: the association settings.
        options: lease, retries, frame limit, progress bar, commit hook.
        report: where the counts go (default: a new one; pass one to count the retries of connecting first).
    """

    def __init__(
        self,
        store: Any,
        map_id: str,
        pipeline: FramePipeline,
        mapping: MappingConfig,
        options: WorkerOptions | None = None,
        report: WorkerReport | None = None,
    ) -> None:
        self.store, self.map_id, self.pipeline, self.mapping = store, map_id, pipeline, mapping
        self.options = options or WorkerOptions()
        self.name = self.options.name or map_id
        self.policy = self.options.retry
        self.report = report or WorkerReport(map_id=map_id)
        owner = self.options.owner or default_owner()
        self.lease = WriterLease(store, map_id, owner, self.options.lease_ttl_s, self.policy, self.report)
        self.mapper: Mapper | None = None
        self._spec: MapSpec | None = None
        self._vocab: Vocabulary | None = None
        self.committed: int | None = None
        self._indexer: EmbeddingIndexer | None = None
        self._views = BestViews()
        self._ahead: Prefetch[Frame, _Perceived] | None = None
        """The perception thread's results (``_drive``), whose next one a frame's read-back may start on."""

    def _retry(self, fn: Callable[[], T], what: str) -> T:
        return with_retry(fn, what, self.policy, self.report)

    def run(self, frames: Iterable[Frame]) -> WorkerReport:
        """Map ``frames`` into the map, resuming after its last committed frame; returns the report.

        Raises:
            LeaseHeld: another live writer holds the map.
            Conflict: the map was made with another spec, or someone else wrote it meanwhile.
            StoreUnavailable: Neo4j stayed away longer than the retry policy allows.
        """
        t_start = time.monotonic()
        try:
            self.open(self.options.lease_wait)
            try:
                self._drive(frames)
            finally:
                self.close()
        finally:
            self.report.elapsed_s = time.monotonic() - t_start
        return self.report

    def open(self, lease_wait_s: float) -> None:
        """Apply the schema, create or check the map, take its lease, rehydrate the mapper, start the indexer.

        Raises:
            LeaseHeld: another live writer holds the map after ``lease_wait_s``.
            Conflict: the map exists with another spec.
        """
        pipe = self.pipeline
        self._retry(lambda: self.store.apply_schema(int(pipe.semantic_dim)), "schema")
        spec = MapSpec(
            map_id=self.map_id,
            encoder=str(pipe.encoder_name),
            semantic_dim=int(pipe.semantic_dim),
            dense_dim=int(pipe.dense_dim),
            voxel_size=float(pipe.voxel_size),
            name=self.name,
        )
        self._spec = self._retry(lambda: self.store.ensure_map(spec), "ensure_map")
        self.lease.acquire(lease_wait_s)
        try:
            source = self.options.source
            if source is not None:
                self._retry(lambda: self.store.claim_source(self.map_id, source), "source")
            self._vocab = self._vocabulary()
            self._rehydrate()
            self._views = BestViews(
                self._retry(lambda: self.store.thumbnail_scores(self.map_id), "thumbnails")
            )
            # Writes the vector index's copies of what the commits queue, beside them (stopped in close).
            self._indexer = EmbeddingIndexer(self.store, self.map_id)
            self.lease.start_heartbeat()
        except BaseException:
            self.lease.release()
            raise
        log.info(
            "map %s: writer %s holds the lease; %s, %d objects",
            self.map_id,
            self.lease.owner,
            "new map" if self.committed is None else f"resuming after frame {self.committed}",
            0 if self.mapper is None else self.mapper.n_objects,
        )

    def _vocabulary(self) -> Vocabulary | None:
        """The map's label vocabulary embedded by the pipeline's text encoder (none for a pipeline without one)."""
        if not isinstance(self.pipeline, HasTextEncoder):
            return None
        return vocabulary_from_config(self.mapping.labels, self.pipeline.text_encoder().encode_text)

    def _rehydrate(self) -> None:
        """The mapper from the stored map alone (its last committed frame)."""
        assert self._spec is not None
        state, idle = self._retry(self._load_state, "load_state")
        loader = StoreLoader(self.store, self.map_id)  # evicted objects come back from the store
        self.mapper = Mapper(
            self._spec, self.mapping, state, vocabulary=self._vocab, loader=loader, idle=idle
        )
        self.committed = state.last_frame

    def _load_state(self) -> tuple[MapState, IdleBoxes | None]:
        """The stored state; with eviction only the objects seen lately, and the others' boxes."""
        since = resume_since(self.mapping, self.store.last_frame(self.map_id))
        if since is None:
            return self.store.load_state(self.map_id), None
        state, ids, lo, hi = self.store.load_recent_state(self.map_id, since)
        return state, IdleBoxes(ids, lo, hi)

    def step(self, frame: Frame) -> bool:
        """Perceive, map and commit one frame on this thread; returns False for a frame already in the map."""
        return self._integrate(self._perceive(frame))

    def _perceive(self, frame: Frame) -> _Perceived:
        """The frame's local graph (None for a frame already in the map), timed from now."""
        read_at = time.perf_counter()
        if self._in_map(frame):
            return _Perceived(frame, None, read_at, 0.0)
        try:
            local = self.pipeline.process(frame)
        except _POISON as exc:  # handed to _integrate: raised here it would end the perception thread
            return _Perceived(frame, None, read_at, 0.0, error=exc)
        return _Perceived(frame, local, read_at, (time.perf_counter() - read_at) * 1e3)

    def _in_map(self, frame: Frame) -> bool:
        return self.committed is not None and frame.frame_idx <= self.committed

    def _integrate(self, item: _Perceived) -> bool:
        """Associate and commit a perceived frame; False for a frame already in the map (skipped)."""
        assert self.mapper is not None and self._indexer is not None, "open the worker first"
        report = self.report
        report.frames_seen += 1
        frame = item.frame
        if item.error is not None:
            raise PoisonFrame(frame.frame_idx, item.error) from item.error
        if item.local is None or self._in_map(frame):
            report.frames_skipped += 1
            return False
        not_poison: tuple[type[BaseException], ...] = (*_transient_errors(), LeaseHeld, Conflict, MemoryError)
        try:
            t0 = time.perf_counter()
            delta = self.mapper.integrate(item.local)
            nxt = self._ahead.peek() if self._ahead is not None and self.mapping.eviction.read_ahead else None
            if nxt is not None and nxt.local is not None:  # perceived: its read-back runs beside the commit
                self.mapper.prefetch(nxt.local)
            t1 = time.perf_counter()
            self.lease.keep()
            result = self._commit(delta)
        except not_poison:
            raise
        except _POISON as exc:
            # The mapper may hold part of this frame's change: rebuild it from the store, which holds none of it.
            self._rehydrate()
            raise PoisonFrame(frame.frame_idx, exc) from exc
        t2 = time.perf_counter()
        report.retries += max(result.attempts - 1, 0)
        if result.applied:
            self._indexer.queued(result.embeddings_queued)
        else:
            report.commits_already_applied += 1
        self._keep_thumbnails(frame, delta)
        self.committed = frame.frame_idx
        report.frames_committed += 1
        report.backend_ms.append((t2 - t0) * 1e3)
        report.freshness_ms.append((time.perf_counter() - item.read_at) * 1e3)
        stages = (("perception", item.perception_ms), *delta.timings_ms)
        for stage, ms in (*stages, ("mapping", (t1 - t0) * 1e3), ("commit", (t2 - t1) * 1e3)):
            report.stage_ms.setdefault(stage, []).append(ms)
        report.last_frame = self.committed
        report.objects = self.mapper.n_objects
        return True

    def _commit(self, delta: FrameDelta) -> Any:
        """Commit one delta, retrying through outages; re-takes a lease that expired while Neo4j was away."""
        store, map_id, lease, committed = self.store, self.map_id, self.lease, self.committed

        def attempt() -> Any:
            return store.commit_frame(map_id, delta, lease_owner=lease.owner)

        try:
            return self._retry(attempt, "commit")
        except LeaseHeld:
            # Our lease lapsed (a long outage). Take it again unless another writer holds it (then LeaseHeld),
            # and make sure nobody wrote the map in between: its last frame must still be ours.
            self._retry(lambda: store.acquire_lease(map_id, lease.owner, lease.ttl_s), "lease")
            lease.renewed_at = time.monotonic()
            last = self._retry(lambda: store.last_frame(map_id), "last_frame")
            if last not in (committed, delta.frame.frame_idx):
                raise Conflict(
                    f"map {map_id}: another writer committed up to frame {last} while this worker was at "
                    f"{committed}; run the worker again to continue from the stored map"
                ) from None
            return self._retry(attempt, "commit")

    def _keep_thumbnails(self, frame: Frame, delta: FrameDelta) -> None:
        """Store the best-view crops this committed frame improved (``service.pipeline.thumbnails``)."""
        kept = self._views.offer(frame, delta)
        if kept:
            owner = self.lease.owner
            self._retry(
                lambda: self.store.keep_thumbnails(self.map_id, kept, lease_owner=owner), "thumbnails"
            )

    def _drive(self, frames: Iterable[Frame]) -> None:
        """Step over the source (up to ``options.frames``), acknowledging each frame once it is in the map.

        With ``pipeline_depth`` > 0 a perception thread reads the source and perceives up to that many
        frames ahead; association and commits stay on this thread, in source order. A ``PoisonFrame`` goes to
        the source's dead-letter folder when it has one (the spool) and the run goes on;
        ``MAX_CONSECUTIVE_POISON`` of them in a row, or one from a source without a dead-letter folder, stop it.
        """
        limit, on_commit, depth = self.options.frames, self.options.on_commit, self.options.pipeline_depth
        total = len(frames) if hasattr(frames, "__len__") else None  # type: ignore[arg-type]
        if limit is not None:
            total = min(total, limit) if total is not None else limit
        bar = _progress(self.options.progress, total)
        bar_shown = not bar.disable
        t0 = time.monotonic()
        source = _take(self._read(frames), limit)
        ahead = Prefetch(source, self._perceive, depth=depth, name="ssg-perception") if depth else None
        self._ahead = ahead
        in_a_row = 0
        try:
            for item in ahead if ahead is not None else map(self._perceive, source):
                try:
                    committed = self._integrate(item)
                except PoisonFrame as poison:
                    in_a_row += 1
                    self._dead_letter(frames, poison, in_a_row)
                    bar.update(1)
                    continue
                in_a_row = 0
                _ack(frames, item.frame.frame_idx)
                if committed:
                    bar.set_postfix(objects=self.report.objects, frame=item.frame.frame_idx, refresh=False)
                bar.update(1)
                if committed and not bar_shown and self.report.frames_committed % self.options.log_every == 0:
                    self._log_progress(item.frame.frame_idx, total, time.monotonic() - t0)
                if committed and on_commit is not None:
                    on_commit(item.frame.frame_idx)
        except _SourceFailed as failed:
            raise self._read_error(failed.error) from failed.error
        finally:
            self._ahead = None
            if ahead is not None:
                ahead.close(timeout_s=5.0)
            bar.close()

    def _dead_letter(self, frames: Iterable[Frame], poison: PoisonFrame, in_a_row: int) -> None:
        """Move a poison frame to the source's dead-letter folder, or stop the run (see ``_drive``)."""
        dead_letter = getattr(frames, "dead_letter", None)
        if dead_letter is None:
            # A file the user gave: stop with what is wrong with it (its own traceback).
            raise (poison.__cause__ or poison) from None
        if in_a_row >= MAX_CONSECUTIVE_POISON:
            raise PoisonFrame(poison.frame_idx, poison.__cause__ or poison) from poison.__cause__
        dead_letter(poison.frame_idx, poison.reason)
        self.report.frames_dead_lettered += 1
        log.error("map %s: %s; moved to dead letter, going on", self.map_id, poison)

    def _log_progress(self, frame_idx: int, total: int | None, elapsed_s: float) -> None:
        r = self.report
        log.info(
            "map %s: frame %d committed (%d of %s frames seen), %d objects, %.2f frames/s",
            self.map_id,
            frame_idx,
            r.frames_seen,
            "?" if total is None else total,
            r.objects,
            r.frames_committed / elapsed_s if elapsed_s > 0 else 0.0,
        )

    def _read(self, frames: Iterable[Frame]) -> Iterator[Frame]:
        """The source's frames; a frame that cannot be read raises ``_SourceFailed`` (on the perception thread,
        before the frames ahead of it are committed: ``_drive`` says where the map stands once they are)."""
        it = iter(frames)
        while True:
            try:
                frame = next(it)
            except StopIteration:
                return
            except InvalidInput as exc:
                raise _SourceFailed(exc) from exc
            yield frame

    def _read_error(self, exc: InvalidInput) -> InvalidInput:
        held = "no frame yet" if self.committed is None else f"every frame up to {self.committed}"
        return InvalidInput(
            f"reading the source failed: {exc}. Map {self.map_id} holds {held}; rerunning the same "
            "command resumes from there (fix the frame's files, or pass --start past it)"
        )

    def close(self) -> None:
        """Drain the indexer, record the final counts, give the lease back."""
        try:
            if self._indexer is not None:
                self._indexer.close()
                self.report.embeddings_indexed = self._indexer.indexed
            if self.mapper is not None:
                self.report.objects = self.mapper.n_objects
            self.report.last_frame = self.committed
        finally:
            self.lease.release()


class _SourceFailed(Exception):
    """A frame of the source could not be read (``error`` says why)."""

    def __init__(self, error: InvalidInput) -> None:
        super().__init__(str(error))
        self.error = error


@dataclass(frozen=True)
class _Perceived:
    """A frame with its local graph (None: already in the map), when it was read and how long perception took."""

    frame: Frame
    local: LocalGraph | None
    read_at: float
    """``time.perf_counter()`` when the worker took the frame from its source."""
    perception_ms: float
    error: BaseException | None = None
    """What perception raised on the frame (a poison frame), for ``_integrate`` to raise in order."""


def _take(it: Iterable[Frame], n: int | None) -> Iterator[Frame]:
    for k, frame in enumerate(it):
        if n is not None and k >= n:
            return
        yield frame


def _ack(source: Any, frame_idx: int) -> None:
    ack = getattr(source, "ack", None)
    if ack is not None:
        ack(frame_idx)
