"""/api/v1/world: the tracked bodies in {G} and the registered objects; the tracker's cameras."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from ..system import System
from .auth import VIEWER
from .deps import get_system
from .errors import refusals

router = APIRouter(prefix="/api/v1", tags=["world"], responses=refusals(401, 403))


@router.get("/world", dependencies=[VIEWER])
async def get_world(system: System = Depends(get_system)) -> dict:
    return system.world_dict()



@router.get("/world/cameras", dependencies=[VIEWER])
async def get_cameras(system: System = Depends(get_system)) -> list[dict]:
    return system.camera_rig
