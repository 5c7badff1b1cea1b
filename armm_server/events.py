"""Events: every state transition, fault and refused or dropped command, in telemetry and the log.

An event is logged once, as one structured JSON line, and kept in a bounded history that the
telemetry frames and new WebSocket clients read by sequence number, so a client that skips frames
still receives every event (unless it falls more than the history behind, which it is told).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

log = logging.getLogger("armm.events")


@dataclass(frozen=True)
class Event:
    seq: int
    stamp_ns: int  # time.monotonic_ns()
    wall_time_s: float  # time.time(), for the audit log
    source: str  # "arm:ur10", "tracking", "system", ...
    kind: str  # "transition", "fault", "estop", "link", "tracking", ...
    message: str
    data: dict[str, Any] = field(default_factory=dict)
    level: str = "info"  # debug, info, warning, error, critical: what the console raises as an alarm

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class EventSink(Protocol):
    """Where a component's events go: the daemon's EventLog, or an arm process's forwarder to it."""

    def emit(self, source: str, kind: str, message: str, level: int = logging.INFO, **data: Any) -> object: ...


class EventLog:
    def __init__(self, history: int = 500) -> None:
        self._events: deque[Event] = deque(maxlen=history)
        self._seq = 0
        self._listeners: list[Callable[[Event], None]] = []
        self.counts: dict[tuple[str, str, str], int] = {}  # events by (source, kind, level) since the start

    @property
    def last_seq(self) -> int:
        return self._seq

    def emit(self, source: str, kind: str, message: str, level: int = logging.INFO, **data: Any) -> Event:
        self._seq += 1
        event = Event(self._seq, time.monotonic_ns(), time.time(), source, kind, message, data,
                      logging.getLevelName(level).lower())
        self._events.append(event)
        key = (source, kind, event.level)
        self.counts[key] = self.counts.get(key, 0) + 1
        log.log(level, message, extra={"event": event.as_dict()})
        for listener in self._listeners:
            try:
                listener(event)
            except Exception:  # a listener's failure must not lose the event for the others
                log.exception("event listener %r failed", listener)
        return event

    def subscribe(self, listener: Callable[[Event], None]) -> None:
        """Call ``listener`` with every event from now on (the audit log), on the emitter's thread."""
        self._listeners.append(listener)

    def since(self, seq: int) -> tuple[list[Event], int]:
        """Events with a sequence number above ``seq``, and how many of those were already evicted."""
        if not self._events or seq >= self._seq:
            return [], 0
        first = self._events[0].seq
        missed = max(0, first - seq - 1)
        return [e for e in self._events if e.seq > seq], missed

    def recent(self, count: int = 50) -> list[Event]:
        return list(self._events)[-count:]
