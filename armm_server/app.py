"""The FastAPI application: its lifespan owns the System (drivers + tasks), the routers serve API.md."""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from .api import arms, catheter, objects, registration, sim, system, world, ws
from .config import ArmmConfig
from .system import System

API_VERSION = "1"


def _describe_validation(error: RequestValidationError) -> tuple[str, list[dict]]:
    parts, details = [], []
    for item in error.errors():
        loc = [str(p) for p in item.get("loc", ()) if p != "body"]
        field = ".".join(loc) or "body"
        parts.append(f"{field}: {item.get('msg')}")
        details.append({"field": field, "message": item.get("msg"), "type": item.get("type")})
    return "; ".join(parts), details


def web_root() -> Path:
    import web  # the static files ship as package data of the ``web`` package

    return Path(web.__file__).parent


def create_app(config: ArmmConfig) -> FastAPI:
    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        the_system = System(config)
        app.state.system = the_system
        async with the_system.running():
            yield

    app = FastAPI(
        title="ARMM navigation daemon",
        version="0.1.0",
        description="Two UR arms, optical tracking, obstacle-aware control and magnetic catheter steering. "
                    "Units are in field names; poses are in the global frame {G}.",
        lifespan=lifespan,
    )

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, error: RequestValidationError) -> JSONResponse:
        message, details = _describe_validation(error)
        return JSONResponse({"detail": message, "errors": details}, status_code=422)

    for module in (arms, catheter, objects, registration, system, world, sim, ws):
        app.include_router(module.router)
    app.mount("/", StaticFiles(directory=web_root(), html=True), name="web")
    return app
