"""Shared helpers of the API routers: the System of the running app, and the error shapes.

Every route is ``async def``: FastAPI runs plain ``def`` routes in a worker thread, and the System
(arm state machines, drivers) belongs to the event loop's thread alone. A command handled in a
thread could interleave with a control step and, say, follow a stop with a stale speedj.
"""

from __future__ import annotations

from fastapi import HTTPException, Request

from ..arm import Arm
from ..system import System


async def get_system(request: Request) -> System:
    return request.app.state.system


def get_arm(system: System, name: str) -> Arm:
    arm = system.arms.get(name)
    if arm is None:
        raise HTTPException(404, f"unknown arm {name!r}; known arms: {', '.join(system.arms)}")
    return arm


def unprocessable(field: str, message: str) -> HTTPException:
    return HTTPException(422, f"{field}: {message}")
