"""Object descriptions for agents: labels from the map's vocabulary, structural kind, gravity-aligned size.

``describe`` runs in the mapper on every alive object a frame writes (so descriptions follow the objects'
embeddings and geometry), for all of them in one vectorised pass. The geometry is the paper's box descriptor
(``service.descriptor``, the one the objects carry) of an evenly spaced sample of at most ``SAMPLE`` cells,
taken in the map's up frame: ``size`` is its long and short horizontal side and its height, ``bottom`` and
``top`` its extent along the up axis. The kind uses the predicate rules' thresholds
(``RulesPredicateConfig``): a floor is at least ``structure_min_m`` along both horizontal sides and at most
``structure_thin_m`` tall, a wall at least ``structure_min_m`` tall and long but at most ``structure_thin_m``
thick; a floor-like plane above the frame's camera is the ceiling.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.descriptor import box_descriptors
from service.mapping.config import RulesPredicateConfig
from service.mapping.labels import Vocabulary
from service.mapping.predicates.rules import up_rotation
from service.records import ObjectDescription, ObjectState

SAMPLE = 256
"""Cells of an object's voxel set its size is measured on, at most (evenly spaced; as its descriptor)."""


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

    Shapes:
        -> (K, 3), (K,), (K,) float64.
    """
    samples = []
    for s in states:
        cells = np.asarray(s.voxels).reshape(-1, 3)
        samples.append(cells[:: max(1, len(cells) // SAMPLE)])
    pts = (np.concatenate(samples).astype(np.float64) + 0.5) * vs
    rot = up_rotation(up)
    if rot is not None:
        pts = pts @ rot.T
    st = np.cumsum([0, *(len(x) for x in samples[:-1])])
    d = box_descriptors(pts, st).astype(np.float64)
    # Voxel centres span one cell less than the surfaces they sample.
    side = d[:, 6:9] + vs
    lo = np.minimum.reduceat(pts[:, 2], st) - vs / 2
    hi = np.maximum.reduceat(pts[:, 2], st) + vs / 2
    return side, lo, hi


def _kind(long_: float, short: float, h: float, c: RulesPredicateConfig) -> str:
    big, thin = c.structure_min_m, c.structure_thin_m
    if short >= big and h <= thin:
        return "floor"
    if h >= big and long_ >= big and short <= thin:
        return "wall"
    return "object"
