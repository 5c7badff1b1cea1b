"""One arm's runtime: the loop that feeds its state machine one robot state per cycle, what the
step sees of the rest of the room, what goes out after each command, the commands it carries out,
its diagnostics and its shutdown stop — the same code whether the arm runs in a process of its own
(:mod:`armm_server.arms.process`, the default) or on the daemon's event loop (mock drivers and the
in-process simulators; :class:`~armm_server.arms.handle.LocalArmHandle`).

What the step reads of the room comes from shared memory in both cases (:mod:`armm_server.arms.shm`):
the world the daemon writes per tracker frame, the other arm's parts its runtime writes per cycle.
So an arm on the daemon's loop avoids the world and the other arm exactly as an arm process does.

Commands and orders are typed (:mod:`armm_server.arms.messages`); so is the status the daemon reads.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.base import ArmSample, DriverContext
from drivers.registry import driver_class
from planner.cycle import NO_ROWS

from ..arm import Arm, ArmState, Surroundings, arm_spec, build_collision_model
from ..config import ArmmConfig
from ..events import EventSink
from .blocks import ArmBlocks
from .cycles import CycleRing
from .latency import latency_summary_ms
from .messages import (
    Acquire,
    ArmStatus,
    CheckTarget,
    Command,
    Diagnose,
    Estop,
    Fault,
    Release,
    ResetDiagnostics,
    ResetEstop,
    Resume,
    SetTarget,
    Standby,
    Stop,
)
from .others import OtherArmParts
from .realtime import RealtimeStatus
from .shm import ArmGeometryReader, ArmGeometryWriter, WorldReader
from .view import ArmView

log = logging.getLogger("armm.arm")


def build_arm(config: ArmmConfig, name: str, events: EventSink, context: DriverContext) -> Arm:
    """The arm ``name`` of ``config`` with its driver (not connected yet)."""
    arm_config = config.arms[name]
    driver = driver_class("arm", arm_config.driver.kind)(arm_spec(config, name), arm_config.driver, context)
    return Arm(name, arm_config, config.planner, driver, events, config.hand,
               getattr(config.tracking.driver, "rate_hz", 120.0))


class SharedSurroundings:
    """What the arm's step must avoid, each cycle: the world's obstacles (without what this arm
    carries) and the other arm's parts, read from their blocks into one object refreshed in place."""

    def __init__(self, config: ArmmConfig, arm: str, blocks: ArmBlocks) -> None:
        self.world = WorldReader(blocks.world, arm=arm)
        self.others: list[tuple[ArmGeometryReader, OtherArmParts]] = []
        for other, block in blocks.others.items():
            parts = OtherArmParts(other, build_collision_model(config.arms[other]))
            self.others.append((ArmGeometryReader(block, len(parts.names)), parts))
        self._around = Surroundings()

    def __call__(self, arm: Arm) -> Surroundings:
        around = self._around
        around.obstacles, around.names, around.world_stamp_ns = self.world.read()
        for reader, parts in self.others:  # (one other arm)
            if not parts.read_by(around, reader):
                around.others, around.other_names, around.other = NO_ROWS, (), None
                around.other_stamp_ns, around.other_honours_rows = 0, False
        return around

    def close(self) -> None:
        self.world.close()
        for reader, _ in self.others:
            reader.close()


class ArmRuntime:
    """One arm's loop and everything around its cycles. ``on_status`` hears the arm's status at
    ``status_rate_hz``, at every transition and on request; ``collect_young``: the heap's young
    generation collected between cycles (an arm process runs with the collector off)."""

    def __init__(self, arm: Arm, config: ArmmConfig, blocks: ArmBlocks, status_rate_hz: float = 30.0,
                 collect_young: bool = False) -> None:
        self.arm = arm
        self.view = ArmView(arm)
        self.surroundings = SharedSurroundings(config, arm.name, blocks)
        self.geometry = ArmGeometryWriter(len(arm.collision.parts), blocks.own, create=False)
        self.cycles = CycleRing(blocks.cycles, create=False)
        self.on_status: Callable[[ArmStatus], None] | None = None
        self.realtime: RealtimeStatus | None = None  # an arm process's scheduling
        self.collect_young = collect_young
        self._status_period_ns = int(1e9 / status_rate_hz)
        self._last_status_ns = 0
        self._estop_latencies = np.zeros(1024, dtype=np.int64)
        self._estops = 0
        self._cycles = 0
        self._started_ns = time.monotonic_ns()
        self._closed = False
        arm.obstacle_source = self.surroundings
        arm.on_stepped = self._after_step
        arm.on_transition = self.publish_status

    # ---- status ---------------------------------------------------------------------------------

    def status(self) -> ArmStatus:
        arm = self.arm
        sample = arm.sample
        return ArmStatus(
            state=str(arm.state), reason=arm.reason, target_seq=arm.target_seq, owner=arm.owner,
            owner_purpose=arm.owner_purpose,
            target=None if arm.target_request is None else arm.target_request.as_dict(),
            q=None if sample is None else tuple(sample.q.tolist()),
            qd=None if sample is None else tuple(sample.qd.tolist()),
            sample_ns=0 if sample is None else int(sample.arrival_ns),
            hand_distance_m=arm.hand_distance, separation=arm.separation.as_dict(),
            stream_silent=arm.stream_silent, link=arm.driver.link.as_dict(),
            realtime=None if self.realtime is None else self.realtime.as_dict(), pid=os.getpid(),
            view=self.view.telemetry())

    def publish_status(self) -> None:
        self._last_status_ns = time.monotonic_ns()
        if self.on_status is not None:
            self.on_status(self.status())

    # ---- after each command ---------------------------------------------------------------------

    def _after_step(self, sample: ArmSample) -> None:
        arm = self.arm
        self.geometry.write(arm.out.parts, arm.part_velocities, arm.honours_rows, sample.arrival_ns)
        self.cycles.append_cycle(arm, sample)
        if time.monotonic_ns() - self._last_status_ns >= self._status_period_ns:
            self.publish_status()
        self._cycles += 1
        if self.collect_young and self._cycles % 64 == 0:  # right after a command went out
            gc.collect(0)

    # ---- commands and orders --------------------------------------------------------------------

    def execute(self, command: Command) -> Any:
        """Carry out a command (CommandRefused: the state machine says no, and why)."""
        arm = self.arm
        match command:
            case SetTarget(p_g, R_g, max_speed, requester):
                return arm.set_target(np.asarray(p_g, dtype=float), np.asarray(R_g, dtype=float), max_speed,
                                      requester)
            case CheckTarget(requester):
                arm.check_target_allowed(requester)
            case Standby(reason):
                arm.standby(reason)
            case Resume(requester):
                arm.resume(requester)
            case ResetEstop():
                arm.reset_estop()
            case Acquire(owner, purpose):
                arm.acquire(owner, purpose)
            case Release(owner):
                arm.release(owner)
            case Diagnose():
                return self.diagnostics()
            case ResetDiagnostics():
                self.reset_diagnostics()
            case _:
                raise TypeError(f"not an arm command: {command!r}")
        return None

    def estop(self, order: Estop) -> None:
        self.arm.estop(order.reason)
        self._estop_latencies[self._estops % self._estop_latencies.size] = time.monotonic_ns() - order.requested_ns
        self._estops += 1
        self.publish_status()

    def fault(self, order: Fault) -> None:
        self.arm.fault(order.reason)
        self.publish_status()

    def stop(self, order: Stop) -> None:
        """The shutdown stop: a moving arm stands by, any other is sent a stop."""
        arm = self.arm
        if arm.state in (ArmState.MOVING, ArmState.REACHED):
            arm.standby(order.reason)
        else:
            arm.driver.stop(arm.stop_acceleration)

    async def until_still(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            sample = self.arm.sample
            if sample is None or float(np.max(np.abs(sample.qd))) <= 1e-4:
                return
            await asyncio.sleep(0.01)
        log.warning("%s still moving %.1f s after the shutdown stop", self.arm.name, timeout_s)

    # ---- diagnostics ----------------------------------------------------------------------------

    def diagnostics(self) -> dict:
        arm = self.arm
        n = min(self._estops, self._estop_latencies.size)
        world = self.surroundings.world
        return {"stats": arm.stats.summary(), "frame_to_command_ms": arm.latency_summary(),
                "skipped_samples": arm.driver.link.skipped, "qp_failures": arm.qp_failures,
                "link": arm.driver.link.as_dict(),
                "estop_to_stop_ms": latency_summary_ms(self._estop_latencies[:n]),
                "realtime": None if self.realtime is None else self.realtime.as_dict(), "pid": os.getpid(),
                "shared_memory": {"world_torn_retries": world.torn_retries, "world_stale_reads": world.stale_reads}}

    def reset_diagnostics(self) -> None:
        arm = self.arm
        arm.stats.reset()
        arm.driver.link.skipped = 0
        arm.min_clearance_m = float("inf")
        self._estops = 0

    # ---- the loop -------------------------------------------------------------------------------

    async def run(self) -> None:
        """One robot state → one step → one command, until cancelled. A stream silent for the
        arm's ``silence_s`` stops a moving arm (and is said once); a step that raises faults the
        arm (its stop goes out) and is raised: a loop that failed is not trusted again."""
        arm = self.arm
        try:
            driver: Any = arm.driver
            if hasattr(driver, "set_sample_handler"):
                await self._cycles_pushed(driver)
            else:
                await self._cycles_awaited()
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            reason = f"control loop crashed: {type(exc).__name__}: {exc}"
            log.exception("arm %s: %s", arm.name, reason)
            with contextlib.suppress(Exception):
                arm.fault(reason)
            self.publish_status()
            raise

    def _silent(self) -> None:
        self.arm.on_silence()
        self.publish_status()

    async def _cycles_awaited(self) -> None:
        arm = self.arm
        driver = arm.driver
        while True:
            try:
                async with asyncio.timeout(arm.silence_s):
                    sample = await driver.next_sample()
            except TimeoutError:
                if not driver.sample_waiting():  # not a loop that was late for a state that came
                    self._silent()
                continue
            arm.on_sample(sample)

    async def _cycles_pushed(self, driver: Any) -> None:
        """The loop of a driver that hands each state over from its socket's callback: the step
        runs there, and this task only watches for silence and for a step that raised (re-raised
        here, so the loop fails as the awaiting one does)."""
        arm = self.arm
        failed: asyncio.Future[None] = asyncio.get_running_loop().create_future()

        def step(sample: ArmSample) -> None:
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
                    self._silent()
        finally:
            driver.set_sample_handler(None)

    def close(self) -> None:
        """The runtime's mappings of the shared blocks (the daemon unlinks them). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.geometry.close()
        self.surroundings.close()
        self.cycles.close()
