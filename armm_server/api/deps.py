"""Shared helpers of the API routers: the System of the running app, its services, and the arm a
path names. The app's lifespan puts each on ``app.state`` (app.py); a route asks for what it uses.
(An ``HTTPConnection``, not a ``Request``: the WebSocket route asks for them too.)

Every route is ``async def``: FastAPI runs plain ``def`` routes in a worker thread, and the System
(arm state machines, drivers) belongs to the event loop's thread alone. A command handled in a
thread could interleave with a control step and, say, follow a stop with a stale speedj.

Refusals (their one shape, and the mapping of the services' exceptions) are in ``errors.py``;
``unprocessable`` is re-exported here for the routers that imported it from this module.
"""

from __future__ import annotations

from starlette.requests import HTTPConnection

from ..arms.handle import ArmHandle
from ..services.catheter import CatheterService
from ..services.metrics import Metrics
from ..services.recording import Recorder
from ..services.registration import WorkspaceRegistration
from ..services.telemetry import Telemetry
from ..system import System
from .auth import refusal_before_the_route
from .errors import Refusal, echoed, unprocessable

__all__ = ["get_arm", "get_catheter_service", "get_metrics_service", "get_recorder", "get_registration_service",
           "get_system", "get_telemetry_service", "unprocessable"]


async def get_system(connection: HTTPConnection) -> System:
    return connection.app.state.system


async def get_catheter_service(connection: HTTPConnection) -> CatheterService:
    return connection.app.state.catheter


async def get_registration_service(connection: HTTPConnection) -> WorkspaceRegistration:
    return connection.app.state.registration


async def get_telemetry_service(connection: HTTPConnection) -> Telemetry:
    return connection.app.state.telemetry


async def get_metrics_service(connection: HTTPConnection) -> Metrics:
    return connection.app.state.metrics


async def get_recorder(connection: HTTPConnection) -> Recorder:
    return connection.app.state.recorder


async def no_unknown_query(connection: HTTPConnection) -> None:
    """Refuse a query parameter the route does not take (422), as bodies refuse unknown keys: a
    misspelt ``sinse=`` must not be ignored in silence."""
    route = connection.scope.get("route")
    if route is None or connection.scope["type"] != "http" or not connection.query_params:
        return
    known = _query_names.get(id(route))
    if known is None:
        known = _query_names[id(route)] = frozenset(_query_aliases(route.dependant))
    unknown = sorted(set(connection.query_params) - known)
    if unknown:
        refused = await refusal_before_the_route(connection)
        if refused is not None:
            raise refused
        takes = ", ".join(sorted(known)) or "none"
        raise Refusal(422, f"query parameter {echoed(unknown[0])!r} is not one this route takes ({takes})",
                      field=echoed(unknown[0]))


_query_names: dict[int, frozenset[str]] = {}  # by id(route): routes live as long as the app


def _query_aliases(dependant) -> set[str]:
    names = {field.alias for field in dependant.query_params}
    for sub in dependant.dependencies:
        names |= _query_aliases(sub)
    return names


def get_arm(system: System, name: str) -> ArmHandle:
    """The arm called ``name``, or a 404 naming the arms there are (a typo shows at once)."""
    arm = system.arms.get(name)
    if arm is None:
        raise Refusal(404, f"unknown arm {echoed(name)!r}; known arms: {', '.join(system.arms)}", field="name")
    return arm
