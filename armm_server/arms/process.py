"""One arm's control loop in a process of its own: its driver, kinematics, obstacle-aware step and
state machine, clocked by the robot's state stream (one state → one step → one command).

Why a process: in one interpreter both arms' planners, the tracker, the camera model, telemetry,
REST and a 40 ms deflection plan share one GIL, and 23 % of the 500 Hz states got no fresh command
(bench/control_loop.py). Here the loop owns an interpreter, runs at SCHED_FIFO where allowed
(arms/realtime.py) and reads what it needs of the rest of the room from shared memory
(arms/shm.py): the world the daemon publishes per tracker frame, the other arm's parts its process
publishes per cycle. Nothing is pickled per cycle.

What crosses the pipe to the daemon, both ways, is rare: commands (target, standby, resume,
estop, hold, …) and their replies, events, and a status at the telemetry rate. The sends go
through a thread of normal priority (:class:`Outbox`), so a daemon that stops reading can never
block the loop. The loop ends:

- when the daemon asks (``stop``): the arm decelerates, the driver closes, the process exits 0;
- when the daemon is gone (the pipe reads EOF: it was killed): the stop goes to the robot at once
  (within one event-loop turn, ≪ 50 ms), the driver closes, the process exits 3;
- on SIGTERM, like ``stop``. SIGINT is ignored: a Ctrl-C reaches the whole process group, and the
  daemon, which owns the shutdown, stops its arms in order.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import gc
import logging
import os
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from drivers.base import DriverContext
from drivers.registry import driver_class
from drivers.threads import normal_priority
from planner.cycle import NO_ROWS

from ..arm import Arm, CommandRefused, Surroundings, arm_spec, build_collision_model
from ..config import ArmmConfig
from .cycles import CycleRing
from .latency import latency_summary_ms
from .others import OtherArmParts
from .realtime import RealtimeStatus, apply
from .shm import ArmGeometryReader, ArmGeometryWriter, WorldReader

log = logging.getLogger("armm.arm_process")

PARENT_GONE_EXIT = 3
CRASHED_EXIT = 4
# Calls the daemon may make on the arm (the state machine's commands and the views it reads).
CALLS = frozenset({"set_target", "standby", "resume", "reset_estop", "acquire", "release", "check_target_allowed",
                   "diagnostics", "reset_diagnostics"})


@dataclass(frozen=True)
class ArmProcessSpec:
    """What the daemon hands a new arm process (picklable; sent once, at spawn)."""

    name: str
    config_json: str  # the daemon's whole ArmmConfig, validated there
    world_block: str
    own_block: str
    others: dict[str, str]  # other arm → the name of its geometry block
    status_rate_hz: float = 30.0
    realtime: dict[str, Any] = field(default_factory=dict)  # enabled, priority, cpus, lock_memory
    log_level: str = "INFO"
    cycle_ring: str | None = None  # the daemon's ring for this arm's cycles (arms/cycles.py)


class Outbox:
    """Everything sent to the daemon, from one thread of normal priority. Replies and events are
    queued in order (bounded; an overflow is counted and reported); the status is coalesced, only
    the newest is sent."""

    LIMIT = 10_000

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self._lock = threading.Condition()
        self._queue: collections.deque = collections.deque()
        self._status: tuple | None = None
        self._closed = False
        self.overflowed = 0
        self.broken = False
        self._thread = threading.Thread(target=self._run, name="arm:outbox", daemon=True)
        self._thread.start()

    def send(self, message: tuple, carries_status: bool = False) -> None:
        """Queue ``message``; one that ``carries_status`` (a reply with the status after the
        command) supersedes a status still waiting in the slot: that one is older, and sent after
        the reply it would undo it at the daemon (a target accepted, then shown as none)."""
        with self._lock:
            if len(self._queue) >= self.LIMIT:
                self.overflowed += 1
                return
            self._queue.append(message)
            if carries_status:
                self._status = None
            self._lock.notify()

    def status(self, message: tuple) -> None:
        with self._lock:
            self._status = message
            self._lock.notify()

    def close(self, timeout_s: float = 1.0) -> None:
        with self._lock:
            self._closed = True
            self._lock.notify()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        normal_priority()
        while True:
            with self._lock:
                while not self._queue and self._status is None and not self._closed:
                    self._lock.wait()
                if self._queue:
                    message = self._queue.popleft()
                elif self._status is not None:
                    message, self._status = self._status, None
                else:
                    return
            try:
                self.conn.send(message)
            except (OSError, ValueError):
                self.broken = True
                return


class ForwardedEvents:
    """Stands in for the daemon's EventLog in the arm process: each event goes to the daemon, which
    numbers it, keeps it in the history and logs it (one JSON line), like its own."""

    def __init__(self, outbox: Outbox) -> None:
        self.outbox = outbox

    def emit(self, source: str, kind: str, message: str, level: int = logging.INFO, **data: Any) -> None:
        self.outbox.send(("event", source, kind, message, level, data))


class LocalHealth:
    """The arm's liveness is judged by the daemon from the status stream; nothing to keep here."""

    def register(self, *args: Any, **kwargs: Any) -> None: ...

    def beat(self, name: str) -> None: ...


class ArmProcess:
    def __init__(self, spec: ArmProcessSpec, conn: Connection) -> None:
        self.spec = spec
        self.conn = conn
        self.outbox = Outbox(conn)
        config = ArmmConfig.model_validate_json(spec.config_json)
        self.config = config
        arm_config = config.arms[spec.name]
        driver = driver_class("arm", arm_config.driver.kind)(arm_spec(config, spec.name), arm_config.driver,
                                                               DriverContext())
        tracker_rate = getattr(config.tracking.driver, "rate_hz", 120.0)
        self.arm = Arm(spec.name, arm_config, config.planner, driver, ForwardedEvents(self.outbox),  # type: ignore[arg-type]
                       LocalHealth(), config.hand, tracker_rate)  # type: ignore[arg-type]
        self.world = WorldReader(spec.world_block, arm=spec.name)
        self.geometry = ArmGeometryWriter(len(self.arm.collision.parts), spec.own_block, create=False)
        self.cycles = None if spec.cycle_ring is None else CycleRing(spec.cycle_ring, create=False)
        self.others: list[tuple[ArmGeometryReader, OtherArmParts]] = []
        for other, block in spec.others.items():
            parts = OtherArmParts(other, build_collision_model(config.arms[other]))
            self.others.append((ArmGeometryReader(block, len(parts.names)), parts))
        self._around = Surroundings()
        self.arm.obstacle_source = self._obstacles
        self.arm.on_stepped = self._after_step
        self.arm.on_transition = self._send_status
        self._status_period_ns = int(1e9 / spec.status_rate_hz)
        self._last_status_ns = 0
        self._stop: asyncio.Future | None = None
        self._estop_latencies = np.zeros(1024, dtype=np.int64)
        self._estops = 0
        self.realtime = RealtimeStatus(requested=bool(spec.realtime.get("enabled")))
        self.crashed: str | None = None
        self._cycles = 0
        self._started_ns = time.monotonic_ns()

    # ---- the step's inputs and outputs ---------------------------------------------------------

    def _obstacles(self, arm: Arm) -> Surroundings:
        """The arm's surroundings this cycle: one object, refreshed from the shared blocks."""
        around = self._around
        around.obstacles, around.names, around.world_stamp_ns = self.world.read()
        for reader, parts in self.others:  # (one other arm)
            if not parts.read_by(around, reader):
                around.others, around.other_names, around.other = NO_ROWS, (), None
                around.other_stamp_ns, around.other_honours_rows = 0, False
        return around

    def _after_step(self, sample: Any) -> None:
        arm = self.arm
        self.geometry.write(arm.out.parts, arm.part_velocities, arm.honours_rows, sample.arrival_ns)
        if self.cycles is not None:
            self.cycles.append_cycle(self.arm, sample)
        now = time.monotonic_ns()
        if now - self._last_status_ns >= self._status_period_ns:
            self._send_status()
        self._cycles += 1
        if self._cycles % 64 == 0:  # the young generation only, right after a command went out
            gc.collect(0)

    def status(self) -> dict:
        arm = self.arm
        sample = arm.sample
        return {
            "telemetry": arm.telemetry(),
            "sample": None if sample is None else (sample.q.tolist(), sample.qd.tolist(), sample.arrival_ns),
            "hand_distance_m": arm.hand_distance,
            "separation_m": arm.separation.total_m,
            "separation": arm.separation.as_dict(),
            "stop_acceleration": arm.stop_acceleration,
            "realtime": self.realtime.as_dict(),
            "pid": os.getpid(),
        }

    def _send_status(self) -> None:
        self._last_status_ns = time.monotonic_ns()
        self.outbox.status(("status", self.status()))

    # ---- commands ------------------------------------------------------------------------------

    def _on_readable(self) -> None:
        try:
            while self.conn.poll():
                self._handle(self.conn.recv())
        except (EOFError, OSError):
            self._parent_gone()

    def _handle(self, message: tuple) -> None:
        kind = message[0]
        arm = self.arm
        if kind == "estop":
            _, reason, requested_ns = message
            arm.estop(reason)
            self._estop_latencies[self._estops % self._estop_latencies.size] = time.monotonic_ns() - requested_ns
            self._estops += 1
            self._send_status()
        elif kind == "fault":
            arm.fault(message[1])
            self._send_status()
        elif kind == "stop":
            _, request_id, reason = message
            self._stop_requested(request_id, reason)
        elif kind == "call":
            _, request_id, method, args = message
            self._call(request_id, method, args)

    def _call(self, request_id: int, method: str, args: tuple) -> None:
        arm = self.arm
        try:
            if method not in CALLS:
                raise ValueError(f"unknown call {method!r}")
            if method == "set_target":
                p_g, R_g, max_speed, requester = args
                result: Any = arm.set_target(np.asarray(p_g), np.asarray(R_g), max_speed, requester)
            elif method == "diagnostics":
                result = self.diagnostics()
            elif method == "reset_diagnostics":
                arm.stats.reset()
                arm.driver.link.skipped = 0
                arm.min_clearance_m = float("inf")
                self._estops = 0
                result = True
            else:
                result = getattr(arm, method)(*args)
        except CommandRefused as refused:
            self.outbox.send(("reply", request_id, False, None, ("refused", str(refused), refused.state,
                                                                 refused.holder), self.status()),
                             carries_status=True)
            return
        except Exception as exc:  # a bad call must not end the loop
            log.exception("call %s failed", method)
            self.outbox.send(("reply", request_id, False, None, ("error", f"{type(exc).__name__}: {exc}", None, None),
                              self.status()), carries_status=True)
            return
        self.outbox.send(("reply", request_id, True, result, None, self.status()), carries_status=True)

    def diagnostics(self) -> dict:
        arm = self.arm
        n = min(self._estops, self._estop_latencies.size)
        return {"stats": arm.stats.summary(), "frame_to_command_ms": arm.latency_summary(),
                "skipped_samples": arm.driver.link.skipped, "qp_failures": arm.qp_failures,
                "link": arm.driver.link.as_dict(),
                "estop_to_stop_ms": latency_summary_ms(self._estop_latencies[:n]),
                "realtime": self.realtime.as_dict(), "pid": os.getpid(),
                "shared_memory": {"world_torn_retries": self.world.torn_retries,
                                  "world_stale_reads": self.world.stale_reads,
                                  "outbox_overflowed": self.outbox.overflowed}}

    def _stop_requested(self, request_id: int | None, reason: str) -> None:
        arm = self.arm
        if arm.state in ("moving", "reached"):
            arm.standby(reason)
        else:
            arm.driver.stop(arm.stop_acceleration)
        if self._stop is not None and not self._stop.done():
            self._stop.set_result(request_id)

    def _parent_gone(self) -> None:
        """The daemon died: stop the robot now, then end."""
        arm = self.arm
        with contextlib.suppress(Exception):
            arm.driver.stop(arm.stop_acceleration)
        log.warning("arm %s: the daemon is gone; robot stopped, control process exiting", arm.name)
        with contextlib.suppress(Exception):
            asyncio.get_running_loop().remove_reader(self.conn.fileno())
        if self._stop is not None and not self._stop.done():
            self._stop.set_result("parent-gone")

    # ---- the loop ------------------------------------------------------------------------------

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        self._stop = loop.create_future()
        arm = self.arm
        # Scheduling, locked memory and the frozen heap before the robot's program starts: its
        # watchdog runs from then on, and a full collection (≈ 0.15 s on a busy 2-core host) after
        # it would leave the program without a command for longer than the watchdog allows.
        rt = self.spec.realtime
        self.realtime = apply(bool(rt.get("enabled")), int(rt.get("priority", 80)), rt.get("cpus"),
                              bool(rt.get("lock_memory", True)), int(rt.get("nice", 0)))
        gc.disable()  # frozen here; the young generation is collected between cycles
        try:
            await arm.driver.connect()
        except Exception as exc:
            self.outbox.send(("failed", f"{type(exc).__name__}: {exc}"))
            self.outbox.close()
            return 2
        loop.add_reader(self.conn.fileno(), self._on_readable)
        loop.add_signal_handler(signal.SIGTERM, self._stop_requested, None, "arm process terminated")
        self.outbox.send(("ready", self.status()))
        control = loop.create_task(self._control(), name=f"arm:{arm.name}:control")
        try:
            outcome = await self._stop
            if outcome not in ("parent-gone", "crashed"):
                await self._until_still(2.0)
        finally:
            control.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await control
            with contextlib.suppress(Exception):
                loop.remove_reader(self.conn.fileno())
            try:
                await arm.driver.close()
            except Exception:
                log.exception("closing the %s driver failed", arm.name)
            self.geometry.close()
            self.world.close()
            if self.cycles is not None:
                self.cycles.close()
            for reader, _ in self.others:
                reader.close()
        if outcome == "parent-gone":
            return PARENT_GONE_EXIT
        self.outbox.send(("stopped", outcome, self.status()))
        self.outbox.close()
        return CRASHED_EXIT if outcome == "crashed" else 0

    async def _until_still(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            sample = self.arm.sample
            if sample is None or float(np.max(np.abs(sample.qd))) <= 1e-4:
                return
            await asyncio.sleep(0.01)
        log.warning("%s still moving %.1f s after the shutdown stop", self.arm.name, timeout_s)

    async def _control(self) -> None:
        """Arm.run without the daemon's heartbeat (the status stream is the heartbeat). A loop that
        raises is not trusted again: the arm faults (its stop goes out), the daemon is told why,
        and the process ends (exit 4) — a restart is the daemon's to ask for."""
        try:
            await self._cycles_forever()
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            reason = f"control loop crashed: {type(exc).__name__}: {exc}"
            log.exception("arm %s: %s", self.arm.name, reason)
            with contextlib.suppress(Exception):
                self.arm.fault(reason)
            self._send_status()
            self.crashed = reason
            if self._stop is not None and not self._stop.done():
                self._stop.set_result("crashed")

    async def _cycles_forever(self) -> None:
        arm = self.arm
        driver = arm.driver
        if hasattr(driver, "set_sample_handler"):
            return await self._cycles_pushed(driver)
        while True:
            try:
                async with asyncio.timeout(arm.silence_s):
                    sample = await driver.next_sample()
            except TimeoutError:
                if not driver.sample_waiting():
                    arm._on_silence()
                    self._send_status()
                continue
            arm.on_sample(sample)


    async def _cycles_pushed(self, driver: Any) -> None:
        """The loop of a driver that hands each state over from its socket's callback: the step
        runs there, and this task only watches for silence (a stream silent for ``silence_s``)
        and for a step that raised (re-raised here, so the loop fails as the awaiting one does)."""
        arm = self.arm
        failed: asyncio.Future[None] = asyncio.get_running_loop().create_future()

        def step(sample: Any) -> None:
            if failed.done():
                return
            try:
                arm.on_sample(sample)
            except Exception as exc:  # the driver's callback must not raise: the loop fails below
                failed.set_exception(exc)

        driver.set_sample_handler(step)
        try:
            check_s = arm.silence_s / 4
            while True:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(asyncio.shield(failed), check_s)
                last = driver.last_sample
                since_ns = time.monotonic_ns() - (last.arrival_ns if last is not None else self._started_ns)
                if since_ns > arm.silence_s * 1e9:
                    arm._on_silence()
                    self._send_status()
        finally:
            driver.set_sample_handler(None)


def main(spec: ArmProcessSpec, conn: Connection) -> None:
    """The arm process's entry point (multiprocessing target)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from ..logs import configure_logging

    configure_logging(spec.log_level)
    code = 1
    try:
        run = asyncio.run
        with contextlib.suppress(ImportError):  # uvloop (uvicorn's): a turn of the loop costs a fraction of asyncio's
            import uvloop

            run = uvloop.run
        code = run(ArmProcess(spec, conn).run())
    except BaseException:
        traceback.print_exc()
        with contextlib.suppress(Exception):
            conn.send(("failed", traceback.format_exc(limit=5)))
    sys.exit(code)



