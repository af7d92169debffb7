"""Workers that share the ingest spool: ``ssg drain``.

``ssg map --source spool:MAP`` maps one map; a fleet of identical workers (``docker compose up --scale
worker=N``) cannot each be told a map of its own. A draining worker instead looks at every map with frames
waiting in the spool, takes the first whose writer lease is free (most frames waiting first), maps its frames
under that lease as ``ssg map`` does, and gives the map back after ``turn_frames`` frames or ``idle_s`` seconds
without a new frame, then looks again. The lease is what shares the maps out: a map held by another worker
answers ``LeaseHeld`` at once (no wait) and is passed over, so N workers map N maps side by side, one writer per
map, and none waits behind another. Giving a map back between turns costs a state reload (``Worker.open``) and
keeps a long stream on one map from starving the others when there are more maps than workers.

Everything that makes one worker safe holds per turn: a frame is acknowledged only once committed, a killed
worker's lease expires and the next turn resumes after the last committed frame, commits are idempotent.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from service.errors import Conflict, InvalidInput, LeaseHeld
from service.mapping.config import MappingConfig
from service.spool import Spool, SpoolSource
from service.worker import FramePipeline, Worker, WorkerOptions, WorkerReport

log = logging.getLogger("service.worker")


@dataclass(frozen=True)
class DrainOptions:
    """How a draining worker shares the spool's maps with the others."""

    follow: bool = False
    """Keep looking for frames when none is waiting (a service); without it, stop once no map it can take has
    frames waiting."""
    turn_frames: int | None = 64
    """Frames of one map per turn before the map is given back (``None``: until the map goes quiet)."""
    idle_s: float = 5.0
    """A map with no new frame for this long is given back (its frames waiting are all mapped)."""
    poll_s: float = 0.5
    """With ``follow``, how often to look again when no map could be taken."""

    def __post_init__(self) -> None:
        if self.turn_frames is not None and self.turn_frames < 1:
            raise InvalidInput(f"turn_frames must be at least 1 (or unset), got {self.turn_frames}")
        if self.idle_s < 0 or self.poll_s <= 0:
            raise InvalidInput(f"idle_s must be >= 0 and poll_s > 0, got {self.idle_s} and {self.poll_s}")


@dataclass
class DrainReport:
    """What a draining worker did: one ``WorkerReport`` per turn, and the maps it passed over."""

    turns: list[WorkerReport] = field(default_factory=list)
    held_elsewhere: int = 0
    """Times a map with frames waiting was passed over because another worker held its lease."""
    refused: dict[str, str] = field(default_factory=dict)
    """Maps given up for this run, with why (a ``Conflict``: another spec or recording)."""

    @property
    def frames_committed(self) -> int:
        return sum(t.frames_committed for t in self.turns)

    def maps(self) -> list[str]:
        return sorted({t.map_id for t in self.turns})

    def summary(self) -> str:
        per_map: dict[str, int] = {}
        for t in self.turns:
            per_map[t.map_id] = per_map.get(t.map_id, 0) + t.frames_committed
        maps = ", ".join(f"{m} {n}" for m, n in sorted(per_map.items())) or "none"
        out = (
            f"drained {self.frames_committed} frames in {len(self.turns)} turns (frames per map: {maps}); "
            f"{self.held_elsewhere} times a map was held by another worker"
        )
        if self.refused:
            out += "; refused: " + "; ".join(f"{m}: {why}" for m, why in sorted(self.refused.items()))
        return out


def waiting_maps(spool_dir: Path) -> list[str]:
    """Maps with frames waiting in the spool, most waiting first (then by id)."""
    pending = [(n, m) for m, n in Spool(spool_dir).status().pending if n > 0]
    return [m for n, m in sorted(pending, key=lambda x: (-x[0], x[1]))]


def drain(
    store: Any,
    spool_dir: Path,
    pipeline: FramePipeline,
    mapping: MappingConfig,
    options: WorkerOptions | None = None,
    drain_options: DrainOptions | None = None,
    *,
    stop: threading.Event | None = None,
    report: DrainReport | None = None,
) -> DrainReport:
    """Map the spool's waiting frames, map by map, sharing the maps with other draining workers.

    Args:
        store: the ``MapStore``.
        spool_dir: the API's ingest spool.
        pipeline: the perception, built once for every map.
        mapping: the mapping settings of every map.
        options: the worker's options (its lease wait is set to 0 here: a held map is passed over).
        drain_options: turns, idleness, polling (``DrainOptions``).
        stop: set it to stop after the current turn (or the current wait).
        report: filled as the turns end (a caller may read it after an interruption).

    Raises:
        StoreUnavailable: Neo4j stayed away longer than the retry policy allows.
    """
    d = drain_options or DrainOptions()
    turn_options = dataclasses.replace(options or WorkerOptions(), lease_wait_s=0.0, frames=d.turn_frames)
    stop = stop or threading.Event()
    report = report if report is not None else DrainReport()
    while not stop.is_set():
        took = False
        for map_id in waiting_maps(spool_dir):
            if stop.is_set():
                break
            if map_id in report.refused:
                continue
            turn = WorkerReport(map_id=map_id)
            source = SpoolSource(spool_dir, map_id, follow=True, idle_timeout_s=d.idle_s)
            try:
                Worker(store, map_id, pipeline, mapping, turn_options, turn).run(source)
            except LeaseHeld:
                report.held_elsewhere += 1
                continue
            except Conflict as exc:
                report.refused[map_id] = str(exc)
                log.error("map %s: not mapped by this worker: %s", map_id, exc)
                continue
            took = True
            report.turns.append(turn)
            log.info("turn done: %s", turn.summary())
        if not took:
            if not d.follow:
                break
            stop.wait(d.poll_s)
    return report
