"""WS /ws/telemetry: one snapshot on connect, then the newest frame at the telemetry rate."""

from __future__ import annotations

import contextlib
import json
from typing import Any

from fastapi import APIRouter, Depends, WebSocket, WebSocketDisconnect

from ..services.telemetry import Telemetry
from ..system import System
from .auth import client_address, get_access
from .deps import get_system, get_telemetry_service

router = APIRouter()


#: The subprotocol a browser names to send its token: ``new WebSocket(url, [PROTOCOL, token])``.
PROTOCOL = "armm.bearer"


def _offered_token(websocket: WebSocket) -> tuple[str | None, bool]:
    """The token a client sent: as the subprotocol after ``armm.bearer`` (browsers), or in the
    ``Authorization`` header or the ``token`` query parameter (scripts); and whether the
    subprotocol was used (it must be echoed back)."""
    offered = [p.strip() for p in websocket.headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
    if PROTOCOL in offered:
        rest = offered[offered.index(PROTOCOL) + 1:]
        return (rest[0] if rest else None), True
    header = websocket.headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip(), False
    return websocket.query_params.get("token"), False


async def admit(websocket: WebSocket, route: str, unavailable: str | None = None) -> tuple[Any, Any] | None:
    """Accept a socket for every valid token (viewer and up): ``(access, identity)``, the socket
    counted against the caps (``access.sockets.close(identity.name)`` when it ends); else None, the
    socket closed after the handshake (so a browser sees the code): 1008 a bad or missing token
    (audited), 1011 ``unavailable`` (what the route serves is not there), 1013 beyond the caps."""
    token, by_protocol = _offered_token(websocket)
    access = get_access(websocket)
    identity = await access.authenticate(token, client_address(websocket))
    await websocket.accept(subprotocol=PROTOCOL if by_protocol else None)
    if identity is None:
        access.audit.note(kind="auth", address=client_address(websocket), method="WS", route=route,
                          status=1008, detail="invalid or missing token")
        await websocket.close(1008, "invalid or missing token")
        return None
    if unavailable is not None:
        await websocket.close(1011, unavailable)
        return None
    refused = access.sockets.open(identity.name)
    if refused is not None:
        await websocket.close(1013, refused)
        return None
    return access, identity


@router.websocket("/ws/telemetry")
async def telemetry_socket(websocket: WebSocket, system: System = Depends(get_system),
                           telemetry: Telemetry = Depends(get_telemetry_service)) -> None:
    """Telemetry for every valid token (viewer and up): see :func:`admit` for the refusals."""
    admitted = await admit(websocket, "/ws/telemetry")
    if admitted is None:
        return
    access, identity = admitted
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
        access.sockets.close(identity.name)
        with contextlib.suppress(Exception):
            await websocket.close()
