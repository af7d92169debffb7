"""The console's reads: a map as a drawable scene (downsampled points, oriented boxes, predicates), its frames,
its live status and every object's similarity to a text.

Large maps stay light in the browser because the server thins them: a scene carries at most ``point_budget``
points (voxel centres). Each object keeps a share of the budget proportional to its size (``MIN_POINTS`` at
least), chosen by the mapper's consistent hash (``service.mapping.geometry.cap_keys``): the cells that
survive are a function of the cell alone, so scrubbing the timeline or following a live map does not make the
points flicker, and an object that grows keeps the points it had.
"""

# ruff: noqa: F821  (jaxtyping shape strings are not forward references)
from __future__ import annotations

import base64
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from jaxtyping import Float, Int

import cypher
from service.api.console import models
from service.mapping import geometry
from service.records import PREDICATES
from service.store.codec import voxels_from_bytes
from service.store.repository import MapStore, object_seq

POINT_BUDGET = 150_000
"""Points a scene carries by default (about 1.8 MB of float32, drawn in one call)."""
MAX_POINT_BUDGET = 2_000_000
MIN_POINTS = 16
"""Points an object keeps at least when the map is thinned, so that a small object stays visible."""
STATUS_WINDOW = 10
"""Frames over which the live panel measures the commit rate."""


@dataclass(frozen=True)
class Cloud:
    """One object as the scene draws it: summary fields and its voxel cells."""

    id: str
    first_frame: int
    last_frame: int
    n_obs: int
    centroid: Float[np.ndarray, "3"]
    bbox_min: Float[np.ndarray, "3"]
    bbox_max: Float[np.ndarray, "3"]
    cells: Int[np.ndarray, "M 3"]


def thin_clouds(cells: Sequence[np.ndarray], budget: int, min_points: int = MIN_POINTS) -> list[np.ndarray]:
    """Each object's cells thinned so that all of them together hold about ``budget`` cells at most.

    Nothing is thinned when the map fits the budget. Otherwise object i may keep
    ``max(min_points, budget * n_i / N)`` cells, chosen by consistent hashing: each halving keeps the cells
    whose hash has one more low zero bit, so an object ends with about half its share to its share, and the
    same cells survive whatever else is in the map.

    Shapes:
        cells: K arrays (M_i, 3) int -> K arrays (m_i, 3) int32, m_i <= M_i.
    """
    sizes = [len(c) for c in cells]
    total = sum(sizes)
    out = [np.asarray(c, dtype=np.int32).reshape(-1, 3) for c in cells]
    if total <= budget:
        return out
    for i, (c, n) in enumerate(zip(out, sizes, strict=True)):
        cap = max(min_points, budget * n // total)
        if n > cap:
            keys, _ = geometry.cap_keys(geometry.pack(c), 0, cap)
            out[i] = geometry.unpack(keys).astype(np.int32)
    return out


def oriented_boxes(
    points: Float[np.ndarray, "N 3"], starts: Int[np.ndarray, "K"]
) -> tuple[Float[np.ndarray, "K 3"], Float[np.ndarray, "K 3"], Float[np.ndarray, "K"]]:
    """Gravity-aligned oriented boxes of K clouds stored one after the other: (centres, sizes, yaws).

    The yaw is the principal axis of the horizontal spread, as in ``service.mapping.geometry.descriptors``
    (whose centre and sides these are); a footprint without a principal axis gets yaw 0.

    Shapes:
        points: (N, 3), starts: (K,) with starts[0] == 0 and every cloud non-empty -> (K, 3), (K, 3), (K,).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    st = np.asarray(starts, dtype=np.int64).reshape(-1)
    if st.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
    desc = geometry.descriptors(p, st)
    n = np.diff(np.append(st, p.shape[0])).astype(np.float64)
    seg = np.repeat(np.arange(st.size), n.astype(np.int64))
    dx = p[:, 0] - (np.add.reduceat(p[:, 0], st) / n)[seg]
    dy = p[:, 1] - (np.add.reduceat(p[:, 1], st) / n)[seg]
    cxx, cyy, cxy = (np.add.reduceat(v, st) for v in (dx * dx, dy * dy, dx * dy))
    aniso = np.hypot(cxx - cyy, 2.0 * cxy)
    yaw = np.where(aniso > 1e-9 * (cxx + cyy), 0.5 * np.arctan2(2.0 * cxy, cxx - cyy), 0.0)
    return desc[:, 0:3].astype(np.float64), desc[:, 6:9].astype(np.float64), yaw


def build_scene(
    map_id: str,
    as_of: int | None,
    voxel_size: float,
    clouds: Sequence[Cloud],
    predicates: Sequence[models.ScenePredicate],
    point_budget: int,
) -> models.ScenePublic:
    """The scene record of ``clouds``: thinned points (voxel centres, metres) and a box per object."""
    kept = thin_clouds([c.cells for c in clouds], point_budget)
    counts = np.asarray([len(k) for k in kept], dtype=np.int64)
    drawn = [i for i, n in enumerate(counts) if n > 0]
    pts = (
        (np.concatenate([kept[i] for i in drawn]).astype(np.float64) + 0.5) * voxel_size
        if drawn
        else np.zeros((0, 3))
    )
    starts = np.concatenate([[0], np.cumsum(counts[drawn])[:-1]]).astype(np.int64) if drawn else np.zeros(0)
    centres, sizes, yaws = oriented_boxes(pts, starts)
    box_of = {i: j for j, i in enumerate(drawn)}
    objects = []
    for i, c in enumerate(clouds):
        j = box_of.get(i)
        obb = (
            models.OrientedBox(center=centres[j].tolist(), size=sizes[j].tolist(), yaw=float(yaws[j]))
            if j is not None
            else models.OrientedBox(center=c.centroid.tolist(), size=[0.0, 0.0, 0.0], yaw=0.0)
        )
        objects.append(
            models.SceneObject(
                id=c.id,
                first_frame=c.first_frame,
                last_frame=c.last_frame,
                n_obs=c.n_obs,
                centroid=[float(v) for v in c.centroid],
                bbox_min=[float(v) for v in c.bbox_min],
                bbox_max=[float(v) for v in c.bbox_max],
                obb=obb,
                n_voxels=len(c.cells),
                n_points=int(counts[i]),
            )
        )
    return models.ScenePublic(
        map_id=map_id,
        as_of=as_of,
        voxel_size=voxel_size,
        point_budget=point_budget,
        n_voxels=int(sum(len(c.cells) for c in clouds)),
        objects=objects,
        points=base64.b64encode(pts.astype("<f4").tobytes()).decode("ascii"),
        predicates=list(predicates),
    )


def _seq_key(map_id: str, object_id: str) -> tuple[int, str]:
    seq = object_seq(map_id, object_id)
    return (seq if seq is not None else -1, object_id)


class ConsoleReader:
    """The console's read queries over one READ session and the shared ``MapStore`` (history reads)."""

    def __init__(self, session: Any, store: MapStore) -> None:
        self.session = session
        self.store = store

    def _rows(self, name: str, **params: Any) -> list[dict[str, Any]]:
        # dict(zip(...)), not Record.data(): data() walks every value recursively, voxel bytes byte by byte
        # (8 of the 9 seconds of a 1,000-object scene).
        text = cypher.load(name)
        return self.session.execute_read(
            lambda tx: [dict(zip(r.keys(), r.values(), strict=True)) for r in tx.run(text, params)]
        )

    def scene(self, map_id: str, as_of: int | None, point_budget: int = POINT_BUDGET) -> models.ScenePublic:
        """The map now (``as_of`` None) or as it was after frame ``as_of``, ready to draw.

        Raises:
            NotFound: no such map.
        """
        spec = self.store.get_map(map_id)
        if as_of is None:
            clouds = [
                Cloud(
                    id=r["id"],
                    first_frame=r["first_frame"],
                    last_frame=r["last_frame"],
                    n_obs=r["n_obs"],
                    centroid=np.asarray(r["centroid"], dtype=np.float32),
                    bbox_min=np.asarray(r["bbox_min"], dtype=np.float32),
                    bbox_max=np.asarray(r["bbox_max"], dtype=np.float32),
                    cells=voxels_from_bytes(r["voxels"]),
                )
                for r in self._rows("console/scene_objects", map_id=map_id)
            ]
            clouds.sort(key=lambda c: _seq_key(map_id, c.id))
        else:
            clouds = [
                Cloud(
                    s.id, s.first_frame, s.last_frame, s.n_obs, s.centroid, s.bbox_min, s.bbox_max, s.voxels
                )
                for s in self.store.objects_as_of(map_id, as_of)
            ]
        predicates = [
            models.ScenePredicate(**r)
            for r in self._rows(
                "console/predicates_as_of", map_id=map_id, as_of=as_of, predicate_types=list(PREDICATES)
            )
        ]
        return build_scene(map_id, as_of, spec.voxel_size, clouds, predicates, point_budget)

    def frames(self, map_id: str, since: int | None = None) -> models.FramesPublic:
        """The map's committed frames (after ``since`` when given), in index order.

        Raises:
            NotFound: no such map.
        """
        self.store.get_map(map_id)
        rows = self._rows("console/frames", map_id=map_id)
        frames = [models.FramePublic(**r) for r in rows if since is None or r["idx"] > since]
        return models.FramesPublic(map_id=map_id, frames=frames)

    def status(self, map_id: str) -> models.StatusPublic:
        """Last frame, alive objects, the writer lease while it is live, and the recent commit rate.

        Raises:
            NotFound: no such map.
        """
        self.store.get_map(map_id)
        r = self._rows("console/map_status", map_id=map_id, window=STATUS_WINDOW)[0]
        now = int(r["now_ms"])
        live = r["lease_owner"] is not None and r["lease_expires"] is not None and r["lease_expires"] > now
        recent = [int(t) for t in r["recent_committed_ms"] if t is not None]
        span_s = (max(recent) - min(recent)) / 1000.0 if len(recent) >= 2 else 0.0
        return models.StatusPublic(
            map_id=map_id,
            last_frame=r["last_frame"],
            n_objects=int(r["n_objects"]),
            lease_owner=r["lease_owner"] if live else None,
            lease_expires_in_s=(r["lease_expires"] - now) / 1000.0 if live else None,
            frames_per_s=(len(recent) - 1) / span_s if span_s > 0 else None,
            last_commit_age_s=(now - recent[0]) / 1000.0 if recent else None,
        )

    def similarity(
        self, map_id: str, vector: Float[np.ndarray, "E"], as_of: int | None
    ) -> list[models.Similarity]:
        """Cosine similarity of every object alive now (or after frame ``as_of``) to ``vector``, best first."""
        vec = np.asarray(vector, dtype=np.float32)
        if as_of is None:
            rows = self._rows("console/similarity_now", map_id=map_id, vector=[float(v) for v in vec])
            scored = [(r["id"], 2.0 * float(r["score"]) - 1.0) for r in rows]
        else:
            snaps = [s for s in self.store.objects_as_of(map_id, as_of) if s.embedding.size == vec.size]
            emb = (
                np.stack([s.embedding for s in snaps]).astype(np.float32)
                if snaps
                else np.zeros((0, vec.size))
            )
            emb /= np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
            unit = vec / max(float(np.linalg.norm(vec)), 1e-12)
            scored = [(s.id, float(v)) for s, v in zip(snaps, emb @ unit, strict=True)]
        scored.sort(key=lambda t: (-t[1], _seq_key(map_id, t[0])))
        return [models.Similarity(id=i, score=s) for i, s in scored]
