"""The System: drivers built from the configuration, the tasks that run them, and their supervision.

It lives inside FastAPI's lifespan (app.py, through the composition root daemon.py):
``async with system.running():`` connects every device, starts the named tasks in one TaskGroup
(embedded simulation, tracking, one control task per arm, the services' long-lived tasks such as
telemetry) and, on the way out, ends the services, stops the arms *first*, then the tasks, then
closes the drivers. A task that raises is caught by its supervisor: its component turns ``fault`` (so
/health fails), the event is logged, and every arm is put in a safe state (zero velocity, coil
current ramped to zero, CID stopped). The other tasks keep running, so the arms keep being
commanded to stand still and telemetry keeps reporting what happened.

The System knows no service (armm_server/services/ sits above it; the import-linter contract in
pyproject.toml keeps it so). A service is hooked on by whoever builds both: a long-lived task
(:meth:`add_task`), what an estop must end (:meth:`on_estop`), what shutdown must close before
the arms stop (:meth:`on_shutdown`); and it is handed ``start_job`` for the tasks it starts on
request.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import gc
import logging
import sys
import time
from collections.abc import AsyncIterator, Awaitable, Callable

import numpy as np

from drivers.base import (
    CoilAmplifierDriver,
    Device,
    DriverContext,
    InsertionDeviceDriver,
    LinkState,
    TrackerDriver,
)
from drivers.config import (
    Cia402AmplifierDriverConfig,
    DynamixelCIDDriverConfig,
    NatNetTrackerDriverConfig,
    OpenIGTLinkImageDriverConfig,
    URArmDriverConfig,
)
from drivers.natnet.rig import read_rig
from drivers.registry import SIMULATION, SIMULATION_PROCESS, driver_class, load
from drivers.simulation import Simulation

from .arm import Arm, arm_spec
from .arms.blocks import RoomBlocks
from .arms.handle import ArmHandle, LocalArmHandle, ProcessArmHandle, process_context
from .arms.process import ArmProcessSpec
from .arms.realtime import RealtimeStatus, apply_to_daemon, restore
from .arms.shm import ObstacleRecord
from .config import ArmmConfig, SimulatedMockupConfig, SimulatedUltrasoundConfig
from .events import EventLog
from .health import Health
from .lag import LagProbe
from .objects import ObjectRegistry
from .tasks import cancel_and_wait
from .tracking import TrackingTask
from .worker import Worker, kinematics_spec

log = logging.getLogger("armm.system")


class System:
    def __init__(self, config: ArmmConfig) -> None:
        self.config = config
        self.events = EventLog(config.telemetry.event_history)
        self.health = Health(config.health.max_silence_s)
        self.estop_latched = False
        self.estop_reason: str | None = None
        self.realtime: RealtimeStatus | None = None  # the daemon's own, when control.realtime asks for it
        self.context = DriverContext()
        if self._uses_simulation():
            self.context.sim = self._build_simulation()
        self.blocks = RoomBlocks(config)  # the arms' shared memory: unlinked by close()
        # heavy planning (deflection plans, IK, registration fits) in a process of its own, off this loop
        process_context()  # the forkserver's preload is set before anyone starts it
        self.worker = Worker(self.events, start_method="forkserver")
        for arm_config in config.arms.values():
            self.worker.preload(kinematics_spec(arm_config))
        self.arms: dict[str, ArmHandle] = {name: self._arm_handle(name) for name in config.arms}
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
        self.tracking.add_users(self._bodies_followed)
        self.started_ns = time.monotonic_ns()
        self.lag = LagProbe()
        self._tasks: list[asyncio.Task] = []
        self._jobs: set[asyncio.Task] = set()  # the services' tasks started on request (start_job)
        # the services' hooks (see the module's docstring), in the order they were added
        self._service_tasks: list[tuple[str, str | None, Callable[[], Awaitable[None]]]] = []
        self._estop_hooks: list[Callable[[str], None]] = []
        self._world_listeners: list[Callable[[list[ObstacleRecord], int], None]] = []
        self._shutdown_hooks: list[Callable[[], Awaitable[None]]] = []

    def _arm_handle(self, name: str) -> ArmHandle:
        """The arm's runtime in a process of its own (an arm reached over a wire protocol, by
        default), or on this event loop (mock and in-process simulated drivers)."""
        config = self.config
        blocks = self.blocks.for_arm(name)
        status_rate_hz = max(30.0, config.telemetry.rate_hz)
        if not (config.control.arm_process == "separate" and config.arms[name].driver.kind == "ur"):
            return LocalArmHandle(name, config, self.events, self.health, self.worker, self.context, blocks,
                                  status_rate_hz)
        rt = config.control.realtime
        level = logging.getLogger("armm").level
        spec = ArmProcessSpec(
            name, config.model_dump_json(), blocks, status_rate_hz=status_rate_hz,
            realtime={"enabled": rt.enabled, "priority": rt.priority, "cpus": rt.cpus.get(name),
                      "lock_memory": rt.lock_memory, "nice": rt.nice},
            log_level=logging.getLevelName(level) if level else "WARNING")
        return ProcessArmHandle(name, config, self.events, self.health, self.worker, spec,
                                config.control.startup_timeout_s)

    @property
    def local_arms(self) -> dict[str, Arm]:
        """The state machines of the arms whose runtime runs on this event loop."""
        return {name: h.arm for name, h in self.arms.items() if isinstance(h, LocalArmHandle)}

    def add_world_listener(self, listener: Callable[[list[ObstacleRecord], int], None]) -> None:
        """``listener(records, stamp_ns)``: the objects as every arm's step sees them, each time that
        changes (each write of the arms' world), on the event loop. A recording keeps them for an
        offline re-run of the planner."""
        self._world_listeners.append(listener)

    def _tell_world(self, records: list[ObstacleRecord], stamp_ns: int) -> None:
        for listener in self._world_listeners:
            try:
                listener(records, stamp_ns)
            except Exception:
                log.exception("a world listener failed")

    # ---- the simulated room -------------------------------------------------------------------

    def _build_simulation(self) -> Simulation:
        """The simulation the configuration asks for, with its plan: what to serve, where each
        device's driver will look for it."""
        config = self.config
        simulation = config.simulation
        truth = simulation.tracker_to_global or config.tracking.tracker_to_global
        # apart, unless a kind: sim driver calls its model directly (it needs the model on this loop)
        kinds = {a.driver.kind for a in config.arms.values()}
        kinds |= {config.tracking.driver.kind, config.coil.driver.kind, config.cid.driver.kind}
        apart = simulation.process == "separate" and "sim" not in kinds
        sim: Simulation = load(SIMULATION_PROCESS if apart else SIMULATION)(
            tracker_to_global=np.array(truth), ur_processes=simulation.ur_process,
            ur_realtime_priority=simulation.ur_realtime_priority, **({"nice": simulation.nice} if apart else {}))
        for name in simulation.ur_arms:
            ur = config.arms[name].driver
            assert isinstance(ur, URArmDriverConfig)  # (the configuration's validation says so)
            sim.serve_ur(arm_spec(config, name), ur.host, (ur.rtde_port, ur.secondary_port, ur.dashboard_port))
        tracker = simulation.tracker
        if tracker is not None:
            natnet = config.tracking.driver
            assert isinstance(natnet, NatNetTrackerDriverConfig)
            sim.serve_natnet(natnet.server, natnet.command_port, natnet.data_port, natnet.rate_hz, tracker.model_dump(),
                             natnet.multicast_group if natnet.multicast else None)
        amplifier = simulation.amplifier
        if amplifier is not None:
            coil = config.coil.driver
            assert isinstance(coil, Cia402AmplifierDriverConfig)
            sim.serve_amplifier(coil.interface, coil.channel, coil.node_id, amplifier.resistance_ohm,
                                amplifier.inductance_h, amplifier.rated_current_a, amplifier.trip_current_a,
                                amplifier.continuous_current_a, amplifier.i2t_limit_a2s, amplifier.life_guard_s,
                                coil.port)
        if simulation.cid:
            cid = config.cid.driver
            assert isinstance(cid, DynamixelCIDDriverConfig)
            sim.serve_cid(cid.port, cid.servo_id)
        if simulation.ultrasound is not None:
            self._serve_ultrasound(sim, simulation.ultrasound)
        if amplifier is not None and simulation.cid and simulation.mockup.enabled:
            self._simulate_mockup(sim, simulation.mockup)
        return sim

    def _simulate_mockup(self, sim: Simulation, mockup: SimulatedMockupConfig) -> None:
        from .config import resolve_data_file

        c = self.config.catheter
        cid = self.config.cid.driver
        geometry = {"body": mockup.body, "entry_mm": tuple(mockup.entry_mm), "direction": tuple(mockup.direction),
                    "normal": tuple(mockup.normal), "entry_length_mm": mockup.entry_length_mm,
                    "gear_radius_mm": cid.gear_radius_mm if isinstance(cid, DynamixelCIDDriverConfig) else 10.0}
        catheter = {"bending_stiffness": c.bending_stiffness_nm2, "free_length": c.free_length_mm * 1e-3,
                    "magnet_moment": c.magnet_moment_am2, "magnet_length": c.magnet_length_mm * 1e-3}
        sim.simulate_mockup(geometry, catheter, mockup.coil_arm, str(resolve_data_file(c.field_map.file)))

    def _serve_ultrasound(self, sim: Simulation, scanner: SimulatedUltrasoundConfig) -> None:
        config = self.config
        us = config.ultrasound
        d = us.driver
        assert isinstance(d, OpenIGTLinkImageDriverConfig)
        cid = config.cid.driver
        sim.serve_ultrasound(
            d.host, d.port, scanner.rate_hz, us.arm,
            {"frequency_mhz": scanner.frequency_mhz, "axial_fwhm_mm": us.detection.axial_fwhm_mm,
             "lateral_fwhm_mm": us.detection.lateral_fwhm_mm},
            {"size_mm": tuple(scanner.phantom_size_mm), "tube_center_mm": tuple(scanner.tube_center_mm),
             "tube_inner_radius_mm": scanner.tube_inner_radius_mm},
            {"phantom_body": scanner.phantom_body, "entry_mm": scanner.entry_mm,
             "gear_radius_mm": cid.gear_radius_mm if isinstance(cid, DynamixelCIDDriverConfig) else 10.0,
             "tip_radius_mm": us.detection.tip_radius_mm},
            us.image_to_probe, d.device)

    def _uses_simulation(self) -> bool:
        kinds = [a.driver.kind for a in self.config.arms.values()]
        kinds += [self.config.tracking.driver.kind, self.config.coil.driver.kind, self.config.cid.driver.kind]
        simulation = self.config.simulation
        return ("sim" in kinds or bool(simulation.ur_arms) or simulation.tracker is not None
                or simulation.amplifier is not None or simulation.cid or simulation.ultrasound is not None)

    @property
    def sim(self) -> Simulation | None:
        return self.context.sim

    # ---- devices ------------------------------------------------------------------------------

    def devices(self) -> dict[str, Device]:
        """The drivers of the room's other devices (each arm's handle owns its arm's)."""
        return {"tracker": self.tracker, "amplifier": self.amplifier, "cid": self.cid}

    def readiness(self) -> tuple[bool, dict[str, dict]]:
        links = {f"arm:{name}": arm.link() for name, arm in self.arms.items()}
        links.update({name: d.link.as_dict() for name, d in self.devices().items()})
        ready = all(link["state"] == LinkState.CONNECTED for link in links.values())
        # a stream its reader found silent is not ready either, whatever the driver's link says
        links["tracker"] = {**links["tracker"], "stream_silent": self.tracking.silent}
        ready = ready and not self.tracking.silent
        for name, arm in self.arms.items():
            entry = links[f"arm:{name}"] = {**links[f"arm:{name}"], "stream_silent": arm.stream_silent}
            ready = ready and not entry["stream_silent"]
            if arm.realtime is not None:
                entry["realtime"] = arm.realtime
        return ready, links

    # ---- what each arm must avoid ------------------------------------------------------------

    def write_world(self) -> None:
        """The objects at the latest tracker frame, into the block every arm's step reads (and to
        the world's listeners)."""
        world = self.tracking.world.value
        assert world is not None
        records = self.objects.records(world)
        self.blocks.world.write(records, world.stamp_ns)
        self._tell_world(records, world.stamp_ns)

    async def _publish_world(self) -> None:
        """The arms' world: written once per tracker frame, and when the objects change."""
        latest = self.tracking.world
        version, objects_version, written = 0, -1, latest.value
        while True:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(0.02):
                    version, _ = await latest.wait_newer(version)
            world = latest.value
            self.health.beat("world")
            if world is None or (world is written and self.objects.version == objects_version):
                continue
            objects_version = self.objects.version
            self.write_world()
            written = world

    # ---- safety -------------------------------------------------------------------------------

    def estop(self, reason: str = "estop requested", requested_ns: int | None = None) -> None:
        """Every arm stops now, the coil current ramps to zero, the CID stops; latched.
        ``requested_ns``: when the request arrived (the arms measure how soon their stop went out)."""
        self.estop_latched = True
        self.estop_reason = reason
        requested_ns = time.monotonic_ns() if requested_ns is None else requested_ns
        for arm in self.arms.values():
            arm.estop(reason, requested_ns)
        for hook in self._estop_hooks:  # a deflection in progress ends (the catheter's own ramp to 0, CID stop)
            hook(reason)
        self.amplifier.ramp_to_zero()
        self.cid.stop()
        self.events.emit("system", "estop", f"estop latched: {reason}", logging.WARNING, reason=reason)

    def _apply_realtime(self) -> list[tuple[int, int, int]]:
        """The daemon's own SCHED_FIFO (control.realtime.daemon_priority), for its threads once they
        have started (:func:`~armm_server.arms.realtime.apply_to_daemon`); a refusal is said once
        (event, log, /ready) and the daemon carries on. Returns what to restore when it stops."""
        rt = self.config.control.realtime
        if not (rt.enabled and rt.daemon_priority):
            return []
        if self.sim is not None and self.sim.process == "in_daemon":
            # the simulated devices would run real-time too, their threads busy-polling a pty beside
            # the driver's (a CID that never answered, seen): the room is not real-time hardware
            self.realtime = RealtimeStatus(requested=True, refused=[
                "the simulators run on the daemon's loop (simulation.process: in_daemon): daemon_priority "
                "applies with the simulators in a process of their own, or real hardware"])
            before: list[tuple[int, int, int]] = []
        else:
            self.realtime, before = apply_to_daemon(rt.daemon_priority)
        if self.realtime.refused:
            refused = "; ".join(self.realtime.refused)
            self.events.emit("system", "realtime", f"daemon runs at normal priority: {refused}", logging.WARNING)
        else:
            log.info("daemon's threads at SCHED_FIFO priority %d (below the arm processes' %d)", rt.daemon_priority,
                     rt.priority)
        return before

    async def reset_estop(self) -> None:
        self.estop_latched = False
        self.estop_reason = None
        for arm in self.arms.values():
            await arm.reset_estop()
        self.events.emit("system", "estop", "estop reset")

    def safe_state(self, reason: str) -> None:
        for arm in self.arms.values():
            arm.fault(reason)
        with contextlib.suppress(Exception):
            self.amplifier.ramp_to_zero()
        with contextlib.suppress(Exception):
            self.cid.stop()

    # ---- tasks --------------------------------------------------------------------------------

    async def _supervised(self, name: str, component: str | None, run: Callable[[], Awaitable[None]]) -> None:
        """Run ``run``; an exception that escapes it faults its component, is an event and the log's,
        and puts the system in its safe state (zero joint velocity, coil current ramped to 0)."""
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

    def _spawn(self, group: asyncio.TaskGroup, name: str, component: str | None,
               run: Callable[[], Awaitable[None]]) -> None:
        self._tasks.append(group.create_task(self._supervised(name, component, run), name=name))

    def add_task(self, name: str, component: str | None, run: Callable[[], Awaitable[None]]) -> None:
        """A service's long-lived task (telemetry): started by :meth:`running` with the daemon's own,
        once the arms run, in its TaskGroup and under its supervision; ended with them at shutdown."""
        self._service_tasks.append((name, component, run))

    def on_estop(self, hook: Callable[[str], None]) -> None:
        """``hook(reason)`` on every estop, after the arms were told to stop, before the coil and the
        CID are: what a service must end at once (a deflection in progress). Synchronous: never awaited."""
        self._estop_hooks.append(hook)

    def on_shutdown(self, hook: Callable[[], Awaitable[None]]) -> None:
        """Awaited at shutdown, in the order given, before the jobs still running are cancelled and
        the arms stopped: a service ends what it started (its jobs, their holds of an arm)."""
        self._shutdown_hooks.append(hook)

    def start_job(self, name: str, component: str | None, run: Callable[[], Awaitable[None]]) -> asyncio.Task:
        """A task a service starts on request (a deflection, an automatic registration), under the
        same supervision as the daemon's own; the service keeps it, to cancel and wait for it."""
        task = asyncio.get_running_loop().create_task(self._supervised(name, component, run), name=name)
        self._jobs.add(task)
        task.add_done_callback(self._jobs.discard)
        return task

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
        # The device threads (the drive's SDO exchanges, the CAN notifier, the CID's serial link) and
        # the event loop wait for the GIL from each other: 0.5 ms at most, not the default 5 ms, which
        # with three threads waking showed as loop lags of 15 ms (bench/control_loop.py).
        sys.setswitchinterval(0.0005)
        scheduling_before: list[tuple[int, int, int]] = []
        worker_started: asyncio.Task | None = None
        async with asyncio.TaskGroup() as group:
            try:
                # the worker warms up while the simulation starts and the arms connect (it serves none of them)
                worker_started = asyncio.create_task(self.worker.start(), name="worker:start")
                if self.sim is not None:
                    self.health.register("sim")
                    self._spawn(group, "sim", "sim", self._run_sim)
                    await asyncio.wait_for(self.sim.wait_ready(),
                                           self.config.simulation.startup_timeout_s)
                for device in self.devices().values():
                    await device.connect()
                self._spawn(group, "tracking", "tracking", self.tracking.run)
                self.write_world()  # before any arm reads it
                self.health.register("world", max_silence_s=0.5)
                self._spawn(group, "world", "world", self._publish_world)
                # each arm connects its driver (an arm process, its own); their world is live meanwhile
                await asyncio.gather(*(arm.start() for arm in self.arms.values()))
                await worker_started
                gc.collect()  # ≈ 2 ms: what connecting built
                gc.freeze()
                # real-time from here on, once every process and device thread it starts has started
                # at normal priority (a thread inherits its creator's policy)
                scheduling_before = self._apply_realtime()
                self.events.emit("system", "lifecycle", "daemon started")
                for name, arm in self.arms.items():
                    loop = arm.control_loop()
                    if loop is not None:  # an arm on this event loop: its loop runs here, supervised
                        self._spawn(group, f"arm:{name}:control", arm.component, loop)
                for name, component, run in self._service_tasks:
                    self._spawn(group, name, component, run)
                self._spawn(group, "lag", None, self.lag.run)
                self._spawn(group, "devices", None, self._watch_devices)
                try:
                    yield self
                finally:
                    for close in self._shutdown_hooks:
                        await close()
                    await cancel_and_wait(list(self._jobs))
                    await self._stop_arms()
            finally:
                # The loops that watch the devices end before the devices close, so a shutdown does
                # not report the links it is closing as lost; the simulation ends last.
                await cancel_and_wait(t for t in self._tasks if t.get_name() != "sim")
                for arm in self.arms.values():  # each closes its driver, while the simulation still answers
                    await arm.close()
                for name, device in self.devices().items():
                    try:
                        await device.close()
                    except Exception:
                        log.exception("closing %s failed", name)
                await cancel_and_wait(self._tasks)
                await cancel_and_wait([worker_started])
                await self.worker.close()
                self._close_blocks()
                restore(scheduling_before)  # as it was: a test's process, or a daemon started again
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
                if sim.responsive:
                    self.health.beat("sim")
                await asyncio.sleep(0.1)

        heartbeat = asyncio.create_task(beat(), name="sim:heartbeat")
        try:
            await sim.run()
        finally:
            await cancel_and_wait([heartbeat])

    async def _watch_devices(self, period_s: float = 0.05) -> None:
        """Every change of the coil drive's and the CID's link, and every fault the
        drive or the servo reports, as an event (and so an audit row): their drivers act on it
        themselves (0 A, the servo held), but none may go unrecorded."""
        watched: dict[str, CoilAmplifierDriver | InsertionDeviceDriver] = {
            "coil amplifier": self.amplifier, "CID": self.cid}  # the tracker: tracking.py says it
        last: dict[str, tuple[str, str | None]] = {}
        while True:
            for name, device in watched.items():
                fault = device.status().fault
                link = device.link
                now = (str(link.state), fault)
                before = last.get(name)
                last[name] = now
                if before is None or before == now:
                    continue
                if now[0] != before[0]:
                    error = f" ({link.last_error})" if link.last_error and now[0] != "connected" else ""
                    self.events.emit("system", "link", f"{name} link {before[0]} → {now[0]}{error}",
                                     logging.INFO if now[0] == "connected" else logging.WARNING,
                                     device=name, state=now[0])
                if now[1] != before[1]:
                    if now[1]:
                        self.events.emit("system", "fault", f"{name} fault: {now[1]}", logging.ERROR,
                                         device=name, fault=now[1])
                    else:
                        self.events.emit("system", "fault", f"{name} fault cleared (was: {before[1]})",
                                         device=name, fault=None)
            await asyncio.sleep(period_s)

    async def _stop_arms(self, timeout_s: float = 2.0) -> None:
        """Shutdown step 1: decelerate every arm and wait (bounded) until they stand still."""
        self.amplifier.ramp_to_zero()
        self.cid.stop()
        await asyncio.gather(*(arm.stop("daemon shutting down", timeout_s) for arm in self.arms.values()))

    def close(self) -> None:
        """Unlink what the System owns outside the interpreter (its shared-memory blocks and cycle
        rings): done at the end of :meth:`running`, and needed of a System built and never run (a
        scene driving the arms itself). Idempotent."""
        self._close_blocks()

    def _close_blocks(self) -> None:
        for arm in self.arms.values():
            arm.release_memory()
        self.blocks.close()

    # ---- views --------------------------------------------------------------------------------

    @functools.cached_property
    def camera_rig(self) -> list[dict]:
        """The tracker's cameras for the console (tracking.camera_rig_file, or the simulated rig)."""
        path = self.config.tracking.camera_rig_file
        simulated = self.config.simulation.tracker
        if path is None and (simulated is None or simulated.model != "cameras"):
            return []
        cameras, _ = read_rig(path or (simulated.rig_file if simulated is not None else None))
        return [c.as_dict() for c in cameras]

    def _bodies_followed(self) -> list[tuple[str, str]]:
        """The bodies the dynamic obstacles and the hand follow (a static one was placed once)."""
        return [(o.obstacle.body, f"{'hand' if o.obstacle.is_hand else 'obstacle'} {label}")
                for label, o in self.objects.objects.items() if o.obstacle.dynamic]

    def world_dict(self) -> dict:
        world = self.tracking.world.value
        assert world is not None
        in_use = self.tracking.in_use()
        return {"stamp_ns": world.stamp_ns, "frame_number": world.frame_number,
                "bodies": [{**b.as_dict(), "in_use": in_use.get(b.name, [])} for b in world.bodies.values()],
                "objects": [self.objects.describe(label, world) for label in self.objects.objects]}
