"""The 120 Hz tracking task: tracker frames in {O} → the WorldModel in {G} (docs/algorithms.md: optical tracking).

For every body: pose in {G} through ``T_O^G``, validity, the time it was last seen, ``lost`` once
unseen for ``lost_after_s`` (default 50 ms, 6 frames), and a velocity from a constant-velocity
least-squares fit over the last few valid frames (stamped with the tracker's own clock), which
the planner's moving-obstacle feed-forward uses. The model is immutable and published whole, so
a reader always sees one consistent frame.

Some bodies are *in use*: a dynamic obstacle or the hand follows one, the catheter's base rides on
one, an automatic registration samples one. Whoever uses a body says so (:meth:`TrackingTask.
add_users`); a body in use that is lost is an error, not a warning, and names what it stops, and
the world's view lists each body's uses (the console's watchdog sounds while one is not updating).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from drivers.base import TrackerDriver, TrackerFrame
from drivers.latest import Latest
from planner.se3 import matrix_to_rotvec

from .events import EventLog
from .health import Health

COMPONENT = "tracking"
log = logging.getLogger("armm.tracking")


@dataclass(frozen=True, slots=True)
class BodyState:
    name: str
    position: np.ndarray  # m, {G}
    rotation: np.ndarray  # 3×3, {G}
    valid: bool  # seen in the latest frame with a valid solution
    lost: bool  # unseen for longer than lost_after_s
    velocity: np.ndarray  # m/s, {G}
    last_seen_ns: int  # monotonic arrival time of the last valid sample
    mean_error: float  # m

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "position_mm": (self.position * 1e3).round(3).tolist(),
            "rotvec_rad": matrix_to_rotvec(self.rotation).round(6).tolist(),
            "valid": self.valid,
            "lost": self.lost,
            "velocity_mm_s": (self.velocity * 1e3).round(2).tolist(),
            "mean_error_mm": round(self.mean_error * 1e3, 4),
        }


@dataclass(frozen=True)
class WorldModel:
    stamp_ns: int  # monotonic arrival of the frame it was built from
    frame_number: int
    device_time_s: float
    bodies: dict[str, BodyState] = field(default_factory=dict)


class ConstantVelocityFilter:
    """Least-squares slope of position over the last ``window`` samples (device time)."""

    def __init__(self, window: int) -> None:
        self._t: deque[float] = deque(maxlen=window)
        self._p: deque[np.ndarray] = deque(maxlen=window)

    def add(self, t: float, p: np.ndarray) -> np.ndarray:
        if self._t and t <= self._t[-1]:
            return self.velocity()
        self._t.append(t)
        self._p.append(p)
        return self.velocity()

    def velocity(self) -> np.ndarray:
        if len(self._t) < 2:
            return np.zeros(3)
        t = np.fromiter(self._t, float)
        t -= t.mean()
        P = np.array(self._p)
        return (t @ (P - P.mean(axis=0))) / float(t @ t)

    def clear(self) -> None:
        self._t.clear()
        self._p.clear()


class TrackingTask:
    def __init__(self, driver: TrackerDriver, T_O_G: np.ndarray, lost_after_s: float, velocity_window: int,
                 events: EventLog, health: Health) -> None:
        self.driver = driver
        self.T_O_G = np.asarray(T_O_G, dtype=float)
        self.lost_after_s = lost_after_s
        self.velocity_window = velocity_window
        self.events = events
        self.health = health
        self.world: Latest[WorldModel] = Latest(WorldModel(time.monotonic_ns(), 0, 0.0))
        self._filters: dict[str, ConstantVelocityFilter] = {}
        self._silent = False
        self._users: list[Callable[[], Iterable[tuple[str, str]]]] = []
        self._frame_listeners: list[Callable[[TrackerFrame, WorldModel], None]] = []
        health.register(COMPONENT)

    def add_frame_listener(self, listener: Callable[[TrackerFrame, WorldModel], None]) -> None:
        """``listener(frame, world)`` after every frame is ingested (a recording), on the event loop:
        it must not block. Its failure is logged, never the tracking's."""
        self._frame_listeners.append(listener)

    def add_users(self, users: Callable[[], Iterable[tuple[str, str]]]) -> None:
        """A source of ``(body, what uses it)`` pairs, asked each time (uses come and go)."""
        self._users.append(users)

    def in_use(self) -> dict[str, list[str]]:
        """Each body in use now, and what uses it."""
        out: dict[str, list[str]] = {}
        for users in self._users:
            for body, what in users():
                out.setdefault(body, []).append(what)
        return out

    @property
    def silent(self) -> bool:
        """No tracker frame for ``lost_after_s``: every body is lost (the driver may not know)."""
        return self._silent

    def set_registration(self, T_O_G: np.ndarray) -> None:
        self.T_O_G = np.asarray(T_O_G, dtype=float)
        for f in self._filters.values():
            f.clear()

    async def run(self) -> None:
        while True:
            try:
                async with asyncio.timeout(self.lost_after_s):
                    frame = await self.driver.next_frame()
            except TimeoutError:
                self.health.beat(COMPONENT)
                if not self.driver.frame_waiting():  # not a loop that was late for a frame that came
                    self._on_silence()
                continue
            self.health.beat(COMPONENT)
            if self._silent:
                self._silent = False
                self.events.emit(COMPONENT, "link", "tracker frames resumed")
            world = self.ingest(frame)
            self.world.publish(world)
            for listener in self._frame_listeners:
                try:
                    listener(frame, world)
                except Exception:
                    log.exception("tracker frame listener %r failed", listener)

    def _on_silence(self) -> None:
        if self.world.value is None or self.world.value.frame_number == 0:
            return  # no frame yet: still connecting, nothing can be lost
        if not self._silent:  # said here, not in the driver's link: that is the driver's to write
            self._silent = True
            self.events.emit(COMPONENT, "link", f"tracker silent for {self.lost_after_s * 1e3:.0f} ms: every body "
                             "is lost", logging.WARNING)
        previous = self.world.value
        if previous is not None:
            self.world.publish(self._age(previous, time.monotonic_ns()))

    def _age(self, world: WorldModel, now_ns: int) -> WorldModel:
        bodies = {}
        for name, body in world.bodies.items():
            lost = (now_ns - body.last_seen_ns) / 1e9 > self.lost_after_s
            if lost and not body.lost:
                self._report_lost(name)
            bodies[name] = BodyState(name, body.position, body.rotation, False, lost,
                                     np.zeros(3) if lost else body.velocity, body.last_seen_ns, body.mean_error)
        return WorldModel(now_ns, world.frame_number, world.device_time_s, bodies)

    def _report_lost(self, name: str) -> None:
        uses = self.in_use().get(name)
        if uses:
            self.events.emit(COMPONENT, "tracking", f"body {name} lost while in use ({', '.join(uses)})",
                             logging.ERROR, body=name, in_use=uses)
        else:
            self.events.emit(COMPONENT, "tracking", f"body {name} lost", logging.WARNING, body=name)

    def ingest(self, frame: TrackerFrame) -> WorldModel:
        """Fold one tracker frame into a new WorldModel (pure apart from the filters and events)."""
        previous = self.world.value
        seen: dict[str, BodyState] = {}
        R_OG, p_OG = self.T_O_G[:3, :3], self.T_O_G[:3, 3]
        for sample in frame.bodies:
            if not sample.valid:
                continue
            position = R_OG @ sample.position + p_OG
            rotation = R_OG @ sample.rotation
            filt = self._filters.setdefault(sample.name, ConstantVelocityFilter(self.velocity_window))
            before = previous.bodies.get(sample.name) if previous else None
            if before is None or before.lost:
                filt.clear()
                if before is not None:
                    self.events.emit(COMPONENT, "tracking", f"body {sample.name} recovered", body=sample.name)
            velocity = filt.add(frame.device_time_s, position)
            seen[sample.name] = BodyState(sample.name, position, rotation, True, False, velocity,
                                          frame.arrival_ns, sample.mean_error)
        bodies = dict(seen)
        if previous is not None:
            aged = self._age(WorldModel(frame.arrival_ns, 0, 0.0,
                                        {n: b for n, b in previous.bodies.items() if n not in seen}),
                             frame.arrival_ns)
            bodies.update(aged.bodies)
        return WorldModel(frame.arrival_ns, frame.frame_number, frame.device_time_s, bodies)
