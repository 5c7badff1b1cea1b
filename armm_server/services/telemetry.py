"""Telemetry: sample every task's latest state at the UI rate, fan it out to WebSocket clients.

One frame is built and serialised per tick, whatever the number of clients; each client's sender
waits for the newest frame and skips the ones it missed (a latest-value slot, DESIGN.md), so a
stalled client costs the daemon nothing. Events are not skipped: each client is sent every event
since the last one it received, read from the bounded event history by sequence number.
"""

from __future__ import annotations

import asyncio
import json
import time
from typing import TYPE_CHECKING

from drivers.latest import Latest

if TYPE_CHECKING:
    from .system import System

SCHEMA = 1


class Telemetry:
    def __init__(self, system: System, rate_hz: float) -> None:
        self.system = system
        self.rate_hz = rate_hz
        # Frames are stored serialised, without their closing brace, so that each client can
        # append its own events without re-serialising the frame.
        self.frames: Latest[str] = Latest()
        self.clients = 0
        self.frames_built = 0
        system.health.register("telemetry", max_silence_s=max(0.5, 5.0 / rate_hz))

    def frame(self, kind: str = "telemetry") -> dict:
        s = self.system
        return {
            "type": kind,
            "schema": SCHEMA,
            "stamp_ns": time.monotonic_ns(),
            "estop": s.estop_latched,
            "arms": [arm.telemetry() for arm in s.arms.values()],
            "world": s.world_dict(),
            "catheter": s.catheter_dict(),
        }

    def snapshot(self) -> dict:
        """The full picture a new client gets on connect: a frame plus the static layout."""
        s = self.system
        out = self.frame("snapshot")
        ws = s.config.workspace
        out["workspace"] = {"center_mm": list(ws.center_mm), "radius_mm": ws.radius_mm,
                            "floor_z_mm": ws.floor_z_mm}
        out["telemetry_rate_hz"] = self.rate_hz
        out["events"] = [e.as_dict() for e in s.events.recent()]
        return out

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.rate_hz
        deadline = loop.time()
        while True:
            text = json.dumps(self.frame(), separators=(",", ":"))
            self.frames.publish(text[:-1])
            self.frames_built += 1
            self.system.health.beat("telemetry")
            deadline += period
            delay = deadline - loop.time()
            if delay < -period:
                deadline = loop.time()
            await asyncio.sleep(max(delay, 0.0))

    @staticmethod
    def with_events(frame_prefix: str, events: list[dict], missed: int) -> str:
        tail = json.dumps(events, separators=(",", ":"))
        return f'{frame_prefix},"events":{tail},"events_missed":{missed}}}'
