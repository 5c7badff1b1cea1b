"""The FastAPI application: its lifespan owns the daemon (the System's drivers and tasks, and the
services over them: daemon.py), the routers serve the API of docs/api.md, and its exception
handlers give every refusal the one shape of api/errors.py.

What the routes use is put on ``app.state`` one by one (``system``, ``catheter``, ``registration``,
``telemetry``), so that api/deps.py hands each route its own part, typed, without the API
importing the composition root."""

from __future__ import annotations

import contextlib
import re
from collections.abc import AsyncIterator
from pathlib import Path

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import compile_path

from .access.guard import LOOPBACK_HOSTS, Guard
from .access.roles import Role
from .api import access, arms, catheter, metrics, objects, recordings, registration, sim, system, ultrasound, world, ws
from .api.auth import refusal_before_the_route, require
from .api.deps import no_unknown_query
from .api.errors import (
    DESCRIPTIONS,
    SERVICE_REFUSALS,
    Refusal,
    RefusalBody,
    echoed,
    refusal_from,
    refusal_from_validation,
)
from .config import ArmmConfig
from .daemon import Daemon

API_VERSION = "1"


def install_refusal_handlers(app: FastAPI) -> None:
    """Render every refusal as ``Refusal.body()``: those the routes raise, pydantic's validation
    errors, and any service refusal a route lets through (mapped by ``refusal_from``, the one
    mapping), so no route can answer in another shape."""

    def respond(refusal: Refusal) -> JSONResponse:
        return JSONResponse(refusal.body(), status_code=refusal.status_code, headers=refusal.headers)

    async def refused(request: Request, error: Exception) -> JSONResponse:
        assert isinstance(error, Refusal)
        return respond(error)

    async def invalid(request: Request, error: Exception) -> JSONResponse:
        assert isinstance(error, RequestValidationError)
        return respond(await refusal_before_the_route(request) or refusal_from_validation(error.errors()))

    async def service_refused(request: Request, error: Exception) -> JSONResponse:
        return respond(refusal_from(error))

    async def http_error(request: Request, error: Exception) -> JSONResponse:
        # FastAPI's own: a body that is not even text (400 "There was an error parsing the body")
        # is invalid input like any other, answered as the 422 the schema documents
        assert isinstance(error, StarletteHTTPException)
        if error.status_code == 400:
            return respond(await refusal_before_the_route(request)
                           or Refusal(422, "request body: not a JSON document (not UTF-8 text)", field="body"))
        return respond(Refusal(error.status_code, str(error.detail), headers=error.headers))

    app.add_exception_handler(StarletteHTTPException, http_error)
    app.add_exception_handler(Refusal, refused)
    app.add_exception_handler(RequestValidationError, invalid)
    for kind in SERVICE_REFUSALS:
        app.add_exception_handler(kind, service_refused)


def web_root() -> Path:
    import web  # the static files ship as package data of the ``web`` package

    return Path(web.__file__).parent


def create_app(config: ArmmConfig, served_host: str | None = None) -> FastAPI:
    """The app for ``config``; ``served_host`` (the address it is bound to, when not a wildcard)
    is a Host the guard accepts beside the loopback names, unless ``access.allowed_hosts`` says."""
    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        daemon = Daemon(config)
        app.state.daemon = daemon
        app.state.system = daemon.system
        app.state.catheter = daemon.catheter
        app.state.registration = daemon.registration
        app.state.telemetry = daemon.telemetry
        app.state.metrics = daemon.metrics
        app.state.recorder = daemon.recorder
        app.state.ultrasound = daemon.ultrasound
        app.state.access = daemon.access
        async with daemon.running():
            yield

    app = FastAPI(
        title="ARMM navigation daemon",
        version="0.1.0",
        description="Two UR arms, optical tracking, obstacle-aware control and magnetic catheter steering. "
                    "Units are in field names; poses are in the global frame {G}.",
        lifespan=lifespan,
        dependencies=[Depends(no_unknown_query)],
    )

    install_refusal_handlers(app)
    install_openapi(app)
    for module in (access, arms, catheter, metrics, objects, recordings, registration, system, world, sim, ultrasound,
                   ws):
        app.include_router(module.router)
    install_api_fallback(app)
    app.mount("/", StaticFiles(directory=web_root(), html=True), name="web")
    settings = config.access
    hosts = settings.allowed_hosts
    if hosts is None:
        hosts = [*LOOPBACK_HOSTS, *([served_host] if served_host and served_host not in ("0.0.0.0", "::") else [])]
    app.add_middleware(Guard, allowed_hosts=hosts, cors_origins=settings.cors_origins,
                       max_body_bytes=settings.max_body_bytes)
    if settings.cors_origins:  # outside the guard: a preflight is answered before it
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_credentials=False,
                           allow_methods=["GET", "POST", "DELETE"], allow_headers=["Authorization", "Content-Type"],
                           expose_headers=["X-Armm-Audit-Seq"])
    return app


def install_openapi(app: FastAPI) -> None:
    """The OpenAPI document as the daemon answers: every 422 in the one refusal shape (FastAPI
    documents its own validation error for a route that does not list 422, which the daemon never
    sends), and a 413 on every route that takes a body (the guard's cap)."""
    generate = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is not None:
            return app.openapi_schema
        document = generate()
        refusal = {"content": {"application/json": {"schema": {"$ref": "#/components/schemas/RefusalBody"}}}}
        for operations in document["paths"].values():
            for operation in operations.values():
                responses = operation.get("responses", {})
                if "422" in responses:
                    responses["422"] = {"description": DESCRIPTIONS[422], **refusal}
                if "requestBody" in operation:
                    responses["413"] = {"description": DESCRIPTIONS[413], **refusal}
        schemas = document.get("components", {}).get("schemas", {})
        if "RefusalBody" not in schemas:
            schemas.update(RefusalBody.model_json_schema(ref_template="#/components/schemas/{model}")["$defs"])
        for unused in ("HTTPValidationError", "ValidationError"):
            schemas.pop(unused, None)
        app.openapi_schema = document
        return document

    app.openapi = openapi  # type: ignore[method-assign]


_METHODS = ["GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"]


def install_api_fallback(app: FastAPI) -> None:
    """An /api/ request that no route takes in full: a 405 naming the methods its path takes (and
    an ``Allow`` header), or a 404 — as JSON, in the refusals' shape. Without it the static files
    mounted at ``/`` answered, with a plain-text 405 for any method on any path. Install it after
    every API route and before the mount. The methods come from the OpenAPI document (the routes'
    own public description), its path templates compiled once."""
    templates: list[tuple[re.Pattern[str], list[str]]] = []

    async def fallback(request: Request, rest: str) -> JSONResponse:
        if not templates:
            for template, operations in app.openapi()["paths"].items():
                templates.append((compile_path(template)[0], [m.upper() for m in operations if m.upper() in _METHODS]))
        path = request.url.path
        allowed = sorted({method for regex, methods in templates if regex.match(path) for method in methods})
        if allowed:
            detail = f"{request.method} is not allowed on {echoed(path, 200)}: {', '.join(allowed)}"
            return JSONResponse({"detail": detail, "allowed": allowed}, status_code=405,
                                headers={"Allow": ", ".join(allowed)})
        return JSONResponse({"detail": "Not Found"}, status_code=404)  # as every unknown path answers

    app.add_api_route("/api/{rest:path}", fallback, methods=_METHODS, include_in_schema=False,
                      dependencies=[Depends(require(Role.viewer))])  # what exists is not told to strangers
