"""/api/v1/ultrasound: the scanner's frames and the catheter's tip found in them (services/ultrasound.py);
WS /ws/ultrasound: the frames, at ``ultrasound.stream_rate_hz``, each as a JSON text message (the
frame's number and the detection) followed by the PNG as a binary message."""

from __future__ import annotations

import asyncio
import contextlib
import json

from fastapi import APIRouter, Depends, Query, WebSocket, WebSocketDisconnect
from fastapi.responses import Response
from starlette.requests import HTTPConnection

from ..services.ultrasound import UltrasoundService
from .auth import VIEWER
from .errors import Refusal, refusals
from .ws import admit

router = APIRouter(tags=["ultrasound"])


async def get_ultrasound(connection: HTTPConnection) -> UltrasoundService:
    service = getattr(connection.app.state, "ultrasound", None)
    if service is None:
        raise Refusal(404, "no ultrasound scanner configured (ultrasound.enabled is false)")
    return service


def _no_frame() -> Refusal:
    return Refusal(503, "no ultrasound frame yet (is the scanner streaming?)")


@router.get("/api/v1/ultrasound", dependencies=[VIEWER], responses=refusals(401, 403, 404))
async def ultrasound_status(service: UltrasoundService = Depends(get_ultrasound)) -> dict:
    return service.status()


@router.get("/api/v1/ultrasound/image", dependencies=[VIEWER], responses=refusals(401, 403, 404, 503),
            response_class=Response)
async def ultrasound_image(annotate: bool = Query(False, description="circle the tip found, draw the window searched"),
                           service: UltrasoundService = Depends(get_ultrasound)) -> Response:
    png = service.png(annotate)
    if png is None:
        raise _no_frame()
    tip = service.tip() or {}
    return Response(png, media_type="image/png", headers={
        "Cache-Control": "no-store", "X-Frame-Number": str(tip.get("frame_number", "")),
        "X-Tip-Found": "1" if tip.get("found") else "0"})


@router.get("/api/v1/ultrasound/tip", dependencies=[VIEWER], responses=refusals(401, 403, 404, 503))
async def ultrasound_tip(service: UltrasoundService = Depends(get_ultrasound)) -> dict:
    tip = service.tip()
    if tip is None:
        raise _no_frame()
    return tip


@router.websocket("/ws/ultrasound")
async def ultrasound_socket(websocket: WebSocket) -> None:
    """Viewers and up (see ws.admit); no scanner configured: closed with 1011."""
    service: UltrasoundService | None = getattr(websocket.app.state, "ultrasound", None)
    admitted = await admit(websocket, "/ws/ultrasound",
                           None if service is not None else "no ultrasound scanner configured")
    if admitted is None or service is None:
        return
    access, identity = admitted
    period = 1.0 / service.config.stream_rate_hz
    try:
        version = 0
        while True:
            version, _ = await service.view.wait_newer(version)
            png = service.png(annotate=True)
            if png is not None:
                await websocket.send_text(json.dumps({"tip": service.tip()}, separators=(",", ":")))
                await websocket.send_bytes(png)
            await asyncio.sleep(period)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        access.sockets.close(identity.name)
        with contextlib.suppress(Exception):
            await websocket.close()
