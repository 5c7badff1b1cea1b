"""docs/api.md and the routes the daemon serves cannot drift apart.

The reference names each endpoint in a heading ``### METHOD /path`` (``WS`` for a WebSocket);
these tests hold that list equal to the app's OpenAPI document (and its WebSocket routes), and
each endpoint's section to the request fields and query parameters OpenAPI declares for it.
"""

from __future__ import annotations

import importlib
import pkgutil
import re
from pathlib import Path

import pytest
from fastapi import APIRouter
from starlette.routing import WebSocketRoute

from armm_server import api
from armm_server.app import create_app
from armm_server.config import ArmmConfig
from tests.conftest import ROOT

DOC = ROOT / "docs" / "api.md"
HEADING = re.compile(r"^### (GET|POST|PUT|PATCH|DELETE|WS) (/\S*)\s*$", re.MULTILINE)
ANY_HEADING = re.compile(r"^#{1,3} ", re.MULTILINE)
HTTP_METHODS = {"get", "post", "put", "patch", "delete"}


def sections(text: str) -> dict[tuple[str, str], str]:
    """(METHOD, /path) → the text of its section (up to the next heading of level 1–3)."""
    out: dict[tuple[str, str], str] = {}
    for match in HEADING.finditer(text):
        key = (match.group(1), match.group(2))
        assert key not in out, f"{key[0]} {key[1]} is documented twice"
        following = ANY_HEADING.search(text, match.end())
        out[key] = text[match.end():following.start() if following else len(text)]
    return out


@pytest.fixture
def documented() -> dict[tuple[str, str], str]:
    return sections(DOC.read_text(encoding="utf-8"))


@pytest.fixture
def openapi(config: ArmmConfig) -> dict:
    return create_app(config).openapi()


def served(openapi: dict) -> set[tuple[str, str]]:
    return {(method.upper(), path) for path, operations in openapi["paths"].items()
            for method in operations if method in HTTP_METHODS}


def test_the_parser_finds_headings_and_only_those() -> None:
    """The convention itself: a test that can never fail for want of a match would check nothing."""
    text = "# t\n### GET /a/{x}\nbody `q`\n## Next\n### WS /ws\nframes\n#### POST /not-a-heading\n"
    found = sections(text)
    assert set(found) == {("GET", "/a/{x}"), ("WS", "/ws")}
    assert "`q`" in found[("GET", "/a/{x}")] and "Next" not in found[("GET", "/a/{x}")]
    with pytest.raises(AssertionError):
        sections("### GET /a\n### GET /a\n")


def test_every_served_route_is_documented_and_every_documented_route_is_served(documented, openapi) -> None:
    http = {key for key in documented if key[0] != "WS"}
    routes = served(openapi)
    assert len(routes) > 20
    undocumented = sorted(f"{m} {p}" for m, p in routes - http)
    unserved = sorted(f"{m} {p}" for m, p in http - routes)
    assert not undocumented, f"served but not in docs/api.md: {undocumented}"
    assert not unserved, f"in docs/api.md but not served: {unserved}"


def websockets() -> set[tuple[str, str]]:
    """The WebSocket routes of every router of armm_server.api (OpenAPI does not list them)."""
    found = set()
    for module in pkgutil.iter_modules(api.__path__):
        router = getattr(importlib.import_module(f"{api.__name__}.{module.name}"), "router", None)
        if isinstance(router, APIRouter):
            found |= {("WS", route.path) for route in router.routes
                      if isinstance(route, WebSocketRoute)}
    return found


def test_every_websocket_is_documented_and_served(documented) -> None:
    assert websockets() == {key for key in documented if key[0] == "WS"} == {("WS", "/ws/telemetry"),
                                                                             ("WS", "/ws/ultrasound")}


def _resolve(schema: dict, openapi: dict) -> dict:
    while "$ref" in schema:
        schema = openapi["components"]["schemas"][schema["$ref"].rsplit("/", 1)[-1]]
    return schema


def test_each_section_names_its_request_fields_query_parameters_and_success_status(documented, openapi) -> None:
    missing = []
    for path, operations in openapi["paths"].items():
        for method, operation in operations.items():
            section = documented.get((method.upper(), path), "")
            names = [p["name"] for p in operation.get("parameters", []) if p["in"] == "query"]
            body = operation.get("requestBody", {}).get("content", {}).get("application/json")
            if body is not None:
                names += list(_resolve(body["schema"], openapi).get("properties", {}))
            missing += [f"{method.upper()} {path}: `{name}`" for name in names if f"`{name}`" not in section]
            missing += [f"{method.upper()} {path}: status {status}" for status in operation["responses"]
                        if status.startswith("2") and status != "200" and status not in section]
    assert not missing, f"docs/api.md does not mention: {missing}"


def test_the_error_section_documents_every_key_of_the_refusal_shape(openapi) -> None:
    text = DOC.read_text(encoding="utf-8")
    errors = text[text.index("## Errors"):text.index("## Arm states")]
    keys = set(openapi["components"]["schemas"]["RefusalBody"]["properties"])
    assert keys >= {"detail", "field", "limit", "state", "holder"}
    assert not [k for k in keys if f"`{k}`" not in errors]


def test_openapi_documents_every_refusal_with_the_one_shape(openapi) -> None:
    """FastAPI's default 422 schema (a list of loc/msg/type) is not what the daemon sends."""
    assert "HTTPValidationError" not in openapi["components"]["schemas"]
    wrong = []
    for path, operations in openapi["paths"].items():
        for method, operation in operations.items():
            for status, response in operation["responses"].items():
                if status[0] in "45" and path not in ("/health", "/ready"):
                    schema = response.get("content", {}).get("application/json", {}).get("schema", {})
                    if schema.get("$ref", "").rsplit("/", 1)[-1] != "RefusalBody":
                        wrong.append(f"{method.upper()} {path} {status}")
    assert not wrong


def _text_files() -> list[Path]:
    skip = {"node_modules", "__pycache__"}
    out = []
    for top in ROOT.iterdir():
        if top.name.startswith(".") or top.name.endswith(".egg-info"):
            continue
        for path in [top] if top.is_file() else top.rglob("*"):
            if path.is_file() and path.suffix in {".md", ".py", ".yaml", ".yml", ".toml", ".json", ".js", ".html",
                                                   ".cfg", ".txt", ""} and not skip & set(path.parts):
                out.append(path)
    return out


def test_nothing_in_the_repository_points_outside_it() -> None:
    """The reference used to live beside the repository; a clone has only what is inside it."""
    outside = "../" + "shared"  # spelt apart so that this file does not match itself
    files = _text_files()
    assert ROOT / "README.md" in files and DOC in files
    hits = [str(p.relative_to(ROOT)) for p in files if outside in p.read_text(encoding="utf-8", errors="replace")]
    assert not hits


def test_no_citation_names_a_document_the_repository_does_not_carry() -> None:
    """The code and the docs cite their own pages (docs/algorithms.md …), not the specification or
    the notes the project was built from, which a clone does not have."""
    cited = re.compile("SPEC" + r"\s*§|" + "reference" + r"\s+notes|"  # spelt apart, as above
                       + r"\b(" + "DESIGN" + "|" + "API" + r")\.md")
    hits = [str(p.relative_to(ROOT)) for p in _text_files()
            if cited.search(p.read_text(encoding="utf-8", errors="replace"))]
    assert not hits


PAGES = ["README.md", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md"))]


@pytest.mark.parametrize("page", PAGES)
def test_relative_links_resolve_inside_the_repository(page: str) -> None:
    source = ROOT / page
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", source.read_text(encoding="utf-8")):
        if "://" in target or target.startswith("mailto:"):
            continue
        resolved = (source.parent / target).resolve()
        assert resolved.is_relative_to(ROOT) and resolved.exists(), f"{page} links to {target}"
