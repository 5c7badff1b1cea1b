"""/api/v1/sim/bodies: put tracked rigid bodies into the simulated room (embedded simulators only)."""

from __future__ import annotations

from typing import Any

import numpy as np
from fastapi import APIRouter, Depends

from drivers.simulation import Simulation

from ..system import System
from .auth import ENGINEER, VIEWER
from .deps import get_system
from .errors import Refusal, refusals
from .models import SimBodyBody

router = APIRouter(prefix="/api/v1/sim", tags=["simulation"], responses=refusals(401, 403))


def _simulation(system: System) -> Simulation:
    """The embedded simulation; 404 when the daemon drives real devices (there is no room to edit)."""
    if system.sim is None:
        raise Refusal(404, "the daemon is not running its embedded simulators")
    return system.sim


async def _ask(sim: Simulation, method: str, *args: Any) -> Any:
    """One request to the simulation, awaited (a simulation process answers without blocking the
    daemon's loop meanwhile); one that is gone or does not answer is a 503 saying so (the room is
    not there to edit), not a 500."""
    try:
        return await sim.ask(method, *args)
    except (RuntimeError, TimeoutError) as exc:
        raise Refusal(503, f"the simulation is unavailable: {exc}") from None


def _body_dict(body: Any) -> dict:
    m = body.motion
    return {
        "name": body.name,
        "carried_by": body.carried_by,
        "position_mm": (body.position * 1e3).round(3).tolist(),
        "markers_mm": (body.markers * 1e3).round(3).tolist(),
        "box_mm": None if body.box is None else {"center_mm": (body.box[0] * 1e3).round(3).tolist(),
                                                 "size_mm": (body.box[1] * 1e3).round(3).tolist()},
        "motion": {"kind": m.kind, "axis": list(m.axis), "amplitude_mm": m.amplitude * 1e3, "period_s": m.period,
                   "waypoints_mm": [list(np.asarray(w) * 1e3) for w in m.waypoints], "speed_mm_s": m.speed * 1e3,
                   "start_after_s": m.start_after},
    }


@router.post("/bodies", status_code=201, dependencies=[ENGINEER], responses=refusals(404, 409, 422, 503))
async def post_body(body: SimBodyBody, system: System = Depends(get_system)) -> dict:
    """Put a tracked rigid body into the simulated room (mm, rad); 409 a name taken, 422 a
    ``carried_by`` that is no arm of the room."""
    sim = _simulation(system)
    if body.carried_by is not None and body.carried_by not in system.config.simulation.ur_arms \
            and body.carried_by not in system.config.arms:
        raise Refusal(422, f"carried_by: no simulated arm {body.carried_by!r}", field="carried_by")
    if body.name in await _ask(sim, "reserved_body_names"):
        raise Refusal(409, f"body {body.name!r} is an arm's tool body", field="name")
    if any(b.name == body.name for b in await _ask(sim, "bodies")):
        raise Refusal(409, f"body {body.name!r} already exists; DELETE it first", field="name")
    m = body.motion
    motion = None if m is None else dict(
        kind=m.kind, axis=tuple(m.axis), amplitude=m.amplitude_mm * 1e-3, period=m.period_s,
        waypoints=tuple(tuple(c * 1e-3 for c in w) for w in (m.waypoints_mm or [])), speed=m.speed_mm_s * 1e-3,
        start_after=m.start_after_s)
    markers = None if body.markers_mm is None else np.asarray(body.markers_mm) * 1e-3
    box = None if body.box_mm is None else (np.asarray(body.box_mm.center_mm) * 1e-3,
                                            np.asarray(body.box_mm.size_mm) * 1e-3)
    try:
        created = await _ask(sim, "add_body", body.name, np.asarray(body.position_mm) * 1e-3,
                             np.asarray(body.rotvec_rad), markers, motion, box, body.carried_by)
    except ValueError as exc:
        raise Refusal(422, str(exc), field="carried_by") from None
    system.events.emit("sim", "sim", f"simulated body {body.name} added", body=body.name)
    return _body_dict(created)


@router.get("/bodies", dependencies=[VIEWER], responses=refusals(404, 503))
async def list_bodies(system: System = Depends(get_system)) -> list[dict]:
    """The bodies put into the simulated room (not the arms' tool bodies)."""
    return [_body_dict(b) for b in await _ask(_simulation(system), "bodies")]


@router.delete("/bodies/{name}", dependencies=[ENGINEER], responses=refusals(404, 422, 503))
async def delete_body(name: str, system: System = Depends(get_system)) -> dict:
    """Take a body out of the simulated room; 404 an unknown name."""
    sim = _simulation(system)
    try:
        removed = await _ask(sim, "remove_body", name)
    except KeyError:
        raise Refusal(404, f"unknown simulated body {name!r}", field="name") from None
    system.events.emit("sim", "sim", f"simulated body {name} removed", body=name)
    return _body_dict(removed)


@router.get("/catheter", dependencies=[VIEWER], responses=refusals(404, 503))
async def catheter_truth(system: System = Depends(get_system)) -> dict:
    """Where the catheter's tip truly is in the arterial mockup, now ({G}, mm): its angle bent by
    the coil's true field at the drive's true current; the mockup's geometry; null fields before
    the mockup is in the room. What experiment 1 judges the tip angle against."""
    truth = await _ask(_simulation(system), "catheter_truth")
    if truth is None:
        raise Refusal(404, "no simulated catheter in a mockup (simulation.mockup, with the coil and the CID "
                           "simulated)")
    return truth


@router.get("/ultrasound", dependencies=[VIEWER], responses=refusals(404, 503))
async def ultrasound_truth(system: System = Depends(get_system)) -> dict:
    """What the simulated scanner shows, truly, now: the catheter's tip ({G}, mm; null before it
    reaches the tube), the probe's and the phantom's poses; what a detection is judged against."""
    truth = await _ask(_simulation(system), "ultrasound_truth")
    if truth is None:
        raise Refusal(404, "no simulated scanner (simulation.ultrasound is not set)")
    return truth
