"""/api/v1/control (the operator lease), /api/v1/audit (the audit log), /api/v1/access/me."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Query
from starlette.requests import HTTPConnection

from ..access.roles import Role
from ..access.tokens import Identity
from .auth import ENGINEER, OPERATOR, VIEWER, get_access
from .errors import refusals

router = APIRouter(prefix="/api/v1", tags=["access"], responses=refusals(401, 403))


@router.get("/access/me")
async def whoami(identity: Identity = VIEWER) -> dict:
    """The caller's token name and role (what a console shows, and what it may offer)."""
    return {"name": identity.name, "role": str(identity.role),
            "roles": [str(r) for r in Role if r <= identity.role]}


@router.get("/control")
async def get_control(connection: HTTPConnection, _: Identity = VIEWER) -> dict:
    """Who holds the control lease, since when, and (with a presence timeout) when it lapses."""
    return get_access(connection).lease.status()


@router.post("/control", responses=refusals(409))
async def take_control(connection: HTTPConnection, identity: Identity = OPERATOR) -> dict:
    """Take the control lease, or renew it (presence) when already held; 409 naming the holder
    when another operator holds it. An engineer takes it over (an event, and so an audit row)."""
    return get_access(connection).lease.take(identity)  # a LeaseRefused is a 409 (errors.refusal_from)


@router.delete("/control", responses=refusals(409))
async def release_control(connection: HTTPConnection, identity: Identity = OPERATOR) -> dict:
    """Hand the control lease back (an engineer may end another's); 409 when not held."""
    return get_access(connection).lease.release(identity)


@router.get("/audit", responses=refusals(422))
async def audit(connection: HTTPConnection, _: Identity = ENGINEER,
                since: int = Query(0, ge=0, le=2**62, description="rows after this sequence number"),
                limit: int = Query(100, ge=1, le=1000),
                actor: str | None = Query(None, max_length=64, description="a token's name, or an event source")
                ) -> dict:
    """Audit rows after ``since``, oldest first, at most ``limit``, of one ``actor`` if given."""
    log = get_access(connection).audit
    rows = await asyncio.to_thread(log.query, since, limit, actor)
    return {"rows": rows, "last_seq": log.last_seq}
