"""/health, /ready, estop and reset, the configuration schema, the event history."""

from __future__ import annotations

import json
import logging
import time

from fastapi import APIRouter, Depends, Query
from fastapi.responses import JSONResponse

from ..access.tokens import Identity
from ..config import ArmmConfig
from ..services.registration import WorkspaceRegistration
from ..services.telemetry import Telemetry
from ..system import System
from .auth import ENGINEER, OPERATOR, VIEWER
from .deps import get_registration_service, get_system, get_telemetry_service
from .errors import Refusal, refusals
from .models import AlarmAck

router = APIRouter(tags=["system"])


_HEALTH_503 = {503: {"description": "A task is silent or faulted: the same body, with a `detail` naming it"}}
_READY_503 = {503: {"description": "A device link is not connected (or the daemon is unhealthy): the same body, "
                                   "with a `detail` naming it"}}


@router.get("/health", responses=_HEALTH_503)
async def health(system: System = Depends(get_system)) -> JSONResponse:
    """Liveness: 200 while every task heartbeats. A 503 keeps the per-component report and adds
    the ``detail`` sentence every non-2xx answer of the API has, naming what is wrong."""
    healthy, components = system.health.report()
    body: dict = {"healthy": healthy, "components": components}
    if not healthy:
        body["detail"] = "unhealthy: " + ", ".join(
            f"{name} ({c['status']}{': ' + c['error'] if c['error'] else ''})"
            for name, c in components.items() if not c["healthy"])
    return JSONResponse(body, status_code=200 if healthy else 503)


@router.get("/ready", responses=_READY_503)
async def ready(system: System = Depends(get_system),
                registration: WorkspaceRegistration = Depends(get_registration_service)) -> JSONResponse:
    """Readiness: 200 once every device link is connected, the daemon is healthy and a workspace
    registration is in force; a 503 adds a ``detail`` naming what is not."""
    is_ready, devices = system.readiness()
    healthy, _ = system.health.report()
    ok = is_ready and healthy and registration.unusable is None
    body: dict = {"ready": ok, "devices": devices,
                  "registration": {"source": registration.source, "unusable": registration.unusable}}
    if system.realtime is not None:  # the daemon's own scheduling, as each arm's is under its device
        body["realtime"] = system.realtime.as_dict()
    if not ok:
        waiting = [f"{name} ({link['state']})" for name, link in devices.items() if link["state"] != "connected"]
        if registration.unusable is not None:
            waiting.append(registration.unusable)
        body["detail"] = "not ready: " + ", ".join(waiting or ["the daemon is unhealthy (see /health)"])
    return JSONResponse(body, status_code=200 if ok else 503)


@router.post("/api/v1/estop", dependencies=[VIEWER], responses=refusals(401))
async def estop(system: System = Depends(get_system)) -> dict:
    """Every arm stops now, the coil ramps to 0 A, the CID stops; latched until reset. Never refused."""
    system.estop("estop requested over the API", requested_ns=time.monotonic_ns())
    return {"estop": True, "arms": {name: str(arm.state) for name, arm in system.arms.items()}}


@router.post("/api/v1/alarms/ack", responses=refusals(401, 403, 422))
async def acknowledge_alarms(body: AlarmAck, identity: Identity = VIEWER,
                             system: System = Depends(get_system)) -> dict:
    """Someone at a console has seen every alarm (event) up to ``through_seq``: an event, so the
    other consoles and the audit log have who and when. It silences nothing on the daemon's side."""
    last = system.events.last_seq
    if body.through_seq > last:
        raise Refusal(422, f"through_seq: {body.through_seq} is beyond the last event ({last})",
                      field="through_seq", limit=last)
    event = system.events.emit("console", "alarm ack", f"alarms through event {body.through_seq} acknowledged by "
                               f"{identity.name}", logging.INFO, through_seq=body.through_seq, actor=identity.name)
    return {"through_seq": body.through_seq, "by": identity.name, "seq": event.seq}


@router.post("/api/v1/estop/reset", dependencies=[OPERATOR], responses=refusals(401, 403, 409))
async def estop_reset(system: System = Depends(get_system)) -> dict:
    """Clear a latched estop; the arms stay still (standby) until a new target or a resume."""
    if not system.estop_latched:
        raise Refusal(409, "estop is not latched", state="released")
    await system.reset_estop()
    return {"estop": False, "arms": {name: str(arm.state) for name, arm in system.arms.items()}}


@router.get("/api/v1/config/schema", dependencies=[ENGINEER], responses=refusals(401, 403))
async def config_schema() -> dict:
    """The configuration's JSON schema, as the daemon validates config.yaml against it."""
    return json.loads(json.dumps(ArmmConfig.model_json_schema()))


@router.get("/api/v1/events", dependencies=[VIEWER], responses=refusals(401, 403, 422))
async def events(since: int = Query(0, ge=0, le=2**62), system: System = Depends(get_system)) -> dict:
    """The events after sequence number ``since`` still in the history, and how many were missed."""
    items, missed = system.events.since(since)
    return {"events": [e.as_dict() for e in items], "missed": missed, "last_seq": system.events.last_seq}


@router.get("/api/v1/diagnostics/loops", dependencies=[VIEWER], responses=refusals(401, 403))
async def loop_diagnostics(system: System = Depends(get_system),
                           telemetry: Telemetry = Depends(get_telemetry_service)) -> dict:
    """Control-loop pacing per arm (periods, step times, deadline misses) and the simulators' own."""
    arms = {}
    for name, arm in system.arms.items():
        diagnostics = await arm.diagnostics()
        summary = dict(diagnostics["stats"] or {"cycles": 0, "late_periods": 0, "answered_late": 0,
                                                "robot_missed_periods": 0})
        summary["skipped_samples"] = diagnostics["skipped_samples"]
        summary["deadline_misses"] = summary["skipped_samples"] + summary["answered_late"]
        summary["frame_to_command_ms"] = diagnostics["frame_to_command_ms"]
        summary["link"] = diagnostics["link"]
        summary["estop_to_stop_ms"] = diagnostics["estop_to_stop_ms"]  # estop request → stop sent (arm processes)
        summary["process"] = {"mode": arm.mode, "pid": diagnostics["pid"], "realtime": diagnostics["realtime"]}
        arms[name] = summary
    sim = system.sim
    simulators = {} if sim is None else await sim.ask_loop_stats()
    clients = {"clients": telemetry.clients, "frames_built": telemetry.frames_built}
    return {"arms": arms, "simulators": simulators, "event_loop_lag_ms": system.lag.summary(), "telemetry": clients}


@router.post("/api/v1/diagnostics/loops/reset", dependencies=[OPERATOR], responses=refusals(401, 403))
async def reset_loop_diagnostics(system: System = Depends(get_system)) -> dict:
    """Start the loop statistics afresh (e.g. before a benchmark run)."""
    for arm in system.arms.values():
        await arm.reset_diagnostics()
    system.lag.reset()
    return {"reset": True}
