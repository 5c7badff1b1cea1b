"""/api/v1/arms: list, get, target, standby, resume, restart."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends

from planner.se3 import quat_wxyz_to_matrix, rotvec_to_matrix

from ..arm import CommandRefused
from ..services.catheter import CatheterService
from ..system import System
from .auth import IN_CONTROL, OPERATOR, VIEWER
from .deps import get_arm, get_catheter_service, get_system
from .errors import Refusal, refusal_from, refusals, unprocessable
from .models import TargetBody

router = APIRouter(prefix="/api/v1/arms", tags=["arms"], responses=refusals(401, 403))


@router.get("", dependencies=[VIEWER])
async def list_arms(system: System = Depends(get_system)) -> list[dict]:
    """Every configured arm: state, reason, joints, TCP pose in {G}, target, nearest obstacle."""
    return [arm.as_dict() for arm in system.arms.values()]


@router.get("/{name}", dependencies=[VIEWER], responses=refusals(404, 422))
async def get_arm_state(name: str, system: System = Depends(get_system)) -> dict:
    """One arm, as in the list; 404 naming the known arms."""
    return get_arm(system, name).as_dict()


def check_workspace(system: System, position_mm: tuple[float, float, float]) -> None:
    """Refuse (422, with the bound as ``limit``) a point outside the configured hemisphere: the
    planner never gets a target the room does not allow."""
    ws = system.config.workspace
    p = np.asarray(position_mm)
    distance = float(np.linalg.norm(p - np.asarray(ws.center_mm)))
    if distance > ws.radius_mm:
        raise unprocessable("position_mm", f"{list(position_mm)} is {distance:.1f} mm from the workspace centre "
                                           f"{list(ws.center_mm)}, beyond the workspace radius {ws.radius_mm:g} mm",
                            limit=ws.radius_mm)
    if p[2] < ws.floor_z_mm:
        raise unprocessable("position_mm", f"z = {p[2]:g} mm is below the workspace floor {ws.floor_z_mm:g} mm",
                            limit=ws.floor_z_mm)


@router.post("/{name}/target", status_code=202, dependencies=[IN_CONTROL], responses=refusals(404, 409, 422))
async def post_target(name: str, body: TargetBody, system: System = Depends(get_system),
                      catheter: CatheterService = Depends(get_catheter_service)) -> dict:
    """Accept a pose (mm, rad) and start moving. Every check runs before the arm is touched, so a
    refusal (422 a limit, 409 the arm's or the coil's state) leaves the arm as it was."""
    arm = get_arm(system, name)
    limit = system.config.planner.max_tcp_speed_mm_s
    if body.max_speed_mm_s is not None and body.max_speed_mm_s > limit:
        raise unprocessable("max_speed_mm_s", f"{body.max_speed_mm_s:g} exceeds the TCP speed limit {limit:g} mm/s",
                            limit=limit)
    check_workspace(system, body.position_mm)
    if catheter.live and catheter.arm_name == name:
        raise Refusal(409, f"{name} holds the coil for a deflection ({catheter.state}): "
                           f"POST /api/v1/catheter/deflect again, or standby, to release it",
                      state=catheter.state)
    try:
        await arm.check_target_allowed()
    except CommandRefused as refused:
        raise refusal_from(refused, state=str(arm.state)) from None
    R_g = quat_wxyz_to_matrix(np.array(body.quat_wxyz)) if body.quat_wxyz is not None \
        else rotvec_to_matrix(np.array(body.rotvec_rad))
    p_g = np.asarray(body.position_mm) * 1e-3
    if await arm.solve_reachability(p_g, R_g) is None:
        raise unprocessable("position_mm", f"pose not reachable by {name} ({arm.config.model}, reach "
                                           f"{arm.kin.params.reach * 1e3:.0f} mm) within its joint limits")
    max_speed = None if body.max_speed_mm_s is None else body.max_speed_mm_s * 1e-3
    try:
        await arm.set_target(p_g, R_g, max_speed)  # re-checks the state: it may have changed during IK
    except CommandRefused as refused:
        raise refusal_from(refused, state=str(arm.state)) from None
    return {"arm": name, "state": str(arm.state), "target": arm.as_dict()["target"]}


@router.post("/{name}/standby", status_code=202, dependencies=[OPERATOR], responses=refusals(404, 409, 422))
async def post_standby(name: str, system: System = Depends(get_system)) -> dict:
    """Hold still, keeping the target; 409 in estop or fault (nothing to hold)."""
    arm = get_arm(system, name)
    try:
        await arm.standby()
    except CommandRefused as refused:
        raise refusal_from(refused, state=str(arm.state)) from None
    return arm.as_dict()


@router.post("/{name}/restart", status_code=202, dependencies=[IN_CONTROL], responses=refusals(404, 409, 422))
async def post_restart(name: str, system: System = Depends(get_system)) -> dict:
    """Bring a faulted arm's control process back (idle, no target: nothing resumes by itself);
    409 for an arm that is not faulted, or one whose loop runs in the daemon's process."""
    arm = get_arm(system, name)
    try:
        await arm.restart()
    except CommandRefused as refused:
        raise refusal_from(refused, state=str(arm.state)) from None
    except Exception as exc:
        raise Refusal(503, f"arm {name}: the control process did not start again: {exc}",
                      state=str(arm.state)) from None
    return arm.as_dict()


@router.post("/{name}/resume", status_code=202, dependencies=[IN_CONTROL], responses=refusals(404, 409, 422))
async def post_resume(name: str, system: System = Depends(get_system)) -> dict:
    """Carry on to the target from standby, stalled or a cleared emergency standby; 409 otherwise."""
    arm = get_arm(system, name)
    if system.estop_latched:
        raise Refusal(409, "estop is latched: reset it first", state="estop")
    try:
        await arm.resume()
    except CommandRefused as refused:
        raise refusal_from(refused, state=str(arm.state)) from None
    return arm.as_dict()
