"""/metrics: the daemon's figures for Prometheus (text exposition format; a viewer's token)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response

from ..services.metrics import CONTENT_TYPE, Metrics
from .auth import VIEWER
from .deps import get_metrics_service
from .errors import refusals

router = APIRouter(tags=["metrics"], responses=refusals(401, 403))


@router.get("/metrics", dependencies=[VIEWER], response_class=Response,
            responses={200: {"content": {CONTENT_TYPE: {}}, "description": "Prometheus' text format"}})
async def metrics(service: Metrics = Depends(get_metrics_service)) -> Response:
    return Response(await service.exposition(), media_type=CONTENT_TYPE)
