"""A map as the console draws it: ``build_scene`` turns the read side's ``Scene`` (``service.store.console``)
into downsampled points, oriented boxes and predicates.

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

import numpy as np
from jaxtyping import Float, Int

from service.api.console import models
from service.mapping import geometry
from service.store.console import Scene

POINT_BUDGET = 150_000
"""Points a scene carries by default (about 1.8 MB of float32, drawn in one call)."""
MAX_POINT_BUDGET = 2_000_000
MIN_POINTS = 16
"""Points an object keeps at least when the map is thinned, so that a small object stays visible."""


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


def _mm(v: Float[np.ndarray, "3"]) -> list[float]:
    """Coordinates rounded to 0.1 mm: a scene of 10,000 objects is half the bytes with 4 decimals, not 17."""
    return [round(float(x), 4) for x in v]


def build_scene(scene: Scene, point_budget: int) -> models.ScenePublic:
    """The scene's response: thinned points (voxel centres, metres) and a box per object."""
    clouds = scene.clouds
    voxel_size = scene.spec.voxel_size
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
            models.OrientedBox(center=_mm(centres[j]), size=_mm(sizes[j]), yaw=round(float(yaws[j]), 5))
            if j is not None
            else models.OrientedBox(center=_mm(c.centroid), size=[0.0, 0.0, 0.0], yaw=0.0)
        )
        objects.append(
            models.SceneObject(
                id=c.id,
                first_frame=c.first_frame,
                last_frame=c.last_frame,
                n_obs=c.n_obs,
                centroid=_mm(c.centroid),
                bbox_min=_mm(c.bbox_min),
                bbox_max=_mm(c.bbox_max),
                obb=obb,
                n_voxels=len(c.cells),
                n_points=int(counts[i]),
                has_thumbnail=c.has_thumbnail,
            )
        )
    return models.ScenePublic(
        map_id=scene.spec.map_id,
        as_of=scene.as_of,
        voxel_size=voxel_size,
        point_budget=point_budget,
        n_voxels=int(sum(len(c.cells) for c in clouds)),
        objects=objects,
        points=base64.b64encode(pts.astype("<f4").tobytes()).decode("ascii"),
        predicates=[
            models.ScenePredicate(
                subject=e.subject,
                predicate=e.predicate,
                object=e.object,
                score=e.score,
                source=e.source,
                first_frame=e.first_frame,
            )
            for e in scene.edges
        ],
    )
