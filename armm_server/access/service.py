"""The access service: the token store, the audit log, the control lease, the slowing of failed
authentications and the WebSocket counts, built from one configuration and held by the daemon.

Authentication runs the KDF (argon2id) only for a token not seen before, in one thread of its
own: a flood of wrong tokens queues there, not on the event loop, and each failure from an
address that failed recently is answered later and later (the delay doubles from the fourth
failure in a minute, to ``failed_auth_max_delay_s``).
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from ..config import ArmmConfig
from ..events import Event, EventLog
from .audit import AuditLog
from .lease import ControlLease
from .tokens import Identity, TokenStore

_FAILURE_WINDOW_S = 60.0
_FREE_FAILURES = 3
_MAX_ADDRESSES = 10_000
_KEPT_FAILURES = 64


class FailedAuthentications:
    """Recent failures per client address, and how long to hold the next failure's answer."""

    def __init__(self, base_delay_s: float, max_delay_s: float) -> None:
        self.base_delay_s = base_delay_s
        self.max_delay_s = max_delay_s
        self._recent: collections.OrderedDict[str, list[float]] = collections.OrderedDict()

    def failed(self, address: str, now: float | None = None) -> float:
        """Count a failure; the delay its answer is held for."""
        now = time.monotonic() if now is None else now
        times = [t for t in self._recent.pop(address, []) if now - t < _FAILURE_WINDOW_S]
        times = [*times[-_KEPT_FAILURES + 1:], now]  # enough to reach the longest delay; a flood keeps no more
        self._recent[address] = times
        while len(self._recent) > _MAX_ADDRESSES:
            self._recent.popitem(last=False)
        excess = len(times) - _FREE_FAILURES
        # the exponent is bounded: 2.0 ** 1024 overflowed (a fuzzer's 1024th failure in a minute was a 500)
        return 0.0 if excess <= 0 else min(self.max_delay_s, self.base_delay_s * 2.0 ** min(excess - 1, 60))


class SocketCounts:
    """Open telemetry sockets, per token and in total, against their caps."""

    def __init__(self, per_token: int, total: int) -> None:
        self.per_token = per_token
        self.total = total
        self._by_name: collections.Counter[str] = collections.Counter()

    def open(self, name: str) -> str | None:
        """Count one more socket for ``name``; or why not (a cap reached)."""
        if sum(self._by_name.values()) >= self.total:
            return f"the daemon serves at most {self.total} telemetry sockets"
        if self._by_name[name] >= self.per_token:
            return f"token {name} has {self.per_token} telemetry sockets open, its cap"
        self._by_name[name] += 1
        return None

    def close(self, name: str) -> None:
        self._by_name[name] -= 1
        if self._by_name[name] <= 0:
            del self._by_name[name]

    @property
    def open_count(self) -> int:
        return sum(self._by_name.values())


class Access:
    def __init__(self, config: ArmmConfig, events: EventLog, on_absent: Callable[[str], None]) -> None:
        access = config.access
        self.config = access
        self.events = events
        self.state_dir = Path(access.state_dir).expanduser()
        self.tokens = TokenStore(self.state_dir / "tokens.json")
        audit = config.audit
        self.audit = AuditLog(self.state_dir / "audit.db", retention_days=audit.retention_days,
                              max_bytes=None if audit.max_mb is None else int(audit.max_mb * 1e6),
                              body_max_bytes=audit.body_max_bytes, lock_timeout_s=audit.lock_timeout_s)
        self.lease = ControlLease(config.operator.presence_timeout_s, events, on_absent)
        self.failures = FailedAuthentications(access.failed_auth_delay_s, access.failed_auth_max_delay_s)
        self.sockets = SocketCounts(access.websocket_clients_per_token, access.websocket_clients_total)
        self._kdf = ThreadPoolExecutor(1, thread_name_prefix="armm:kdf")
        events.subscribe(self._event_row)

    def start(self) -> None:
        self.audit.start()

    def close(self) -> None:
        self._kdf.shutdown(wait=True, cancel_futures=True)
        self.audit.close()

    async def authenticate(self, token: str | None, address: str) -> Identity | None:
        """The identity behind ``token``; None (after the failure's delay) for a missing or bad one."""
        identity = None
        if token:
            known = self.tokens.cached(token)
            if known is False:
                identity = await asyncio.get_running_loop().run_in_executor(self._kdf, self.tokens.verify, token)
            elif known:
                identity = known  # type: ignore[assignment]
        if identity is None:
            delay = self.failures.failed(address)
            if delay:
                await asyncio.sleep(delay)
        return identity

    def refused(self, method: str, route: str, status: int, detail: str | None, actor: str | None) -> None:
        """A refused command as an event (telemetry, the event history, the log); its audit row is
        the command's own, so the event is not written twice."""
        self.events.emit("api", "refusal", f"{method} {route} refused ({status}): {detail}", logging.WARNING,
                         method=method, route=route, status=status, actor=actor)

    def unrecorded(self, method: str, route: str, status: int, error: str, actor: str | None) -> None:
        """A request answered without its audit row (the log could not be written): an event, so
        telemetry and the daemon's log say so, and its own row lands once the log takes writes again."""
        self.events.emit("audit", "write failed", f"{method} {route} answered {status} but not recorded in the "
                         f"audit log: {error}", logging.ERROR, method=method, route=route, status=status, actor=actor)

    def _event_row(self, event: Event) -> None:
        if event.source == "api" and event.kind == "refusal":
            return  # the command's row says it, with the body
        self.audit.note(time_s=event.wall_time_s, kind="event", actor=event.source, route=event.kind,
                        detail=event.message, body=_json(event.data) if event.data else None)


def _json(data: Any) -> str:
    return json.dumps(data, separators=(",", ":"), default=str, ensure_ascii=False)
