"""Ingest: frames posted as multipart go into the durable spool that the worker drains."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Header, UploadFile

from service.api import models
from service.api.deps import ReaderDep, SpoolDep, WriteAuth
from service.api.ingest import build_frame
from service.api.routes.maps import MapIdPath
from service.errors import NotFound

router = APIRouter(tags=["ingest"], dependencies=[WriteAuth], responses=models.error_responses(401, 403, 422))


@router.post(
    "/maps/{map_id}/frames",
    status_code=202,
    summary="Accept one RGB-D frame into the durable spool; the worker maps it",
    responses={
        413: {"model": models.ErrorBody, "description": "the upload is larger than the limit"},
        409: {"model": models.ErrorBody, "description": "the Idempotency-Key was used for another frame"},
        422: {"model": models.ErrorBody, "description": "a part is malformed"},
        429: {"model": models.ErrorBody, "description": "the spool is full; see Retry-After"},
    },
)
def post_frame(
    map_id: MapIdPath,
    reader: ReaderDep,
    spool: SpoolDep,
    rgb: Annotated[UploadFile, File(description="PNG or JPEG colour image")],
    depth: Annotated[UploadFile, File(description="16-bit PNG (with depth_scale) or float32 .npy in metres")],
    pose: Annotated[str, Form(description="4x4 camera-to-world transform as JSON (row-major, metres)")],
    intrinsics: Annotated[str, Form(description="3x3 pinhole intrinsics as JSON (pixels)")],
    timestamp: Annotated[float, Form(description="seconds")] = 0.0,
    depth_scale: Annotated[float | None, Form(description="PNG depth units per metre (1000: mm)")] = None,
    idempotency_key: Annotated[
        str | None,
        Header(
            description="a client-chosen id of this frame (1-128 printable ASCII characters): a retried request "
            "with the same key is answered with the first request's frame index and stored once"
        ),
    ] = None,
) -> models.FrameAccepted:
    frame = build_frame(
        rgb.file.read(), depth.file.read(), depth.filename or "", depth_scale, pose, intrinsics, timestamp
    )
    try:
        last = reader.last_frame(map_id)
    except NotFound:
        last = None  # the worker creates the map when it first drains the spool
    accepted = spool.put(
        map_id, frame, min_index=0 if last is None else last + 1, idempotency_key=idempotency_key
    )
    pending = dict(spool.status().pending).get(map_id, 0)
    return models.FrameAccepted(
        map_id=map_id,
        frame_idx=accepted.frame_idx,
        width=frame.width,
        height=frame.height,
        spooled=pending,
        duplicate=accepted.duplicate,
    )
