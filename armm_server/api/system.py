"""/health, /ready, estop and reset, the configuration schema, the event history."""

from __future__ import annotations

import json

from fastapi import APIRouter, Depends, HTTPException, Query
from fastapi.responses import JSONResponse

from ..config import ArmmConfig
from ..system import System
from .deps import get_system

router = APIRouter(tags=["system"])


@router.get("/health")
async def health(system: System = Depends(get_system)) -> JSONResponse:
    healthy, components = system.health.report()
    return JSONResponse({"healthy": healthy, "components": components}, status_code=200 if healthy else 503)


@router.get("/ready")
async def ready(system: System = Depends(get_system)) -> JSONResponse:
    is_ready, devices = system.readiness()
    healthy, _ = system.health.report()
    ok = is_ready and healthy
    return JSONResponse({"ready": ok, "devices": devices}, status_code=200 if ok else 503)


@router.post("/api/v1/estop")
async def estop(system: System = Depends(get_system)) -> dict:
    system.estop("estop requested over the API")
    return {"estop": True, "arms": {name: str(arm.state) for name, arm in system.arms.items()}}


@router.post("/api/v1/estop/reset")
async def estop_reset(system: System = Depends(get_system)) -> dict:
    if not system.estop_latched:
        raise HTTPException(409, "estop is not latched")
    system.reset_estop()
    return {"estop": False, "arms": {name: str(arm.state) for name, arm in system.arms.items()}}


@router.get("/api/v1/config/schema")
async def config_schema() -> dict:
    return json.loads(json.dumps(ArmmConfig.model_json_schema()))


@router.get("/api/v1/events")
async def events(since: int = Query(0, ge=0), system: System = Depends(get_system)) -> dict:
    items, missed = system.events.since(since)
    return {"events": [e.as_dict() for e in items], "missed": missed, "last_seq": system.events.last_seq}


@router.get("/api/v1/diagnostics/loops")
async def loop_diagnostics(system: System = Depends(get_system)) -> dict:
    """Control-loop pacing per arm (periods, step times, deadline misses) and the simulators' own."""
    arms = {}
    for name, arm in system.arms.items():
        summary = arm.stats.summary()
        summary["skipped_samples"] = arm.driver.link.skipped
        summary["deadline_misses"] = summary["skipped_samples"] + summary["late_periods"]
        summary["frame_to_command_ms"] = arm.latency_summary()
        summary["link"] = arm.driver.link.as_dict()
        arms[name] = summary
    sim = system.sim
    simulators = {} if sim is None else sim.loop_stats()  # type: ignore[attr-defined]
    return {"arms": arms, "simulators": simulators, "telemetry": {"clients": system.telemetry.clients,
                                                                 "frames_built": system.telemetry.frames_built}}


@router.post("/api/v1/diagnostics/loops/reset")
async def reset_loop_diagnostics(system: System = Depends(get_system)) -> dict:
    for arm in system.arms.values():
        arm.stats.reset()
        arm.driver.link.skipped = 0
    return {"reset": True}
