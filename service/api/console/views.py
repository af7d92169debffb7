"""Read-side records of the console (``service.store.console``) -> its response models."""

from __future__ import annotations

from service.api.console import models
from service.store.console import FrameRecord, MapStatus
from service.store.models import Scored


def frames_public(map_id: str, frames: list[FrameRecord]) -> models.FramesPublic:
    return models.FramesPublic(
        map_id=map_id,
        frames=[
            models.FramePublic(
                frame_idx=f.frame_idx,
                t=f.t,
                pose=list(f.pose) if f.pose is not None else None,
                committed_ms=f.committed_ms,
                n_segments=f.n_segments,
            )
            for f in frames
        ],
    )


def status_public(s: MapStatus) -> models.StatusPublic:
    return models.StatusPublic(
        map_id=s.map_id,
        last_frame=s.last_frame,
        n_objects=s.n_objects,
        lease_owner=s.lease_owner,
        lease_expires_in_s=s.lease_expires_in_s,
        frames_per_s=s.frames_per_s,
        last_commit_age_s=s.last_commit_age_s,
    )


def similarity_public(
    map_id: str, q: models.SimilarityQuery, encoder: str, scores: list[Scored]
) -> models.SimilarityPublic:
    return models.SimilarityPublic(
        map_id=map_id,
        text=q.text,
        encoder=encoder,
        as_of=q.as_of,
        scores=[models.Similarity(id=s.object_id, score=s.score) for s in scores],
    )
