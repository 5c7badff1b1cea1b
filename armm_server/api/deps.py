"""Shared helpers of the API routers: the System of the running app, and the arm a path names.

Every route is ``async def``: FastAPI runs plain ``def`` routes in a worker thread, and the System
(arm state machines, drivers) belongs to the event loop's thread alone. A command handled in a
thread could interleave with a control step and, say, follow a stop with a stale speedj.

Refusals (their one shape, and the mapping of the services' exceptions) are in ``errors.py``;
``unprocessable`` is re-exported here for the routers that imported it from this module.
"""

from __future__ import annotations

from fastapi import Request

from ..arms.handle import ArmHandle
from ..system import System
from .errors import Refusal, unprocessable

__all__ = ["get_arm", "get_system", "unprocessable"]


async def get_system(request: Request) -> System:
    return request.app.state.system


def get_arm(system: System, name: str) -> ArmHandle:
    """The arm called ``name``, or a 404 naming the arms there are (a typo shows at once)."""
    arm = system.arms.get(name)
    if arm is None:
        raise Refusal(404, f"unknown arm {name!r}; known arms: {', '.join(system.arms)}", field="name")
    return arm
