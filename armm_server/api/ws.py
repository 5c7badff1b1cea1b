"""WS /ws/telemetry: one snapshot on connect, then the newest frame at the telemetry rate."""

from __future__ import annotations

import contextlib
import json

from fastapi import APIRouter, Depends, WebSocket, WebSocketDisconnect

from ..services.telemetry import Telemetry
from ..system import System
from .deps import get_system, get_telemetry_service

router = APIRouter()


@router.websocket("/ws/telemetry")
async def telemetry_socket(websocket: WebSocket, system: System = Depends(get_system),
                           telemetry: Telemetry = Depends(get_telemetry_service)) -> None:
    await websocket.accept()
    telemetry.clients += 1
    try:
        seq = system.events.last_seq
        await websocket.send_text(json.dumps(telemetry.snapshot(), separators=(",", ":")))
        version = telemetry.frames.version
        while True:
            version, prefix = await telemetry.frames.wait_newer(version)
            events, missed = system.events.since(seq)
            seq = system.events.last_seq
            await websocket.send_text(Telemetry.with_events(prefix, [e.as_dict() for e in events], missed))
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        telemetry.clients -= 1
        with contextlib.suppress(Exception):
            await websocket.close()
