"""/api/v1/registration/workspace: the tracker-to-global transform T_O^G (SPEC §3)."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends, HTTPException
from fastapi.responses import JSONResponse

from ..registration import RegistrationRefused
from ..system import System
from .deps import get_system
from .models import RegistrationBody

router = APIRouter(prefix="/api/v1/registration", tags=["registration"])


@router.get("/workspace")
async def get_workspace(system: System = Depends(get_system)) -> dict:
    """The transform in force, where it came from, its fit figures, and the automatic run's progress."""
    return system.registration.as_dict()


@router.post("/workspace", response_model=None)
async def post_workspace(body: RegistrationBody, system: System = Depends(get_system)) -> dict | JSONResponse:
    """From ``pairs`` (200 with the fit, or 422 with the reason and the figures; the old transform
    stays), or ``{"auto": true}`` (202: the UR10 visits the reference points; poll GET)."""
    registration = system.registration
    if body.auto:
        if system.estop_latched:
            raise HTTPException(409, "estop is latched: reset it first")
        try:
            run = registration.start_auto()
        except RegistrationRefused as refused:
            raise HTTPException(409, str(refused)) from None
        return JSONResponse(run.as_dict(), status_code=202)
    assert body.pairs is not None
    tracker = np.array([p.tracker_mm for p in body.pairs]) * 1e-3
    world = np.array([p.global_mm for p in body.pairs]) * 1e-3
    try:
        return registration.fit(tracker, world, "pairs")
    except RegistrationRefused as refused:
        return JSONResponse({"detail": f"{refused.field}: {refused}", "figures": refused.figures,
                             "T_O_G_in_force": registration.T.round(9).tolist()}, status_code=422)


@router.delete("/workspace/auto")
async def cancel_auto(system: System = Depends(get_system)) -> dict:
    """Stop a running automatic registration (the arm goes to standby where it is)."""
    if not system.registration.cancel_auto():
        raise HTTPException(409, "no automatic registration is running")
    return {"cancelled": True}
