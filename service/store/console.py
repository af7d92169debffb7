"""The operator console's reads: ``ConsoleReader``, over one READ session, with no write methods.

What the console draws and follows that the API's other reads do not give: every object of a map (now or as of
a frame) with its voxel cells but without its embeddings, the live predicates as of a frame, the frames with
their camera poses, the live status (writer lease, commit rate), and every object's similarity to a vector.
History questions ("as of frame n") go through ``MapReader.objects_as_of``, so they are answered one way.
"""

# ruff: noqa: F821  (jaxtyping shape strings are not forward references)
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from jaxtyping import Float, Int
from neo4j import ManagedTransaction, Session

from service.errors import NotFound
from service.ids import ObjectId
from service.records import PREDICATES, MapSpec
from service.store import codec
from service.store.models import Scored
from service.store.reader import MapReader, rows_of

T = TypeVar("T")

STATUS_WINDOW = 10
"""Frames over which the live status measures the commit rate."""


@dataclass(frozen=True)
class Cloud:
    """One object as the console draws it: summary fields and its voxel cells."""

    id: str
    first_frame: int
    last_frame: int
    n_obs: int
    centroid: Float[np.ndarray, "3"]
    bbox_min: Float[np.ndarray, "3"]
    bbox_max: Float[np.ndarray, "3"]
    cells: Int[np.ndarray, "M 3"]
    has_thumbnail: bool = False


@dataclass(frozen=True)
class Edge:
    """A predicate live at the scene's frame."""

    subject: str
    predicate: str
    object: str
    score: float | None
    source: str | None
    first_frame: int | None


@dataclass(frozen=True)
class Scene:
    spec: MapSpec
    as_of: int | None
    clouds: tuple[Cloud, ...]
    """Alive objects, ordered by sequence number."""
    edges: tuple[Edge, ...]


@dataclass(frozen=True)
class FrameRecord:
    frame_idx: int
    t: float | None
    pose: tuple[float, ...] | None
    """16 floats, row-major camera-to-world."""
    committed_ms: int | None
    n_segments: int | None


@dataclass(frozen=True)
class MapStatus:
    map_id: str
    last_frame: int | None
    n_objects: int
    lease_owner: str | None
    """The writer holding a live lease, None when no lease is live."""
    lease_expires_in_s: float | None
    frames_per_s: float | None
    """Commit rate over the last ``STATUS_WINDOW`` frames; None under two frames."""
    last_commit_age_s: float | None


class ConsoleReader:
    """The console's read queries over one session opened with READ access (``Runtime.read_session()``)."""

    def __init__(self, session: Session) -> None:
        self._session = session
        self.maps = MapReader(session)

    def _read(self, work: Callable[[ManagedTransaction], T]) -> T:
        return self._session.execute_read(work)

    def _rows(self, name: str, **params: Any) -> list[dict[str, Any]]:
        return self._read(lambda tx: rows_of(tx, name, params))

    def scene(self, map_id: str, as_of: int | None) -> Scene:
        """The map now (``as_of`` None) or as it was after frame ``as_of``. Raises NotFound."""
        spec = self.maps.get_map(map_id)
        if as_of is None:
            clouds = sorted(
                (
                    Cloud(
                        id=r["id"],
                        first_frame=r["first_frame"],
                        last_frame=r["last_frame"],
                        n_obs=r["n_obs"],
                        centroid=np.asarray(r["centroid"], dtype=np.float32),
                        bbox_min=np.asarray(r["bbox_min"], dtype=np.float32),
                        bbox_max=np.asarray(r["bbox_max"], dtype=np.float32),
                        cells=codec.voxels_from_bytes(r["voxels"]),
                        has_thumbnail=bool(r["has_thumbnail"]),
                    )
                    for r in self._rows("console/scene_objects", map_id=map_id)
                ),
                key=lambda c: ObjectId.sort_key(c.id),
            )
        else:
            with_thumb = {r["id"] for r in self._rows("console/thumbnailed", map_id=map_id)}
            clouds = [
                Cloud(
                    s.id,
                    s.first_frame,
                    s.last_frame,
                    s.n_obs,
                    s.centroid,
                    s.bbox_min,
                    s.bbox_max,
                    s.voxels,
                    s.id in with_thumb,
                )
                for s in self.maps.objects_as_of(map_id, as_of)
            ]
        edges = tuple(
            Edge(**r)
            for r in self._rows(
                "console/predicates_as_of", map_id=map_id, as_of=as_of, predicate_types=list(PREDICATES)
            )
        )
        return Scene(spec=spec, as_of=as_of, clouds=tuple(clouds), edges=edges)

    def frames(self, map_id: str, since: int | None = None) -> list[FrameRecord]:
        """The map's committed frames (after ``since`` when given), in index order. Raises NotFound."""
        self.maps.get_map(map_id)
        return [
            FrameRecord(
                frame_idx=r["frame_idx"],
                t=r["t"],
                pose=tuple(r["pose"]) if r["pose"] is not None else None,
                committed_ms=r["committed_ms"],
                n_segments=r["n_segments"],
            )
            for r in self._rows("console/frames", map_id=map_id, since=-1 if since is None else since)
        ]

    def status(self, map_id: str) -> MapStatus:
        """Last frame, alive objects, the writer lease while it is live, the recent commit rate. Raises NotFound."""
        self.maps.get_map(map_id)
        r = self._rows("console/map_status", map_id=map_id, window=STATUS_WINDOW)[0]
        now = int(r["now_ms"])
        live = r["lease_owner"] is not None and r["lease_expires"] is not None and r["lease_expires"] > now
        recent = [int(t) for t in r["recent_committed_ms"] if t is not None]
        span_s = (max(recent) - min(recent)) / 1000.0 if len(recent) >= 2 else 0.0
        return MapStatus(
            map_id=map_id,
            last_frame=r["last_frame"],
            n_objects=int(r["n_objects"]),
            lease_owner=r["lease_owner"] if live else None,
            lease_expires_in_s=(r["lease_expires"] - now) / 1000.0 if live else None,
            frames_per_s=(len(recent) - 1) / span_s if span_s > 0 else None,
            last_commit_age_s=(now - recent[0]) / 1000.0 if recent else None,
        )

    def similarity(self, map_id: str, vector: Float[np.ndarray, "E"], as_of: int | None) -> list[Scored]:
        """Cosine similarity of every object alive now (or after frame ``as_of``) to ``vector``, best first."""
        vec = np.asarray(vector, dtype=np.float32)
        if as_of is None:
            found = self._rows("console/similarity_now", map_id=map_id, vector=[float(v) for v in vec])
            scored = [Scored(r["id"], 2.0 * float(r["score"]) - 1.0) for r in found]
        else:
            emb = self.maps.embeddings(map_id, as_of)
            m = emb.embeddings.astype(np.float32)
            ok = m.shape[1] == vec.size if m.ndim == 2 else False
            if not ok or not emb.ids:
                return []
            m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)
            unit = vec / max(float(np.linalg.norm(vec)), 1e-12)
            scored = [Scored(i, float(s)) for i, s in zip(emb.ids, m @ unit, strict=True)]
        return sorted(scored, key=lambda s: (-s.score, ObjectId.sort_key(s.object_id)))

    def thumbnail(self, object_id: str) -> bytes:
        """An object's best-view crop (JPEG).

        Raises:
            NotFound: no such object, or the worker kept no view of it.
        """
        rec = self._rows("console/thumbnail", object_id=object_id)[0]
        if not rec["found"]:
            raise NotFound(f"no object with id {object_id!r}; expected an id like '<map_id>:O<n>'")
        if rec["jpeg"] is None:
            raise NotFound(
                f"object {object_id} has no thumbnail: the worker keeps one from the first observation with a "
                "pixel box (maps made before thumbnails existed have none)"
            )
        return bytes(rec["jpeg"])
