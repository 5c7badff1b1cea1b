"""Who is calling, and may they: the routes' dependencies for roles and for the control lease.

Every route but /health and /ready names the least role it needs (``dependencies=[VIEWER]`` and
so on, or a parameter ``identity: Identity = IN_CONTROL`` where it needs the caller too). The
token comes in ``Authorization: Bearer …`` (never a cookie: a page of another site cannot make
the browser send it). A missing or bad token is a 401 with ``WWW-Authenticate``, held for longer
each time an address keeps failing (access/service.py); a role too low is a 403 naming the role
needed. The identity found is left in the request's scope for the audit row (access/guard.py).
"""

from __future__ import annotations

from fastapi import Depends
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.requests import HTTPConnection

from ..access.guard import IDENTITY_KEY
from ..access.lease import LeaseRefused
from ..access.roles import Role
from ..access.service import Access
from ..access.tokens import Identity
from .errors import Refusal, refusal_from

_bearer = HTTPBearer(auto_error=False, bearerFormat="armm.<id>.<secret>",
                     description="a token from `armm-server token create`, or the first-start one in "
                                 "`<state dir>/token`")
CHALLENGE = {"WWW-Authenticate": 'Bearer realm="armm"'}


def get_access(connection: HTTPConnection) -> Access:
    return connection.app.state.access


def client_address(connection: HTTPConnection) -> str:
    return connection.client.host if connection.client else "unknown"


async def identify(connection: HTTPConnection, token: str | None) -> Identity:
    """The caller's identity, or a 401."""
    identity = await get_access(connection).authenticate(token, client_address(connection))
    if identity is None:
        why = "a bearer token is needed" if not token else "the token is not valid (unknown, revoked or mistyped)"
        raise Refusal(401, f"{why}: send 'Authorization: Bearer <token>'", headers={
            "WWW-Authenticate": 'Bearer realm="armm"' + ("" if not token else ', error="invalid_token"')})
    connection.scope[IDENTITY_KEY] = identity
    return identity


def check_role(identity: Identity, role: Role) -> Identity:
    """``identity`` if its role is ``role`` or above; a 403 naming the role needed otherwise."""
    if identity.role < role:
        raise Refusal(403, f"this needs the {role} role; {identity.name} is a {identity.role}",
                      extra={"role_needed": str(role), "role": str(identity.role)})
    return identity


def require(role: Role):
    async def dependency(connection: HTTPConnection,
                         credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> Identity:
        return check_role(await identify(connection, None if credentials is None else credentials.credentials), role)

    dependency.__name__ = f"require_{role}"
    dependency.role = role  # type: ignore[attr-defined]  # read by least_role
    return dependency


def least_role(route: object) -> Role | None:
    """The role a route's dependencies require (the highest of them), or None for an open route."""
    found: list[Role] = []

    def walk(dependant) -> None:
        for sub in dependant.dependencies:
            role = getattr(sub.call, "role", None)
            if role is not None:
                found.append(role)
            walk(sub)

    dependant = getattr(route, "dependant", None)
    if dependant is not None:
        walk(dependant)
    return max(found) if found else None


async def refusal_before_the_route(connection: HTTPConnection) -> Refusal | None:
    """The 401 or 403 of a request refused before its route's own dependencies ran (a body that is
    not JSON is refused while it is read, an unknown query parameter by the app's dependency): a
    caller without the right token learns that first, as from every other route, and nothing
    about what the route would accept."""
    if IDENTITY_KEY in connection.scope:
        return None
    role = least_role(connection.scope.get("route"))
    if role is None:
        return None
    scheme, _, token = connection.headers.get("authorization", "").partition(" ")
    token = token.strip()
    try:
        check_role(await identify(connection, token if scheme.lower() == "bearer" and token else None), role)
    except Refusal as refusal:
        return refusal
    return None


def hold_control(connection: HTTPConnection, identity: Identity) -> Identity:
    """``identity`` if it holds the control lease; a 409 naming the holder otherwise."""
    try:
        get_access(connection).lease.check(identity)
    except LeaseRefused as refused:
        raise refusal_from(refused) from None
    return identity


async def _in_control(connection: HTTPConnection, identity: Identity = Depends(require(Role.operator))) -> Identity:
    """An operator (or engineer) who holds the control lease."""
    return hold_control(connection, identity)


VIEWER = Depends(require(Role.viewer))
OPERATOR = Depends(require(Role.operator))
ENGINEER = Depends(require(Role.engineer))
IN_CONTROL = Depends(_in_control)
