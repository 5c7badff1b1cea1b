"""The guard every request passes before a route sees it (an ASGI middleware).

- **Hosts.** A request whose ``Host`` is not one the daemon serves is refused (400): a page on
  another site cannot reach the daemon through DNS rebinding.
- **Origins.** A WebSocket opened from a page of another origin is closed (1008) unless that
  origin is configured (``access.cors_origins``); browsers send ``Origin``, scripts need not.
- **Body caps.** An API request body beyond ``access.max_body_bytes`` gets a 413 before it is
  read further: never a 10 MB JSON parsed on the event loop the daemon steers with.
- **Audit.** Every API command (anything but a read) and every refusal of authentication or
  role is written to the audit log with who sent it, from where, the body and the outcome (a
  command refused with 409 or 422 is an event as well); the
  answer is held until the row is committed, and carries its sequence number in
  ``X-Armm-Audit-Seq``. If the log cannot be written, the answer is a 503 saying the command was
  carried out but not recorded.

Authentication and roles are the routes' dependencies (api/auth.py): a route says which role it
needs, and leaves the identity it found in the request's scope for the row written here.
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any
from urllib.parse import urlsplit

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

IDENTITY_KEY = "armm.identity"
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
_READS = frozenset({"GET", "HEAD", "OPTIONS"})
_AUDITED_STATUSES = frozenset({401, 403, 413})
_REFUSAL_EVENTS = frozenset({409, 422})  # a refused command is an event too (telemetry shows it)


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1")
    return None


def _hostname(host: str) -> str:
    if host.startswith("["):  # [::1]:8000
        return host[1:].split("]", 1)[0].lower()
    return host.rsplit(":", 1)[0].lower() if host.count(":") == 1 else host.lower()


class Guard:
    def __init__(self, app: ASGIApp, *, allowed_hosts: list[str], cors_origins: list[str],
                 max_body_bytes: int) -> None:
        self.app = app
        self.any_host = "*" in allowed_hosts
        self.hosts = {h.lower() for h in allowed_hosts if not h.startswith("*")}
        self.host_suffixes = tuple(h[1:].lower() for h in allowed_hosts if h.startswith("*."))
        self.origins = set(cors_origins)
        self.max_body_bytes = max_body_bytes

    def host_allowed(self, host: str | None) -> bool:
        if self.any_host:
            return True
        if not host:
            return False
        name = _hostname(host)
        return name in self.hosts or (bool(self.host_suffixes) and name.endswith(self.host_suffixes))

    def origin_allowed(self, origin: str | None, host: str | None) -> bool:
        if origin is None or origin in self.origins:
            return True
        parts = urlsplit(origin)
        return bool(host) and parts.netloc.lower() == (host or "").lower()  # the page the daemon served

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        host = _header(scope, b"host")
        if kind == "websocket":
            if not self.host_allowed(host) or not self.origin_allowed(_header(scope, b"origin"), host):
                await send({"type": "websocket.close", "code": 1008,
                            "reason": "host or origin not allowed (access.allowed_hosts, access.cors_origins)"})
                return
            await self.app(scope, receive, send)
            return
        if not self.host_allowed(host):
            shown = (host or "")[:64]
            await _json(send, 400, {"detail": f"host {shown!r} is not served here: add it to access.allowed_hosts",
                                    "field": "Host"})
            return
        if not scope["path"].startswith("/api/"):
            await self.app(scope, receive, send)
            return
        await self._api(scope, receive, send)

    async def _api(self, scope: Scope, receive: Receive, send: Send) -> None:
        access = getattr(scope["app"].state, "access", None) if "app" in scope else None
        method = scope["method"]
        cap = self.max_body_bytes
        declared = _header(scope, b"content-length")
        body = b""
        too_big = declared is not None and declared.isdigit() and int(declared) > cap
        while not too_big:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body += message.get("body", b"")
            too_big = len(body) > cap
            if not message.get("more_body", False):
                break
        if too_big:
            detail = {"detail": f"request body: larger than the cap of {cap} bytes", "field": "body", "limit": cap}
            await self._answer(access, scope, b"", 413, [], json.dumps(detail).encode(), send)
            return

        delivered = False

        async def replay() -> Message:
            nonlocal delivered
            if not delivered:
                delivered = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        held: dict[str, Any] = {}
        chunks: list[bytes] = []

        async def capture(message: Message) -> None:
            if message["type"] == "http.response.start":
                status = message["status"]
                if (method in _READS and status not in _AUDITED_STATUSES) or access is None:
                    held["passing"] = True
                    await send(message)
                    return
                held["start"] = message
                return
            if held.get("passing"):
                await send(message)
                return
            if message["type"] == "http.response.body":
                chunks.append(message.get("body", b""))
                if not message.get("more_body", False):
                    start = held["start"]
                    await self._answer(access, scope, body, start["status"], list(start.get("headers", [])),
                                       b"".join(chunks), send)
                return
            await send(message)

        await self.app(scope, replay, capture)

    async def _answer(self, access: Any, scope: Scope, body: bytes, status: int, headers: list,
                      payload: bytes, send: Send) -> None:
        """Record the request and its outcome, then send the answer (a 503 if it was not recorded)."""
        if access is not None:
            identity = scope.get(IDENTITY_KEY)
            detail = None
            if status >= 300:
                try:
                    detail = str(json.loads(payload).get("detail"))
                except (ValueError, AttributeError):
                    detail = payload[:500].decode("utf-8", "replace")
            client = scope.get("client")
            try:
                seq = await access.audit.record(
                    kind="command" if status < 400 else ("auth" if status in (401, 403) else "refusal"),
                    actor=None if identity is None else identity.name,
                    role=None if identity is None else str(identity.role),
                    address=None if not client else str(client[0]), method=scope["method"],
                    route=scope["path"][:500], body=body.decode("utf-8", "replace") if body else None,
                    status=status, detail=detail)
            except OSError as error:
                access.unrecorded(scope["method"], scope["path"][:200], status, str(error),
                                  None if identity is None else identity.name)
                carried = "it was carried out" if status < 400 else "it was refused"
                await _json(send, 503, {"detail": f"the audit log could not record this request ({error}); "
                                                  f"{carried}, with status {status}"})
                return
            headers = [*headers, (b"x-armm-audit-seq", str(seq).encode())]
            if status in _REFUSAL_EVENTS:
                access.refused(scope["method"], scope["path"][:200], status, detail,
                               None if identity is None else identity.name)
        headers = [*(h for h in headers if h[0].lower() != b"content-length"),
                   (b"content-length", str(len(payload)).encode())]
        if not any(h[0].lower() == b"content-type" for h in headers):
            headers.append((b"content-type", b"application/json"))
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": payload})


async def _json(send: Send, status: int, body: dict) -> None:
    payload = json.dumps(body).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode())]})
    await send({"type": "http.response.body", "body": payload})
