"""One shape for every refusal of the API, and the one place the services' refusals are mapped to it.

A client (the dashboard, a console, a script) handles every 404, 409, 422 and 503 the same way:

    {"detail": str, "field"?: str, "limit"?: str | number, "state"?: str, "holder"?: str}

``detail`` is always a sentence a person can read (it names the field and the limit, or the state);
the other keys are there when the daemon knows them, so a program need not parse the sentence.
A few refusals add context of their own beside these keys (a refused registration fit carries its
``figures``; a validation refusal lists every problem in ``errors``). A refused request changes
nothing: refusals are raised before anything is applied.

The services (arm, catheter, registration, objects) raise their own exceptions and know nothing of
HTTP; :func:`refusal_from` is the only translation of those into a :class:`Refusal`, and
:func:`refusal_from_validation` the only translation of pydantic's validation errors.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from fastapi import HTTPException
from pydantic import BaseModel, ConfigDict, Field

from ..access.lease import LeaseRefused
from ..arm import CommandRefused
from ..objects import ObjectError
from ..services.catheter import CatheterRefused
from ..services.registration import RegistrationRefused
from ..worker import WorkerError

Limit = str | int | float

#: The service exceptions that are refusals (the app installs one handler for all of them).
SERVICE_REFUSALS: tuple[type[Exception], ...] = (CommandRefused, CatheterRefused, RegistrationRefused, ObjectError,
                                                WorkerError, LeaseRefused)

# Where pydantic keeps a constraint's bound in an error's ``ctx`` (our own custom errors use
# ``limit``); the first one present is the limit the value broke.
_LIMIT_KEYS = ("limit", "le", "lt", "ge", "gt", "max_length", "min_length", "multiple_of", "pattern", "expected")
# FastAPI prefixes a request error's location with where the value came from.
_SOURCES = frozenset({"body", "query", "path", "header", "cookie"})
# pydantic's prefixes of a validator's own message: noise in a sentence for people.
_MESSAGE_PREFIXES = ("Value error, ", "Assertion failed, ")


def echoed(text: str, limit: int = 64) -> str:
    """What a refusal repeats of a name or path the client sent: at most ``limit`` characters (a
    name is echoed, not a payload)."""
    return text if len(text) <= limit else text[:limit] + "…"


class Refusal(HTTPException):
    """A request the daemon refuses, with everything a client needs to say why.

    It subclasses FastAPI's HTTPException so that, raised anywhere a route runs (a dependency
    included), FastAPI stops the request there; the handler app.py installs renders
    :meth:`body`. ``holder`` is for refusals on behalf of whoever holds a resource (an arm's
    owner); ``state`` for those the current state does not allow.
    """

    def __init__(self, status_code: int, detail: str, *, field: str | None = None, limit: Limit | None = None,
                 state: str | None = None, holder: str | None = None,
                 extra: Mapping[str, Any] | None = None, headers: Mapping[str, str] | None = None) -> None:
        if not 400 <= status_code <= 599:
            raise ValueError(f"a refusal is a 4xx or 5xx status, not {status_code}")
        if not isinstance(detail, str) or not detail:
            raise ValueError("a refusal needs a detail sentence")
        clash = set(extra or ()) & {"detail", "field", "limit", "state", "holder"}
        if clash:
            raise ValueError(f"extra keys may not replace the refusal's own: {sorted(clash)}")
        super().__init__(status_code, detail, headers=dict(headers) if headers else None)
        self.detail: str = detail
        self.field = field
        self.limit = limit
        self.state = state
        self.holder = holder
        self.extra = dict(extra or {})

    def body(self) -> dict[str, Any]:
        """The JSON body: ``detail``, then each optional key only when it is known (never null)."""
        out: dict[str, Any] = {"detail": self.detail}
        for key in ("field", "limit", "state", "holder"):
            value = getattr(self, key)
            if value is not None:
                out[key] = value
        out.update(self.extra)
        return out

    def __str__(self) -> str:
        return f"{self.status_code}: {self.detail}"


class RefusalItem(BaseModel):
    """One problem of a request (a validation refusal lists each of them in ``errors``)."""

    detail: str = Field(description="the problem in a sentence, naming the field path and the constraint")
    field: str | None = Field(None, description="dotted path of the request field at fault, when there is one")
    limit: Limit | None = Field(None, description="the bound the value broke, in the field's units")


class RefusalBody(RefusalItem):
    """The body of every 404, 409, 422 and 503 refusal (documented in OpenAPI for each route)."""

    model_config = ConfigDict(extra="allow")

    state: str | None = Field(None, description="the state that does not allow the command (409)")
    holder: str | None = Field(None, description="who holds the resource (409)")
    errors: list[RefusalItem] | None = Field(None, description="validation refusals: every problem found")


DESCRIPTIONS = {
    401: "No valid bearer token (a `WWW-Authenticate` header says how to send one)",
    403: "The token's role is below the one the route needs (`role_needed`)",
    413: "The request body is larger than `access.max_body_bytes`",
    404: "Unknown resource (the detail names it)",
    409: "The current state does not allow the command (the detail names the state); nothing changed",
    422: "Invalid input (the detail names the field and the limit); nothing changed",
    503: "Not available now",
}


def refusals(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for a route: each status documented with the one refusal shape.

    Listing 422 also replaces FastAPI's default validation-error schema, which is not what the
    daemon sends.
    """
    return {status: {"model": RefusalBody, "description": DESCRIPTIONS[status]} for status in statuses}


def unprocessable(field: str, message: str, limit: Limit | None = None) -> Refusal:
    """A 422 for a value the daemon itself checks (beyond the body's schema): workspace, speed, reach."""
    return Refusal(422, f"{field}: {message}", field=field, limit=limit)


def refusal_from(error: Exception, *, state: str | None = None,
                 extra: Mapping[str, Any] | None = None) -> Refusal:
    """The one mapping of a service's refusal exception to a :class:`Refusal`.

    ``state`` and ``extra`` are what the caller knows beside the exception (an arm's state).
    Attributes ``limit``, ``state`` and ``holder`` on the exception are carried over when a
    service sets them, so a service can say more without a change here.
    """
    if isinstance(error, Refusal):
        return error
    message = str(error)
    field: str | None = getattr(error, "field", None)
    if isinstance(error, CommandRefused | LeaseRefused):  # the lease carries its own state and holder
        status = 409
    elif isinstance(error, CatheterRefused):
        status = error.status
        if field == "state":  # the catheter's word for "the current state refuses": not a request field
            field = None
    elif isinstance(error, RegistrationRefused):
        # a fit the figures refuse is invalid input; starting a run the state does not allow is a conflict
        # the store not writable is the daemon's problem, not the request's
        status = 409 if error.field == "auto" else 503 if error.field == "store" else 422
        if status == 503:
            field = None
        if status == 422:
            extra = {"figures": error.figures, **(extra or {})}
    elif isinstance(error, ObjectError):
        status = error.status
    elif isinstance(error, WorkerError):  # the planning worker crashed or ran out of time: try again
        status = 503
    else:
        raise TypeError(f"{type(error).__name__} is not a refusal the API knows") from error
    detail = f"{field}: {message}" if status == 422 and field else message  # 422s name their field first
    return Refusal(status, detail, field=field, limit=getattr(error, "limit", None),
                   state=state if state is not None else getattr(error, "state", None),
                   holder=getattr(error, "holder", None), extra=extra)


def _limit_of(ctx: Mapping[str, Any] | None) -> Limit | None:
    for key in _LIMIT_KEYS:
        if ctx and key in ctx:
            value = ctx[key]
            return value if isinstance(value, int | float) and not isinstance(value, bool) else str(value)
    return None


def _problem(error: Mapping[str, Any]) -> RefusalItem:
    """One pydantic error as a sentence: ``pairs.0.tracker_mm[0]: Input should be a finite number``.

    ``field`` is the dotted path of the field; a component of a vector (trailing indices) is not
    a field of its own, so it appears in the sentence only.
    """
    loc = list(error.get("loc", ()))
    if loc and loc[0] in _SOURCES:
        loc = loc[1:]
    components: list[int] = []
    while loc and isinstance(loc[-1], int):
        components.insert(0, loc.pop())
    field = ".".join(str(part) for part in loc) or None
    message = str(error.get("msg", "invalid"))
    for prefix in _MESSAGE_PREFIXES:
        message = message.removeprefix(prefix)
    ctx = error.get("ctx")
    if error.get("type") == "json_invalid":
        reason = ctx.get("error") if ctx else None
        at = f" at character {components[0]}" if components else ""
        return RefusalItem(detail=f"request body: {message}{f' ({reason})' if reason else ''}{at}", field="body")
    where = (field or "request body") + "".join(f"[{k}]" for k in components)
    return RefusalItem(detail=f"{where}: {message}", field=field, limit=_limit_of(ctx))


def refusal_from_validation(errors: Sequence[Mapping[str, Any]]) -> Refusal:
    """A 422 for a request that fails its schema: the first problem's field and limit, every
    problem in the sentence and in ``errors``."""
    problems = [_problem(e) for e in errors] or [RefusalItem(detail="request: invalid")]
    first = problems[0]
    return Refusal(422, "; ".join(p.detail for p in problems), field=first.field, limit=first.limit,
                   extra={"errors": [p.model_dump(exclude_none=True) for p in problems]})

