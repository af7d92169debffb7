"""The operator console: the page (``/console``, linked from ``/``), its bundled assets, and the reads it draws.

The page and its assets are served without a key (they hold no data); every read the page makes goes through
the same read-role check as the rest of the API, with the key the operator typed into the page.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Query, Request
from fastapi.responses import FileResponse, HTMLResponse, PlainTextResponse, Response
from fastapi.staticfiles import StaticFiles

from service.api import models as api_models
from service.api.console import models, views
from service.api.console.scene import MAX_POINT_BUDGET, POINT_BUDGET, build_scene
from service.api.deps import EncodersDep, ReadAuth, get_runtime
from service.api.queries import text_encoder_for_map
from service.api.routes.maps import MapIdPath, ObjectIdPath
from service.store.console import ConsoleReader

STATIC = Path(__file__).resolve().parent / "static"
BUNDLE = STATIC / "build" / "console.js"

CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "connect-src 'self'; font-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)
"""The console's pages load nothing from another host: the browser itself refuses it."""

_ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": api_models.ErrorBody, "description": "no such map"},
    422: {"model": api_models.ErrorBody, "description": "invalid parameters"},
}

router = APIRouter(tags=["console"], dependencies=[ReadAuth], responses=api_models.error_responses(401, 422))
pages = APIRouter(include_in_schema=False)


def get_console(request: Request) -> Iterator[ConsoleReader]:
    """The console's reads over one READ session of the runtime, closed when the response is sent."""
    with get_runtime(request).read_session() as session:
        yield ConsoleReader(session)


ConsoleDep = Annotated[ConsoleReader, Depends(get_console)]


@router.get(
    "/maps/{map_id}/scene",
    summary="The map now or as of a frame, ready to draw: thinned voxel points, oriented boxes, predicates",
    responses=_ERRORS,
)
def scene(
    map_id: MapIdPath,
    console: ConsoleDep,
    as_of: Annotated[int | None, Query(ge=0, le=2**62, description="frame index; null: now")] = None,
    max_points: Annotated[
        int, Query(ge=1000, le=MAX_POINT_BUDGET, description="most points returned; larger maps are thinned")
    ] = POINT_BUDGET,
) -> models.ScenePublic:
    return build_scene(console.scene(map_id, as_of), max_points)


@router.get(
    "/maps/{map_id}/frames",
    summary="The map's committed frames: index, time, camera pose, commit time",
    responses=_ERRORS,
)
def frames(
    map_id: MapIdPath,
    console: ConsoleDep,
    since: Annotated[int | None, Query(ge=-1, le=2**62, description="only frames after this index")] = None,
) -> models.FramesPublic:
    return views.frames_public(map_id, console.frames(map_id, since))


@router.get(
    "/maps/{map_id}/status",
    summary="Live status: last frame, alive objects, the writer lease's owner, frames per second",
    responses=_ERRORS,
)
def status(map_id: MapIdPath, console: ConsoleDep) -> models.StatusPublic:
    return views.status_public(console.status(map_id))


@router.post(
    "/maps/{map_id}/query/similarity",
    summary="Every alive object's cosine similarity to a text, best first (a heat map)",
    responses={
        **_ERRORS,
        409: {"model": api_models.ErrorBody, "description": "no text encoder for the map's encoder"},
        503: {"model": api_models.ErrorBody, "description": "the text encoder cannot be loaded"},
    },
)
def similarity(
    map_id: MapIdPath, body: models.SimilarityQuery, console: ConsoleDep, encoders: EncodersDep
) -> models.SimilarityPublic:
    enc = text_encoder_for_map(console.maps.get_map(map_id), encoders)
    vec = encoders.embed(enc, [body.text])[0]
    scores = console.similarity(map_id, vec, body.as_of)
    return views.similarity_public(map_id, body, enc.name, scores)


@router.get(
    "/objects/{object_id}/thumbnail.jpg",
    summary="An object's best-view crop: the frame region of its highest view-quality observation (JPEG)",
    response_class=Response,
    responses={
        200: {"content": {"image/jpeg": {}}},
        404: {"model": api_models.ErrorBody, "description": "no such object, or no view kept"},
    },
)
def thumbnail(object_id: ObjectIdPath, console: ConsoleDep) -> Response:
    return Response(
        console.thumbnail(object_id), media_type="image/jpeg", headers={"Cache-Control": "no-cache"}
    )


_HOME = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>ssg</title><link rel="icon" href="data:,">
<link rel="stylesheet" href="/console/assets/console.css"></head>
<body class="home"><h1>Scene-graph semantic mapping</h1>
<ul><li><a href="/console">Operator console</a>: the maps in 3D, their history, the live worker</li>
<li><a href="/docs">API documentation</a> (OpenAPI at <a href="/openapi.json">/openapi.json</a>)</li></ul>
</body></html>
"""


def _page_headers() -> dict[str, str]:
    return {"Content-Security-Policy": CONTENT_SECURITY_POLICY, "Cache-Control": "no-cache"}


@pages.get("/", response_class=HTMLResponse)
def home() -> HTMLResponse:
    return HTMLResponse(_HOME, headers=_page_headers())


@pages.get("/console", response_class=HTMLResponse)
def console_page() -> Response:
    if not BUNDLE.is_file():
        return PlainTextResponse(
            f"The console's script bundle {BUNDLE} is missing; build it with `./ssg.sh setup` "
            "(npm ci and npm run build in service/api/console).",
            status_code=503,
        )
    return FileResponse(STATIC / "index.html", media_type="text/html", headers=_page_headers())


def mount_assets(app: FastAPI) -> None:
    """Serve the console's static assets (its page, script bundle and style) under ``/console/assets``."""
    app.mount("/console/assets", StaticFiles(directory=STATIC, check_dir=False), name="console-assets")
