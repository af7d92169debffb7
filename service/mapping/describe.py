"""Object descriptions for agents: labels from the map's vocabulary, structural kind, gravity-aligned size.

``describe`` runs in the mapper on every alive object a frame writes (so descriptions follow the objects'
embeddings and geometry). The geometry is the predicate rules' measure of an object (``predicates.cells.Shape``) on an
fixed scattered sample of at most ``SAMPLE`` of its cells, in the map's up frame: ``size`` is the trimmed
gravity-aligned box's long and short horizontal side and its height, ``bottom`` and ``top`` its extent along
the up axis. The kind uses the predicate rules' thresholds
(``RulesPredicateConfig``): a floor is at least ``structure_min_m`` along both horizontal sides and at most
``structure_thin_m`` tall, a wall at least ``structure_min_m`` tall and long but at most ``structure_thin_m``
thick; a floor-like plane above the frame's camera is the ceiling.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.mapping.config import RulesPredicateConfig
from service.mapping.labels import Vocabulary
from service.mapping.predicates.rules import up_rotation
from service.records import ObjectDescription, ObjectState

SAMPLE = 512
"""Cells of an object's voxel set its size is measured on, at most (a fixed scattered sample)."""


def describe(
    states: Sequence[ObjectState],
    *,
    vocabulary: Vocabulary | None,
    voxel_size: float,
    up: tuple[float, float, float],
    camera: np.ndarray,
    rules: RulesPredicateConfig,
) -> tuple[ObjectDescription, ...]:
    """Descriptions of ``states`` (in their order).

    Args:
        vocabulary: the map's labels and their embeddings; ``None``: no labels.
        up: the map's up axis (world frame).
        camera: the frame's camera centre (world, metres), which tells a ceiling from a floor.
        rules: the structure thresholds (the predicate rules' settings).
    """
    states = [s for s in states if len(np.asarray(s.voxels).reshape(-1, 3))]
    if not states:
        return ()
    ranked = (
        vocabulary.rank(np.stack([s.semantic for s in states]))
        if vocabulary is not None
        else [((), ())] * len(states)
    )
    side, lo, hi = _boxes(states, voxel_size, up)
    u = np.asarray(up, np.float64) / np.linalg.norm(np.asarray(up, np.float64))
    cam_up = float(np.asarray(camera, np.float64).reshape(3) @ u)
    out = []
    for i, (st, (labels, scores)) in enumerate(zip(states, ranked, strict=True)):
        long_, short, h = (float(x) for x in side[i])
        kind = _kind(long_, short, h, rules)
        if kind == "floor" and lo[i] > cam_up:
            kind = "ceiling"
        out.append(
            ObjectDescription(
                object_id=st.id,
                labels=labels,
                label_scores=scores,
                vocabulary=vocabulary.name if vocabulary is not None else "",
                kind=kind,
                size=(round(long_, 4), round(short, 4), round(h, 4)),
                bottom=round(float(lo[i]), 4),
                top=round(float(hi[i]), 4),
            )
        )
    return tuple(out)


def _boxes(
    states: Sequence[ObjectState], vs: float, up: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, 3) sides (long, short, vertical), (K,) bottom and (K,) top of the objects' up-frame boxes, metres.

    The predicate rules' measure (``predicates.cells.Shape``) on a sample, for all objects at once: yaw from the
    principal horizontal axis, extents between the 2nd and 98th percentiles (nearest rank) along each axis (all
    cells below 100), so a few stray cells (flying pixels, a fragment merged in) do not make a wall thick.

    Shapes:
        -> (K, 3), (K,), (K,) float64.
    """
    k = len(states)
    pts = np.full((k, SAMPLE, 3), np.nan)
    n = np.zeros(k, dtype=np.int64)
    for i, s in enumerate(states):
        cells = np.asarray(s.voxels).reshape(-1, 3)
        if len(cells) > SAMPLE:
            # Every 7919th cell modulo the count: a plain stride aliases with the sorted cells' layers.
            cells = cells[(np.arange(SAMPLE, dtype=np.int64) * 7919) % len(cells)]
        pts[i, : len(cells)] = (cells.astype(np.float64) + 0.5) * vs
        n[i] = len(cells)
    rot = up_rotation(up)
    if rot is not None:
        pts = pts @ rot.T
    d = pts[:, :, :2] - np.nanmean(pts[:, :, :2], axis=1, keepdims=True)
    cxx, cyy = np.nansum(d[..., 0] ** 2, axis=1), np.nansum(d[..., 1] ** 2, axis=1)
    cxy = np.nansum(d[..., 0] * d[..., 1], axis=1)
    theta = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)  # the principal axis of the horizontal spread
    c, sn = np.cos(theta)[:, None], np.sin(theta)[:, None]
    local = np.stack([d[..., 0] * c + d[..., 1] * sn, d[..., 1] * c - d[..., 0] * sn, pts[..., 2]], axis=2)
    local.sort(axis=1)  # NaN padding sorts last
    few = n < 100
    i_lo = np.where(few, 0, np.floor(0.02 * (n - 1))).astype(np.int64)
    i_hi = np.where(few, n - 1, np.ceil(0.98 * (n - 1))).astype(np.int64)
    a = np.take_along_axis(local, i_lo[:, None, None], axis=1)[:, 0]
    b = np.take_along_axis(local, i_hi[:, None, None], axis=1)[:, 0]
    ext = b - a + vs  # voxel centres span one cell less than the surfaces they sample
    side = np.stack([ext[:, :2].max(axis=1), ext[:, :2].min(axis=1), ext[:, 2]], axis=1)
    return side, a[:, 2] - vs / 2, b[:, 2] + vs / 2


def _kind(long_: float, short: float, h: float, c: RulesPredicateConfig) -> str:
    big, thin = c.structure_min_m, c.structure_thin_m
    if short >= big and h <= thin:
        return "floor"
    if h >= big and long_ >= big and short <= thin:
        return "wall"
    return "object"
