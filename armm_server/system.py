"""The System: drivers built from the configuration, the tasks that run them, and their supervision.

It lives inside FastAPI's lifespan (app.py): ``async with system.running():`` connects every
device, starts the named tasks in one TaskGroup (embedded simulation, tracking, one control task
per arm, telemetry) and, on the way out, stops the arms *first*, then the tasks, then closes the
drivers. A task that raises is caught by its supervisor: its component turns ``fault`` (so
/health fails), the event is logged, and every arm is put in a safe state (zero velocity, coil
current ramped to zero, CID stopped). The other tasks keep running, so the arms keep being
commanded to stand still and telemetry keeps reporting what happened.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable

import numpy as np

from drivers.base import (
    ArmDriver,
    ArmSpec,
    CoilAmplifierDriver,
    DriverContext,
    InsertionDeviceDriver,
    LinkState,
    TrackerDriver,
)
from drivers.registry import SIMULATION, SIMULATION_PROCESS, driver_class, load
from planner.avoidance import ObstacleInput, ObstacleSet

from .arm import Arm, ArmState, pose_transform
from .catheter import CatheterService
from .config import ArmmConfig
from .events import EventLog
from .health import Health
from .objects import ObjectRegistry
from .registration import WorkspaceRegistration
from .tasks import cancel_and_wait
from .telemetry import Telemetry
from .tracking import TrackingTask

log = logging.getLogger("armm.system")


class System:
    def __init__(self, config: ArmmConfig) -> None:
        self.config = config
        self.events = EventLog(config.telemetry.event_history)
        self.health = Health(config.health.max_silence_s)
        self.estop_latched = False
        self.estop_reason: str | None = None
        self.context = DriverContext()
        if self._uses_simulation():
            truth = config.simulation.tracker_to_global or config.tracking.tracker_to_global
            # apart, unless a kind: sim driver calls its model directly (it needs the model on this loop)
            kinds = {a.driver.kind for a in config.arms.values()}
            kinds |= {config.tracking.driver.kind, config.coil.driver.kind, config.cid.driver.kind}
            apart = config.simulation.process == "separate" and "sim" not in kinds
            self.context.sim = load(SIMULATION_PROCESS if apart else SIMULATION)(tracker_to_global=np.array(truth))
            for name in config.simulation.ur_arms:
                d = config.arms[name].driver
                self.context.sim.serve_ur(self._arm_spec(name), d.host,  # type: ignore[attr-defined, union-attr]
                                          (d.rtde_port, d.secondary_port, d.dashboard_port))  # type: ignore[union-attr]
            tracker = config.simulation.tracker
            if tracker is not None:
                d = config.tracking.driver
                self.context.sim.serve_natnet(  # type: ignore[attr-defined]
                    d.server, d.command_port, d.data_port, d.rate_hz, tracker.model_dump(),  # type: ignore[union-attr]
                    d.multicast_group if d.multicast else None)  # type: ignore[union-attr]
            amplifier = config.simulation.amplifier
            if amplifier is not None:
                d = config.coil.driver
                self.context.sim.serve_amplifier(  # type: ignore[attr-defined]
                    d.interface, d.channel, d.node_id, amplifier.resistance_ohm,  # type: ignore[union-attr]
                    amplifier.inductance_h, amplifier.rated_current_a, amplifier.trip_current_a,
                    amplifier.continuous_current_a, amplifier.i2t_limit_a2s)
            if config.simulation.cid:
                d = config.cid.driver
                self.context.sim.serve_cid(d.port, d.servo_id)  # type: ignore[attr-defined, union-attr]
        self.arms: dict[str, Arm] = {}
        for name, arm_config in config.arms.items():
            driver: ArmDriver = driver_class("arm", arm_config.driver.kind)(
                self._arm_spec(name), arm_config.driver, self.context)
            self.arms[name] = Arm(name, arm_config, config.planner, driver, self.events, self.health, config.hand,
                                  getattr(config.tracking.driver, "rate_hz", 120.0))
        self.tracker: TrackerDriver = driver_class("tracker", config.tracking.driver.kind)(
            config.tracking.driver, self.context)
        self.tracking = TrackingTask(self.tracker, np.array(config.tracking.tracker_to_global),
                                     config.tracking.lost_after_s, config.tracking.velocity_window,
                                     self.events, self.health)
        self.amplifier: CoilAmplifierDriver = driver_class("amplifier", config.coil.driver.kind)(
            config.coil.driver, self.context)
        self.cid: InsertionDeviceDriver = driver_class("cid", config.cid.driver.kind)(
            config.cid.driver, self.context)
        self.objects = ObjectRegistry(config.hand.label, hand_radius_m=config.hand.radius_mm * 1e-3)
        self.catheter = CatheterService(config.catheter, config.coil, config.cid, self)
        self.registration = WorkspaceRegistration(config.tracking.registration,
                                                  np.array(config.tracking.tracker_to_global), self)
        self.tracking.set_registration(self.registration.T)  # a stored registration outranks the config's
        self._other_parts: dict[str, list] = {}  # arm → [centers it was refreshed from, its ObstacleSet]
        for arm in self.arms.values():
            arm.obstacle_source = self._obstacles_for
        self.telemetry = Telemetry(self, config.telemetry.rate_hz)
        self.started_ns = time.monotonic_ns()
        self._tasks: list[asyncio.Task] = []

    def _uses_simulation(self) -> bool:
        kinds = [a.driver.kind for a in self.config.arms.values()]
        kinds += [self.config.tracking.driver.kind, self.config.coil.driver.kind, self.config.cid.driver.kind]
        simulation = self.config.simulation
        return ("sim" in kinds or bool(simulation.ur_arms) or simulation.tracker is not None
                or simulation.amplifier is not None or simulation.cid)

    def _arm_spec(self, name: str) -> ArmSpec:
        c = self.config.arms[name]
        return ArmSpec(
            name=name, model=c.model, control_rate_hz=float(c.control_rate_hz),
            initial_q=tuple(c.initial_q_rad),
            base=tuple(map(tuple, pose_transform(c.base.position_mm, c.base.rotvec_rad).tolist())),
            tool=tuple(map(tuple, pose_transform(c.tool.offset_mm, c.tool.rotvec_rad).tolist())),
            acceleration_limits=tuple(c.joint_acceleration_limits_rad_s2),
            tool_body=c.tool.body,
        )

    @property
    def sim(self) -> object | None:
        return self.context.sim

    # ---- devices ------------------------------------------------------------------------------

    def devices(self) -> dict[str, object]:
        out: dict[str, object] = {f"arm:{n}": a.driver for n, a in self.arms.items()}
        out["tracker"] = self.tracker
        out["amplifier"] = self.amplifier
        out["cid"] = self.cid
        return out

    def readiness(self) -> tuple[bool, dict[str, dict]]:
        links = {name: d.link.as_dict() for name, d in self.devices().items()}  # type: ignore[attr-defined]
        ready = all(link["state"] == LinkState.CONNECTED for link in links.values())
        return ready, links

    # ---- what each arm must avoid ------------------------------------------------------------

    def _obstacles_for(self, arm: Arm) -> tuple[ObstacleSet, dict[str, bool], int]:
        """The registered objects at the latest tracker frame, plus the other arms' parts as
        moving obstacles (their latest placed geometry, and their velocity from the last two
        placements)."""
        world = self.tracking.world.value
        assert world is not None
        objects, lost = self.objects.inputs(world)
        others = [self._parts_of(name, other) for name, other in self.arms.items()
                  if other is not arm and other.sample is not None]
        return ObstacleSet.join(objects, *others), lost, world.stamp_ns

    def _parts_of(self, name: str, arm: Arm) -> ObstacleSet:
        """The parts of arm ``name`` as obstacles. The inputs are built once and refreshed in place
        when that arm has placed its parts from a new robot state; their geometry is the part
        itself, so its pose is always the latest placement."""
        cached = self._other_parts.get(name)
        model = arm.collision
        if cached is None:
            inputs = [ObstacleInput(f"{name}:{part.name}", part, model.centers[i], 0.0, model.velocities[i],
                                    part.bound_radius, group=name) for i, part in enumerate(model.parts)]
            cached = self._other_parts[name] = [None, ObstacleSet(inputs, model.centers, model.bound_radii)]
        if cached[0] is not model.centers:  # placed again since (place() replaces the array, never writes it)
            centers, velocities = model.centers, model.velocities
            tops = (centers[:, 2] + model.bound_radii).tolist()
            parts = cached[1]
            for i, o in enumerate(parts.inputs):
                o.centroid = centers[i]
                o.velocity = velocities[i]
                o.z_max = tops[i]
            parts.centers = centers
            cached[0] = centers
        honours = arm.honours_rows
        for o in cached[1].inputs:
            o.reciprocal = honours
        return cached[1]

    # ---- safety -------------------------------------------------------------------------------

    def estop(self, reason: str = "estop requested") -> None:
        """Every arm stops now, the coil current ramps to zero, the CID stops; latched."""
        self.estop_latched = True
        self.estop_reason = reason
        for arm in self.arms.values():
            arm.estop(reason)
        self.catheter.stop(reason)  # the coil current ramps to 0, the CID stops, a deflection in progress ends
        self.amplifier.ramp_to_zero()
        self.cid.stop()
        self.events.emit("system", "estop", f"estop latched: {reason}", logging.WARNING, reason=reason)

    def reset_estop(self) -> None:
        self.estop_latched = False
        self.estop_reason = None
        for arm in self.arms.values():
            arm.reset_estop()
        self.events.emit("system", "estop", "estop reset")

    def safe_state(self, reason: str) -> None:
        for arm in self.arms.values():
            arm.fault(reason)
        with contextlib.suppress(Exception):
            self.amplifier.ramp_to_zero()
        with contextlib.suppress(Exception):
            self.cid.stop()

    # ---- tasks --------------------------------------------------------------------------------

    def _spawn(self, group: asyncio.TaskGroup, name: str, component: str | None,
               run: Callable[[], Awaitable[None]]) -> None:
        async def supervised() -> None:
            try:
                await run()
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                error = f"{type(exc).__name__}: {exc}"
                log.exception("task %s crashed", name)
                if component is not None:
                    self.health.fault(component, error)
                self.events.emit("system", "fault", f"task {name} crashed: {error}", logging.ERROR, task=name)
                self.safe_state(f"task {name} crashed")

        self._tasks.append(group.create_task(supervised(), name=name))

    @contextlib.asynccontextmanager
    async def running(self) -> AsyncIterator[System]:
        """Start the simulation (if any) first — the real drivers of the default run connect to
        it — then connect every device and start the tasks; on the way out, stop the arms, end the
        tasks that watch the devices, close the devices while the simulation still answers, then
        end the simulation."""
        # Everything built so far lives as long as the daemon: move it out of the collector's sight,
        # so that a full collection does not stall a 2 ms control cycle for ~10 ms. Done before any
        # device thread runs (a collection of the whole heap holds the GIL for ≈ 0.1 s: long enough
        # for a drive's reply to time out), and once more, briefly, for what connecting built.
        gc.collect()
        gc.freeze()
        async with asyncio.TaskGroup() as group:
            try:
                if self.sim is not None:
                    self.health.register("sim")
                    self._spawn(group, "sim", "sim", self._run_sim)
                    await asyncio.wait_for(self.sim.wait_ready(),  # type: ignore[attr-defined]
                                           self.config.simulation.startup_timeout_s)
                for device in self.devices().values():
                    await device.connect()  # type: ignore[attr-defined]
                gc.collect()  # ≈ 2 ms: what connecting built
                gc.freeze()
                self.events.emit("system", "lifecycle", "daemon started")
                self._spawn(group, "tracking", "tracking", self.tracking.run)
                for name, arm in self.arms.items():
                    self._spawn(group, f"arm:{name}:control", arm.component, arm.run)
                self._spawn(group, "telemetry", "telemetry", self.telemetry.run)
                try:
                    yield self
                finally:
                    await self.catheter.close()
                    await self.registration.close()
                    await self._stop_arms()
            finally:
                # The loops that watch the devices end before the devices close, so a shutdown does
                # not report the links it is closing as lost; the simulation ends last.
                await cancel_and_wait(t for t in self._tasks if t.get_name() != "sim")
                for name, device in self.devices().items():
                    try:
                        await device.close()  # type: ignore[attr-defined]
                    except Exception:
                        log.exception("closing %s failed", name)
                await cancel_and_wait(self._tasks)
                self.events.emit("system", "lifecycle", "daemon stopped")

    async def _run_sim(self) -> None:
        """The simulation, and the ``sim`` component's heartbeat. A simulation in a process of its
        own beats only while that process is heard from (``responsive``), so a stuck one goes silent;
        one that dies ends ``run()`` with why, raised as itself (not in an ExceptionGroup), for the
        supervisor's fault and event."""
        sim = self.sim
        assert sim is not None

        async def beat() -> None:
            while True:
                if getattr(sim, "responsive", True):
                    self.health.beat("sim")
                await asyncio.sleep(0.1)

        heartbeat = asyncio.create_task(beat(), name="sim:heartbeat")
        try:
            await sim.run()  # type: ignore[attr-defined]
        finally:
            await cancel_and_wait([heartbeat])

    async def _stop_arms(self, timeout_s: float = 2.0) -> None:
        """Shutdown step 1: decelerate every arm and wait (bounded) until they stand still."""
        for arm in self.arms.values():
            if arm.state in (ArmState.MOVING, ArmState.REACHED):
                arm.standby("daemon shutting down")
            else:
                arm.driver.stop(arm.stop_acceleration)
        self.amplifier.ramp_to_zero()
        self.cid.stop()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            moving = [a for a in self.arms.values()
                      if a.sample is not None and float(np.max(np.abs(a.sample.qd))) > 1e-4]
            if not moving:
                return
            await asyncio.sleep(0.01)
        log.warning("arms still moving %.1f s after the shutdown stop", timeout_s)

    # ---- views --------------------------------------------------------------------------------

    def world_dict(self) -> dict:
        world = self.tracking.world.value
        assert world is not None
        return {"stamp_ns": world.stamp_ns, "frame_number": world.frame_number,
                "bodies": [b.as_dict() for b in world.bodies.values()],
                "objects": [self.objects.describe(label, world) for label in self.objects.objects]}

    def catheter_dict(self) -> dict:
        return self.catheter.status()
