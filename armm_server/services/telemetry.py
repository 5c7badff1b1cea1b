"""Telemetry: sample every task's latest state at the UI rate, fan it out to WebSocket clients.

One frame is built and serialised per tick, whatever the number of clients; each client's sender
waits for the newest frame and skips the ones it missed (a latest-value slot, drivers/latest.py), so a
stalled client costs the daemon nothing. Events are not skipped: each client is sent every event
since the last one it received, read from the bounded event history by sequence number.

What a frame holds is not this module's to know: ``sample()`` (given by the composition root,
which knows the System and the services) returns the frame's body (estop, arms, world, catheter),
and this module stamps, serialises, paces and fans it out.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from drivers.latest import Latest

if TYPE_CHECKING:
    from ..events import EventLog
    from ..health import Health

SCHEMA = 1
log = logging.getLogger("armm.telemetry")


class Telemetry:
    """``sample()``: the latest state of everything, as the frame's body; ``layout``: what a new
    client gets once on connect beside it (the workspace); the event log and the health it beats."""

    def __init__(self, rate_hz: float, sample: Callable[[], dict], layout: dict, events: EventLog,
                 health: Health) -> None:
        self.rate_hz = rate_hz
        self.sample = sample
        self.layout = layout
        self.events = events
        self.health = health
        # Frames are stored serialised, without their closing brace, so that each client can
        # append its own events without re-serialising the frame.
        self.frames: Latest[str] = Latest()
        self.clients = 0
        self.frames_built = 0
        self._frame_listeners: list[Callable[[dict], None]] = []
        health.register("telemetry", max_silence_s=max(0.5, 5.0 / rate_hz))

    def add_frame_listener(self, listener: Callable[[dict], None]) -> None:
        """``listener(frame)`` with each frame built (a recording's scene), before it is sent; the
        frame is not changed afterwards. On the event loop: it must not block."""
        self._frame_listeners.append(listener)

    def frame(self, kind: str = "telemetry") -> dict:
        return {"type": kind, "schema": SCHEMA, "stamp_ns": time.monotonic_ns(), **self.sample()}

    def snapshot(self) -> dict:
        """The full picture a new client gets on connect: a frame plus the static layout."""
        out = self.frame("snapshot")
        out.update(self.layout)
        out["telemetry_rate_hz"] = self.rate_hz
        out["events"] = [e.as_dict() for e in self.events.recent()]
        return out

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.rate_hz
        deadline = loop.time()
        while True:
            frame = self.frame()
            for listener in self._frame_listeners:
                try:
                    listener(frame)
                except Exception:
                    log.exception("telemetry frame listener %r failed", listener)
            text = json.dumps(frame, separators=(",", ":"))
            self.frames.publish(text[:-1])
            self.frames_built += 1
            self.health.beat("telemetry")
            deadline += period
            delay = deadline - loop.time()
            if delay < -period:
                deadline = loop.time()
            await asyncio.sleep(max(delay, 0.0))

    @staticmethod
    def with_events(frame_prefix: str, events: list[dict], missed: int) -> str:
        tail = json.dumps(events, separators=(",", ":"))
        return f'{frame_prefix},"events":{tail},"events_missed":{missed}}}'
