"""Object descriptions for agents: labels from the map's vocabulary, structural kind, gravity-aligned size.

``describe`` runs in the mapper on every alive object a frame writes (so descriptions follow the objects'
embeddings and geometry). The kind reuses the predicate rules' structure test (``rules.Shape``: a floor is
at least ``structure_min_m`` along both horizontal axes and at most ``structure_thin_m`` tall, a wall is tall
and long but thin); a horizontal structure above the frame's camera is the ceiling, below it the floor.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.mapping.config import RulesPredicateConfig
from service.mapping.labels import Vocabulary
from service.mapping.predicates.rules import Shape, up_rotation
from service.records import ObjectDescription, ObjectState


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
    if not states:
        return ()
    ranked = (
        vocabulary.rank(np.stack([s.semantic for s in states]))
        if vocabulary is not None
        else [((), ())] * len(states)
    )
    rot = up_rotation(up)
    u = np.asarray(up, np.float64) / np.linalg.norm(np.asarray(up, np.float64))
    cam_up = float(np.asarray(camera, np.float64).reshape(3) @ u)
    out = []
    for st, (labels, scores) in zip(states, ranked, strict=True):
        sh = Shape(st, voxel_size, rot, rules)
        kind = sh.structure or "object"
        if kind == "floor" and float(sh.lo[2]) > cam_up:
            kind = "ceiling"
        out.append(
            ObjectDescription(
                object_id=st.id,
                labels=labels,
                label_scores=scores,
                vocabulary=vocabulary.name if vocabulary is not None else "",
                kind=kind,
                size=(round(sh.e1, 4), round(sh.e2, 4), round(sh.h, 4)),
                bottom=round(float(sh.lo[2]) - voxel_size / 2, 4),
                top=round(float(sh.hi[2]) + voxel_size / 2, 4),
            )
        )
    return tuple(out)
