"""/api/v1/world: the tracked bodies in {G} and the registered objects."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from ..system import System
from .deps import get_system

router = APIRouter(prefix="/api/v1", tags=["world"])


@router.get("/world")
async def get_world(system: System = Depends(get_system)) -> dict:
    return system.world_dict()

