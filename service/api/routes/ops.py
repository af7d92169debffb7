"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from service.api.deps import ReadAuth, ReaderDep
from service.api.models import ErrorBody, error_responses

router = APIRouter(tags=["operations"])


@router.get("/health", summary="Liveness: the process answers")
def health() -> dict[str, str]:
    return {"status": "ok"}


@router.get(
    "/ready",
    summary="Readiness: Neo4j answers",
    responses={503: {"model": ErrorBody, "description": "Neo4j cannot be reached"}},
)
def ready(reader: ReaderDep) -> dict[str, str]:
    reader.ping()
    return {"status": "ready"}


@router.get(
    "/metrics",
    summary="Prometheus metrics: request latency, frames committed, worker lag",
    dependencies=[ReadAuth],
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}}, **error_responses(401)},
)
def metrics(request: Request) -> Response:
    return Response(request.app.state.metrics.render(), media_type="text/plain; version=0.0.4")
