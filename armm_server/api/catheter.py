"""/api/v1/catheter: bend the tip (coil pose + current), feed the catheter (CID), their status."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends

from ..services.catheter import CatheterRefused, CatheterService
from ..system import System
from .auth import ENGINEER, IN_CONTROL, OPERATOR, VIEWER
from .deps import get_catheter_service, get_system
from .errors import Refusal, refusal_from, refusals
from .models import DeflectBody, InsertBody, RouteBody

router = APIRouter(prefix="/api/v1/catheter", tags=["catheter"], responses=refusals(401, 403))


@router.get("", dependencies=[VIEWER])
async def get_catheter(catheter: CatheterService = Depends(get_catheter_service)) -> dict:
    """Coil current, field and predicted tip angle, insertion length, state and the plan in force."""
    return catheter.status()


@router.post("/deflect", status_code=202, dependencies=[IN_CONTROL], responses=refusals(409, 422))
async def deflect(body: DeflectBody, catheter: CatheterService = Depends(get_catheter_service)) -> dict:
    """Plan the coil pose and current for the tip angle, then move the UR10 there and ramp the
    current. 422 (nothing changes) when a limit binds: the angle, the stand-off, the current."""
    direction = None if body.direction is None else np.asarray(body.direction)
    try:
        plan = await catheter.deflect(body.angle_deg, direction, body.standoff_mm)
    except CatheterRefused as refused:
        raise refusal_from(refused) from None
    return {"state": catheter.state, **plan.as_dict(),
            "predicted_angle_deg": round(float(np.degrees(plan.angle_at(plan.current))), 4)}


@router.post("/deflect/preview", dependencies=[OPERATOR], responses=refusals(401, 403, 409, 422))
async def preview_deflection(body: DeflectBody, catheter: CatheterService = Depends(get_catheter_service)) -> dict:
    """The plan a deflection with this body would carry out now (coil pose, current, predicted
    angle, force), without moving anything: for a console to show before it is confirmed."""
    direction = None if body.direction is None else np.asarray(body.direction)
    try:
        plan = await catheter.preview(body.angle_deg, direction, body.standoff_mm)
    except CatheterRefused as refused:
        raise refusal_from(refused) from None
    return {**plan.as_dict(), "predicted_angle_deg": round(float(np.degrees(plan.angle_at(plan.current))), 4)}


@router.get("/route", dependencies=[VIEWER])
async def get_route(catheter: CatheterService = Depends(get_catheter_service)) -> dict:
    """Where the bending segment is: its base, the catheter's direction there, the bending plane."""
    return catheter.route_dict()


@router.put("/route", dependencies=[IN_CONTROL], responses=refusals(404, 409, 422))
async def put_route(body: RouteBody, catheter: CatheterService = Depends(get_catheter_service)) -> dict:
    """Say where the catheter runs now (the vessel it is in). 404 an unknown body, 422 a direction
    that is zero or a normal not perpendicular to it, 409 while a deflection holds the coil."""
    try:
        route = catheter.set_route(body.anchor_body, np.asarray(body.anchor_position_mm),
                                   np.asarray(body.base_direction), np.asarray(body.bending_normal),
                                   body.follows_insertion)
    except CatheterRefused as refused:
        raise refusal_from(refused) from None
    return {**route.as_dict(), "segment_length_mm": catheter.route_dict()["segment_length_mm"]}


@router.post("/release", dependencies=[IN_CONTROL], responses=refusals(409))
async def release(catheter: CatheterService = Depends(get_catheter_service)) -> dict:
    """End the deflection in force: the coil current ramps to 0 and the UR10 is free for targets."""
    released = await catheter.release("released on request")
    return {"released": released, "state": catheter.state}


@router.post("/insert", status_code=202, dependencies=[IN_CONTROL], responses=refusals(409, 422))
async def insert(body: InsertBody, catheter: CatheterService = Depends(get_catheter_service)) -> dict:
    """Feed (positive) or retract (negative) the catheter by ``length_mm`` at ``speed_mm_s``."""
    try:
        return catheter.insert(body.length_mm, body.speed_mm_s)
    except CatheterRefused as refused:
        raise refusal_from(refused) from None


@router.post("/cid/reboot", status_code=202, dependencies=[ENGINEER], responses=refusals(409))
async def reboot_cid(system: System = Depends(get_system)) -> dict:
    """Reboot the CID's servo: the only way out of its hardware errors (overload, overheating).
    It holds still afterwards, the insertion length carried on; 409 while it moves."""
    status = system.cid.status()
    if status.moving:
        raise Refusal(409, "the CID is moving: stop it first", state="moving")
    system.cid.reboot()
    system.events.emit("catheter", "catheter", f"CID servo reboot requested (fault: {status.fault})")
    return {"rebooting": True, "fault": status.fault}


@router.post("/coil/reset", dependencies=[ENGINEER], responses=refusals(409))
async def reset_coil_fault(system: System = Depends(get_system)) -> dict:
    """Clear the coil drive's reported fault (a life-guard timeout, an over-current) once the drive
    runs again, at 0 A: until then every deflection is refused. 409 while the drive is still in
    fault or not connected; the fault stays reported."""
    fault = system.amplifier.status().fault
    why_not = system.amplifier.reset_fault()
    if why_not is not None:
        raise Refusal(409, f"the coil drive's fault cannot be cleared: {why_not}", state="fault")
    system.events.emit("catheter", "catheter", f"coil drive fault cleared (was: {fault})")
    return {"fault": None, "cleared": fault}
