"""Liveness of the daemon's tasks: heartbeats, faults, and the verdict behind /health.

A task beats once per cycle; it is healthy while it is ``ok`` and its last beat is younger than
its allowed silence. A crashed task is ``fault`` for good: the daemon must be restarted, and
/health keeps failing until then rather than answering "healthy" over a dead loop.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import StrEnum


class ComponentStatus(StrEnum):
    STARTING = "starting"
    OK = "ok"
    FAULT = "fault"
    STOPPED = "stopped"


@dataclass
class Component:
    name: str
    max_silence_s: float
    status: ComponentStatus = ComponentStatus.STARTING
    last_beat_ns: int = 0
    error: str | None = None
    beats: int = 0


class Health:
    def __init__(self, default_silence_s: float = 0.5, startup_grace_s: float = 5.0) -> None:
        self.components: dict[str, Component] = {}
        self.default_silence_s = default_silence_s
        self.startup_grace_s = startup_grace_s
        self._started_ns = time.monotonic_ns()

    def register(self, name: str, max_silence_s: float | None = None) -> Component:
        component = Component(name, self.default_silence_s if max_silence_s is None else max_silence_s)
        self.components[name] = component
        return component

    def beat(self, name: str) -> None:
        component = self.components[name]
        component.last_beat_ns = time.monotonic_ns()
        component.beats += 1
        if component.status == ComponentStatus.STARTING:
            component.status = ComponentStatus.OK

    def fault(self, name: str, error: str) -> None:
        component = self.components[name]
        component.status = ComponentStatus.FAULT
        component.error = error

    def restore(self, name: str) -> None:
        """A component brought back by an explicit request (a restarted arm process): it starts
        again, healthy once it beats. Only such a restart clears a fault."""
        component = self.components[name]
        component.status = ComponentStatus.STARTING
        component.error = None
        component.last_beat_ns = 0

    def stopped(self, name: str) -> None:
        component = self.components[name]
        if component.status != ComponentStatus.FAULT:
            component.status = ComponentStatus.STOPPED

    def report(self) -> tuple[bool, dict[str, dict]]:
        now = time.monotonic_ns()
        in_grace = (now - self._started_ns) / 1e9 < self.startup_grace_s
        healthy = True
        out: dict[str, dict] = {}
        for c in self.components.values():
            silence = (now - c.last_beat_ns) / 1e9 if c.last_beat_ns else None
            ok = c.status == ComponentStatus.OK and silence is not None and silence <= c.max_silence_s
            if c.status == ComponentStatus.STARTING and in_grace:
                ok = True
            healthy = healthy and ok
            out[c.name] = {"status": str(c.status), "healthy": ok, "error": c.error,
                           "silence_s": None if silence is None else round(silence, 4), "beats": c.beats}
        return healthy, out
