"""/api/v1/registration/workspace: the tracker-to-global transform T_O^G (docs/algorithms.md: registration and
objects)."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse

from ..access.tokens import Identity
from ..services.registration import RegistrationRefused, WorkspaceRegistration
from ..system import System
from .auth import ENGINEER, OPERATOR, VIEWER, hold_control
from .deps import get_registration_service, get_system
from .errors import Refusal, refusal_from, refusals
from .models import RegistrationBody

router = APIRouter(prefix="/api/v1/registration", tags=["registration"], responses=refusals(401, 403))


@router.get("/workspace", dependencies=[VIEWER])
async def get_workspace(registration: WorkspaceRegistration = Depends(get_registration_service)) -> dict:
    """The transform in force, where it came from, its fit figures, and the automatic run's progress."""
    return registration.as_dict()


@router.post("/workspace", response_model=None, responses={202: {"description": "The automatic run started"},
                                                            **refusals(409, 422, 503)})
async def post_workspace(body: RegistrationBody, request: Request, identity: Identity = ENGINEER,
                         system: System = Depends(get_system),
                         registration: WorkspaceRegistration = Depends(get_registration_service)
                         ) -> dict | JSONResponse:
    """From ``pairs`` (200 with the fit, or 422 with the reason and the figures; the old transform
    stays), or ``{"auto": true}`` (202: the UR10 visits the reference points; poll GET)."""
    if body.auto:
        hold_control(request, identity)  # the run moves the UR10
        if system.estop_latched:
            raise Refusal(409, "estop is latched: reset it first", state="estop")
        try:
            run = registration.start_auto()
        except RegistrationRefused as refused:
            raise refusal_from(refused) from None
        return JSONResponse(run.as_dict(), status_code=202)
    assert body.pairs is not None
    tracker = np.array([p.tracker_mm for p in body.pairs]) * 1e-3
    world = np.array([p.global_mm for p in body.pairs]) * 1e-3
    try:
        return await registration.fit_off_loop(tracker, world, "pairs")
    except RegistrationRefused as refused:
        # the transform still in force rides along, so a console shows what the arms use now
        raise refusal_from(refused, extra={"T_O_G_in_force": registration.T.round(9).tolist()}) from None


@router.post("/workspace/config", dependencies=[ENGINEER], responses=refusals(503))
async def use_configured(registration: WorkspaceRegistration = Depends(get_registration_service)) -> dict:
    """Put the configuration's ``tracker_to_global`` in force, explicitly: after a stored
    registration that could not be used (the daemon is not ready until then), or to drop a fit. The
    unusable file is kept beside the store, renamed; the configured transform is stored instead."""
    try:
        return registration.use_config()
    except RegistrationRefused as refused:
        raise refusal_from(refused) from None


@router.delete("/workspace/auto", dependencies=[OPERATOR], responses=refusals(409))
async def cancel_auto(registration: WorkspaceRegistration = Depends(get_registration_service)) -> dict:
    """Stop a running automatic registration (the arm goes to standby where it is)."""
    if not registration.cancel_auto():
        raise Refusal(409, "no automatic registration is running", state=registration.auto.state)
    return {"cancelled": True}
