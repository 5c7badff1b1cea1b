"""/api/v1/objects: register tracked bodies as obstacles (Algorithm 1), list them, remove them;
/api/v1/safety: the speed-and-separation figure each arm uses for the hand."""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Depends
from pydantic import BeforeValidator, Field

from ..objects import ObjectError
from ..system import System
from .auth import OPERATOR, VIEWER
from .deps import get_system
from .errors import Refusal, refusal_from, refusals
from .models import Body, exactly

router = APIRouter(prefix="/api/v1", tags=["objects"], responses=refusals(401, 403))

Length = Annotated[float, Field(ge=1, le=3000, allow_inf_nan=False, strict=True)]  # mm; below 1 mm: not a solid


class ObjectBody(Body):
    label: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]
    body: Annotated[str, Field(min_length=1, max_length=64)]
    dims_mm: Annotated[tuple[Length, Length, Length], BeforeValidator(exactly(3))]
    kind: Literal["static", "dynamic"]
    safety_radius_mm: Annotated[float, Field(ge=1, le=3000, allow_inf_nan=False, strict=True)] | None = None
    carried_by: Annotated[str, Field(min_length=1, max_length=64)] | None = Field(
        None, description="the arm holding the body (a mockup on its flange): every other arm avoids it, that one not")


def _world(system: System):
    """The latest tracker frame (the tracking task publishes an empty one before the first)."""
    world = system.tracking.world.value
    assert world is not None
    return world


@router.post("/objects", status_code=201, dependencies=[OPERATOR], responses=refusals(404, 409, 422))
async def post_object(body: ObjectBody, system: System = Depends(get_system)) -> dict:
    """Register tracked body ``body`` as obstacle ``label`` (Algorithm 1: OBB + safety sphere).
    404 an unknown body, 409 a label taken or a body not seen now, 422 ``carried_by`` no arm or a
    static object (a carried one moves with its arm); nothing is registered then."""
    radius = None if body.safety_radius_mm is None else body.safety_radius_mm * 1e-3
    if body.carried_by is not None:
        if body.carried_by not in system.config.arms:
            raise Refusal(422, f"carried_by: no arm {body.carried_by!r} (arms: {', '.join(system.config.arms)})",
                          field="carried_by")
        if body.kind != "dynamic":
            raise Refusal(422, "carried_by: an object an arm holds moves with it: register it as dynamic",
                          field="carried_by")
    try:
        system.objects.register(body.label, body.body, np.asarray(body.dims_mm) * 1e-3, body.kind == "dynamic",
                                _world(system), radius, body.carried_by)
    except ObjectError as error:
        raise refusal_from(error) from None
    held = "" if body.carried_by is None else f", carried by {body.carried_by}"
    system.events.emit("objects", "objects", f"object {body.label} registered ({body.kind}, body {body.body}{held})",
                       label=body.label)
    return system.objects.describe(body.label, _world(system))


@router.get("/objects", dependencies=[VIEWER])
async def list_objects(system: System = Depends(get_system)) -> list[dict]:
    """Every registered object, placed at the latest frame."""
    world = _world(system)
    return [system.objects.describe(label, world) for label in system.objects.objects]


@router.get("/objects/{label}", dependencies=[VIEWER], responses=refusals(404, 422))
async def get_object(label: str, system: System = Depends(get_system)) -> dict:
    """One registered object; 404 an unknown label."""
    if label not in system.objects.objects:
        raise Refusal(404, f"unknown object {label!r}", field="label")
    return system.objects.describe(label, _world(system))


@router.delete("/objects/{label}", dependencies=[OPERATOR], responses=refusals(404, 422))
async def delete_object(label: str, system: System = Depends(get_system)) -> dict:
    """Stop avoiding an object; 404 an unknown label. Returns what was removed."""
    try:
        description = system.objects.describe(label, _world(system)) if label in system.objects.objects else None
        system.objects.remove(label)
    except ObjectError as error:
        raise refusal_from(error) from None
    system.events.emit("objects", "objects", f"object {label} removed", label=label)
    return description or {"label": label}


@router.get("/safety", dependencies=[VIEWER])
async def safety(system: System = Depends(get_system)) -> dict:
    """The protective separation distance S_p (ISO/TS 15066) each arm uses for the hand, term by term."""
    return {"hand_label": system.config.hand.label,
            "arms": {name: {"separation": arm.separation_dict(),
                            "hand_distance_mm": None if not np.isfinite(arm.hand_distance)
                            else round(arm.hand_distance * 1e3, 1)}
                     for name, arm in system.arms.items()}}
