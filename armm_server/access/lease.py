"""The control lease: one operator in control of the motion and the catheter at a time.

An operator takes it with ``POST /api/v1/control`` and hands it back with ``DELETE``; a second
operator is refused (409 naming the holder); an engineer may take it over, which is an event (and
so an audit row). With ``operator.presence_timeout_s`` set, the holder renews it by posting
again; when that lapses (a browser closed, a network cut) the lease ends, and the composition
root's ``on_absent`` puts the moving arms in standby with reason ``operator absent`` and ramps
the coil to 0.

The lease is a name (the token's), not a connection: a script holds it the way the console does.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from ..events import EventLog
from .roles import Role
from .tokens import Identity

OPERATOR_ABSENT = "operator absent"


class LeaseRefused(Exception):
    """The control lease is held by another (or by nobody): a 409 naming the holder."""

    def __init__(self, message: str, holder: str | None) -> None:
        super().__init__(message)
        self.holder = holder
        self.state = "held" if holder else "free"


@dataclass
class _Held:
    identity: Identity
    since_s: float  # wall clock, for people
    renewed: float  # monotonic


class ControlLease:
    def __init__(self, presence_timeout_s: float | None, events: EventLog,
                 on_absent: Callable[[str], None]) -> None:
        self.presence_timeout_s = presence_timeout_s
        self._events = events
        self._on_absent = on_absent
        self._held: _Held | None = None

    @property
    def holder(self) -> Identity | None:
        return None if self._held is None else self._held.identity

    def status(self) -> dict:
        held = self._held
        out: dict = {"holder": None, "role": None, "since_s": None,
                     "presence_timeout_s": self.presence_timeout_s, "expires_in_s": None}
        if held is not None:
            out.update(holder=held.identity.name, role=str(held.identity.role), since_s=held.since_s)
            if self.presence_timeout_s is not None:
                out["expires_in_s"] = round(max(0.0, held.renewed + self.presence_timeout_s - time.monotonic()), 3)
        return out

    def take(self, identity: Identity) -> dict:
        """Take the lease, or renew it (the holder's presence). Another operator is refused; an
        engineer takes it over."""
        held = self._held
        if held is not None and held.identity.name == identity.name:
            held.renewed = time.monotonic()
            return self.status()
        if held is not None and identity.role < Role.engineer:
            raise LeaseRefused(f"control is held by {held.identity.name} ({held.identity.role}); "
                               "it must hand it back (DELETE /api/v1/control) or an engineer take it over",
                               holder=held.identity.name)
        self._held = _Held(identity, round(time.time(), 3), time.monotonic())
        if held is None:
            self._events.emit("access", "lease", f"{identity.name} ({identity.role}) took control",
                              holder=identity.name, role=str(identity.role))
        else:
            self._events.emit("access", "lease", f"{identity.name} ({identity.role}) took control over from "
                                                 f"{held.identity.name}", logging.WARNING,
                              holder=identity.name, role=str(identity.role), previous=held.identity.name)
        return self.status()

    def release(self, identity: Identity) -> dict:
        """Hand the lease back; an engineer may release another's."""
        held = self._held
        if held is None:
            raise LeaseRefused("control is not held", holder=None)
        if held.identity.name != identity.name and identity.role < Role.engineer:
            raise LeaseRefused(f"control is held by {held.identity.name}, not {identity.name}",
                               holder=held.identity.name)
        self._held = None
        self._events.emit("access", "lease", f"{identity.name} released control"
                          + ("" if held.identity.name == identity.name else f" held by {held.identity.name}"),
                          holder=None, previous=held.identity.name, by=identity.name)
        return self.status()

    def check(self, identity: Identity) -> None:
        """Refuse a motion or catheter command from anyone but the holder."""
        held = self._held
        if held is None:
            raise LeaseRefused("no operator is in control: take control first (POST /api/v1/control)", holder=None)
        if held.identity.name != identity.name:
            raise LeaseRefused(f"control is held by {held.identity.name} ({held.identity.role})",
                               holder=held.identity.name)

    def lapsed(self, now: float | None = None) -> bool:
        held = self._held
        if held is None or self.presence_timeout_s is None:
            return False
        return (time.monotonic() if now is None else now) - held.renewed > self.presence_timeout_s

    def expire(self) -> None:
        """End a lease whose presence lapsed, and stop what it was commanding."""
        held = self._held
        if held is None:
            return
        self._held = None
        self._events.emit("access", "lease", f"{held.identity.name} is absent (no presence for "
                                             f"{self.presence_timeout_s:g} s): control released, arms to standby",
                          logging.WARNING, holder=None, previous=held.identity.name, reason=OPERATOR_ABSENT)
        self._on_absent(OPERATOR_ABSENT)

    async def watch(self) -> None:
        """Expire a lapsed lease (a supervised task; it ticks at a tenth of the timeout)."""
        while True:
            period = 0.5 if self.presence_timeout_s is None else min(0.5, self.presence_timeout_s / 10)
            await asyncio.sleep(period)
            if self.lapsed():
                self.expire()
