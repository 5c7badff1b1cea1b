"""The embedded simulation: the simulated room plus in-process drivers that talk to it directly.

The daemon builds one :class:`EmbeddedSimulation` (by import string) when its configuration asks
for ``kind: sim`` devices; each simulated driver registers its device with it. ``run()`` then ticks
every arm's controller model at its control rate and the tracker at its frame rate, on absolute
schedules so that late ticks do not accumulate drift (overruns are counted, not hidden). With
``simulation.process: separate`` (the default run, no ``kind: sim`` driver) it runs in a child
process instead, behind the daemon's stand-in of simulators/remote.py.

Each arm's controller ticks either on the event loop (``clock: loop``, the default) or in a thread
of its own (``clock: thread``). On the loop, every state is answered before the next one (the
daemon and the model take turns), but the loop's timers have millisecond granularity (uvloop's
and epoll's alike), so a 2 ms period jitters by up to a millisecond. In a thread, the period is
exact, but the model then competes with the daemon for the GIL: every GIL-releasing numpy call of
a control step lets a controller thread in, and states get skipped. A real robot is another
machine and costs the daemon neither; bench/control_loop.py measures both clocks.

It can also serve an arm over UR's wire protocols (:meth:`EmbeddedSimulation.serve_ur`): the
arm's controller model then sits behind a :class:`simulators.ur.URSimulator` on its own loopback
address, ticked by it, and the daemon reaches it through the real RTDE driver — the default run.

What it does not model: communication delays, and everything each device model lists in its own
docstring.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING

import numpy as np

from drivers.base import (
    AmplifierStatus,
    ArmDriver,
    ArmSample,
    ArmSpec,
    CoilAmplifierDriver,
    DriverContext,
    InsertionDeviceDriver,
    InsertionStatus,
    LinkHealth,
    LinkState,
    TrackerDriver,
    TrackerFrame,
)
from drivers.config import (
    SimAmplifierDriverConfig,
    SimArmDriverConfig,
    SimCIDDriverConfig,
    SimTrackerDriverConfig,
)
from drivers.latest import Latest, LatestReader
from drivers.simulation import Simulation
from planner.kinematics import ArmKinematics
from planner.se3 import rotvec_to_matrix
from simulators.amplifier import CoilDriveSimulator
from simulators.cid import MX64Simulator
from simulators.clock import PeriodCounter, paced
from simulators.noisy_tracker import NoisyTracker
from simulators.tracker import NatNetSimulator
from simulators.ur import URPorts, URSimulator
from simulators.ur_controller import URControllerModel
from simulators.ur_process import URProcess
from simulators.world import Motion, SimArm, SimBody, SimWorld

log = logging.getLogger("armm.sim")

if TYPE_CHECKING:
    from simulators.camera_rig import CameraRigTracker
    from simulators.mockup import MockupCatheter
    from simulators.ultrasound_server import UltrasoundScannerSimulator


@dataclass
class LoopStats:
    """Pacing of one simulated loop: ticks and how many started later than one period."""

    ticks: int = 0
    overruns: int = 0
    worst_lateness_s: float = 0.0


@dataclass
class _ArmHandle:
    arm: SimArm
    clock: str = "loop"
    samples: Latest[ArmSample] = field(default_factory=Latest)
    stats: LoopStats = field(default_factory=LoopStats)


@dataclass
class _TrackerHandle:
    tracker: NoisyTracker
    rate_hz: float
    frames: Latest[TrackerFrame] = field(default_factory=Latest)
    stats: LoopStats = field(default_factory=LoopStats)


class EmbeddedSimulation(Simulation):
    """The simulated room on this event loop (drivers/simulation.py's protocol): the daemon's with
    ``simulation.process: in_daemon``, and the simulation process's own (simulators/remote.py)."""

    #: where it runs, for the loop statistics: ``in_daemon``, or ``separate`` (simulators/remote.py's child)
    process = "in_daemon"

    @property
    def responsive(self) -> bool:
        return True  # it runs on the loop that asks

    def __init__(self, tracker_to_global: np.ndarray | None = None, ur_processes: bool = False,
                 ur_realtime_priority: int = 0) -> None:
        self.ur_processes = ur_processes  # each served UR controller in a process of its own (ur_process.py)
        self.ur_realtime_priority = ur_realtime_priority  # their SCHED_FIFO priority (0: normal)
        self.world = SimWorld()
        self.arms: dict[str, _ArmHandle] = {}
        self.tracker: _TrackerHandle | None = None
        self.tracker_to_global = tracker_to_global
        self.ur_servers: dict[str, URSimulator | URProcess] = {}
        self.natnet: NatNetSimulator | None = None
        self.camera_rig: CameraRigTracker | None = None
        self.amplifier: CoilDriveSimulator | None = None
        self.cid: MX64Simulator | None = None
        self.ultrasound: UltrasoundScannerSimulator | None = None
        self.mockup: MockupCatheter | None = None
        self._t0 = time.monotonic()
        self.running = False
        self.ready = asyncio.Event()  # set once every server listens

    def now(self) -> float:
        """Simulation time, s since the simulation was built."""
        return time.monotonic() - self._t0

    # ---- devices -------------------------------------------------------------------------------

    def add_arm(self, spec: ArmSpec, config: SimArmDriverConfig) -> _ArmHandle:
        kinematics = ArmKinematics(spec.model, np.array(spec.base), np.array(spec.tool))
        controller = URControllerModel(
            spec.model, np.array(spec.initial_q), spec.control_rate_hz,
            kinematics.q_lower, kinematics.q_upper, watchdog_s=config.watchdog_s,
        )
        handle = _ArmHandle(SimArm(spec.name, controller, kinematics, tool_body=spec.tool_body), config.clock)
        self.world.arms[spec.name] = handle.arm
        self.arms[spec.name] = handle
        return handle

    def serve_ur(self, spec: ArmSpec, host: str, ports: tuple[int, int, int] = (30004, 30002, 29999)
                 ) -> URSimulator | URProcess:
        """Simulate this arm's UR controller on the wire at ``host`` (RTDE, secondary, dashboard):
        on this loop, or with ``ur_processes`` in a process of its own (the world then reads its
        joints from shared memory)."""
        kinematics = ArmKinematics(spec.model, np.array(spec.base), np.array(spec.tool))
        if self.ur_processes:
            child = URProcess(spec, host, tuple(ports), self.ur_realtime_priority)  # type: ignore[arg-type]
            self.world.arms[spec.name] = SimArm(spec.name, child.controller, kinematics,  # type: ignore[arg-type]
                                                tool_body=spec.tool_body)
            self.ur_servers[spec.name] = child
            return child
        # a UR's speedj stays in force until its program stops it: no model watchdog behind RTDE
        controller = URControllerModel(spec.model, np.array(spec.initial_q), spec.control_rate_hz,
                                       kinematics.q_lower, kinematics.q_upper, watchdog_s=1e9)
        self.world.arms[spec.name] = SimArm(spec.name, controller, kinematics, tool_body=spec.tool_body)
        server = URSimulator(controller, host, URPorts(*ports), robot_model=spec.model)
        self.ur_servers[spec.name] = server
        return server

    def serve_natnet(self, host: str, command_port: int = 1510, data_port: int = 1511, rate_hz: float = 120.0,
                     options: dict | None = None, multicast_group: str | None = None) -> NatNetSimulator:
        """Stream the simulated room over NatNet at ``host``. ``options`` (the keys of the daemon's
        ``simulation.tracker``): ``model`` ``cameras`` (the camera rig, default) or ``noise``, and
        that model's parameters."""
        options = dict(options or {})
        if options.get("model", "cameras") == "cameras":
            # imported here: the rig's labelling brings scipy.optimize (≈ 0.9 s of imports), which a
            # simulation with the noise model does not need
            from simulators.camera_rig import CameraRigTracker, ErrorModel, load_rig

            known = {f.name for f in fields(ErrorModel)}
            error = ErrorModel(**{k: v for k, v in options.items() if k in known})
            cameras, _ = load_rig(options.get("rig_file"))
            rig = CameraRigTracker(self.world, cameras, error, self.tracker_to_global, rate_hz)
            self.camera_rig = rig
            source, latency = rig.measure, rig.latency_s
        else:
            tracker = NoisyTracker(self.world, options.get("noise_mm", 0.1) * 1e-3,
                                   math.radians(options.get("noise_deg", 0.05)), options.get("seed", 0),
                                   self.tracker_to_global)
            source, latency = tracker.measure, 0.0
        self.natnet = NatNetSimulator(source, host, command_port, data_port, rate_hz,
                                      multicast_group=multicast_group, latency_s=latency,
                                      on_failure=self._frame_failed)
        return self.natnet

    def _frame_failed(self, error: Exception, in_a_row: int) -> None:
        """Frames keep failing: the body added last is what broke them (the room before it ran), so
        it goes, said so; the tracker streams again without it."""
        if in_a_row >= 3 and self.world.bodies:
            name = next(reversed(self.world.bodies))
            self.world.remove_body(name)
            log.error("simulated body %s removed: the tracker's frames failed since it was added (%s: %s)",
                      name, type(error).__name__, error)

    def serve_amplifier(self, interface: str, channel: str, node_id: int, resistance_ohm: float,
                        inductance_h: float, rated_current_a: float, trip_current_a: float,
                        continuous_current_a: float, i2t_limit_a2s: float,
                        life_guard_s: float = 1.0, port: int | None = None) -> CoilDriveSimulator:
        """A CiA 402 coil drive on a python-can bus (its physics in a thread of its own)."""
        self.amplifier = CoilDriveSimulator(interface, channel, node_id, resistance_ohm, inductance_h, rated_current_a,
                                            trip_current_a=trip_current_a, continuous_current_a=continuous_current_a,
                                            i2t_limit_a2s=i2t_limit_a2s, comm_timeout_s=life_guard_s, port=port)
        return self.amplifier

    def serve_cid(self, link: str, servo_id: int = 1) -> MX64Simulator:
        """The CID's servo on a pty whose slave side ``link`` points to."""
        self.cid = MX64Simulator(servo_id, link)
        return self.cid

    def serve_ultrasound(self, host: str, port: int, rate_hz: float, arm: str, imaging: dict | None = None,
                         phantom: dict | None = None, catheter: dict | None = None,
                         image_to_probe: list | None = None, device: str = "Image") -> UltrasoundScannerSimulator:
        """The probe on ``arm`` as a scanner serving B-mode frames over OpenIGTLink IMAGE at
        ``host:port`` (simulators/ultrasound_server.py), the phantom a body of the room
        (``catheter.phantom_body``), the catheter's tip fed by the simulated CID."""
        from simulators.catheter import VesselCatheter
        from simulators.ultrasound import BModeSimulator, Phantom, ProbeImaging
        from simulators.ultrasound_server import UltrasoundScannerSimulator

        sim = BModeSimulator(ProbeImaging(**(imaging or {})), Phantom(**(phantom or {})),
                             None if image_to_probe is None else np.array(image_to_probe, dtype=float))
        vessel = VesselCatheter(**(catheter or {}))

        def ticks() -> float:
            return 0.0 if self.cid is None else float(self.cid.position)

        self.ultrasound = UltrasoundScannerSimulator(self.world, arm, sim, vessel, ticks, host, port, rate_hz,
                                                     self.now, device)
        return self.ultrasound

    def simulate_mockup(self, geometry: dict, catheter: dict, coil_arm: str, field_map: str) -> None:
        """The catheter in experiment 1's arterial mockup (simulators/mockup.py): its tip bent by the
        coil on ``coil_arm`` at the drive's current, fed by the CID. ``catheter``: the fields of
        :class:`planner.magnetics.DeflectionModel` (SI)."""
        from planner.magnetics import DeflectionModel
        from simulators.mockup import MockupCatheter, MockupGeometry, true_field

        def coil_pose() -> np.ndarray | None:
            arm = self.world.arms.get(coil_arm)
            return None if arm is None else arm.kinematics.forward(np.array(arm.controller.q))

        def current() -> float:
            return 0.0 if self.amplifier is None else float(self.amplifier.current_a)

        def ticks() -> float:
            return 0.0 if self.cid is None else float(self.cid.position)

        self.mockup = MockupCatheter(self.world, MockupGeometry(**geometry), DeflectionModel(**catheter),
                                     true_field(field_map), coil_pose, current, ticks, self.now)

    def catheter_truth(self) -> dict | None:
        """Where the catheter's tip truly is in the mockup (for /api/v1/sim/catheter), or None."""
        return None if self.mockup is None else self.mockup.truth()

    def ultrasound_truth(self) -> dict | None:
        """What the simulated scanner shows, truly, now (for /api/v1/sim/ultrasound), or None without one."""
        us = self.ultrasound
        if us is None:
            return None
        probe, phantom, tip = us.scene()
        return {"tip_mm": None if tip is None else (tip.position * 1e3).round(4).tolist(),
                "tip_direction": None if tip is None else np.round(tip.direction, 6).tolist(),
                "probe_pose_mm": _pose_mm(probe), "phantom_pose_mm": _pose_mm(phantom),
                "frames": us.stats.frames, "frames_skipped": us.stats.skipped,
                "compute_ms": round(us.stats.compute_s * 1e3, 2)}

    async def wait_ready(self) -> None:
        await self.ready.wait()

    def add_tracker(self, config: SimTrackerDriverConfig) -> _TrackerHandle:
        tracker = NoisyTracker(self.world, config.noise_mm * 1e-3, math.radians(config.noise_deg), config.seed,
                               self.tracker_to_global)
        self.tracker = _TrackerHandle(tracker, config.rate_hz)
        return self.tracker

    # ---- the simulated room, for /api/v1/sim/bodies -------------------------------------------

    def add_body(self, name: str, position_m: np.ndarray, rotvec: np.ndarray,
                 markers_m: np.ndarray | None = None, motion: dict | None = None,
                 box_m: tuple[np.ndarray, np.ndarray] | None = None, carried_by: str | None = None) -> SimBody:
        """Place a body; ``motion`` holds the fields of :class:`simulators.world.Motion` (SI units);
        ``box_m`` (centre, size) in the body frame is the solid the cameras cannot see through;
        ``carried_by`` an arm whose TCP holds it (position and rotation then in the TCP's frame)."""
        if name in self.world.bodies or name in self.world.reserved_names():
            raise KeyError(name)
        if carried_by is not None and carried_by not in self.world.arms:
            raise ValueError(f"no simulated arm {carried_by!r} to carry {name}")
        body = SimBody(name, np.asarray(position_m, dtype=float), rotvec_to_matrix(rotvec),
                       np.zeros((0, 3)) if markers_m is None else np.asarray(markers_m, dtype=float),
                       Motion(**motion) if motion else Motion(), t0=self.now(),
                       box=None if box_m is None else (np.asarray(box_m[0], dtype=float),
                                                       np.asarray(box_m[1], dtype=float)), carried_by=carried_by)
        self.world.add_body(body)
        return body

    def remove_body(self, name: str) -> SimBody:
        return self.world.remove_body(name)

    def bodies(self) -> list[SimBody]:
        return list(self.world.bodies.values())

    async def ask(self, method: str, *args: object) -> object:
        """One of the room's calls, as :meth:`simulators.remote.RemoteSimulation.ask` makes it
        across its process (here: at once, on this loop)."""
        return getattr(self, method)(*args)

    def reserved_body_names(self) -> set[str]:
        return self.world.reserved_names()

    async def ask_loop_stats(self) -> dict[str, dict]:
        """:meth:`loop_stats`, as :meth:`simulators.remote.RemoteSimulation.ask_loop_stats` answers it."""
        return self.loop_stats()

    def loop_stats(self) -> dict[str, dict]:
        """Each simulated loop's pacing, with the ``pid`` and ``process`` it runs in (the daemon's
        own, or the simulation process's)."""
        out = {f"arm:{n}": vars(h.stats).copy() for n, h in self.arms.items()}
        out.update({f"arm:{n}": {"protocol": "ur", **s.stats} for n, s in self.ur_servers.items()})
        if self.natnet is not None:
            out["tracker"] = {"protocol": "natnet", **self.natnet.stats}
        if self.tracker is not None:
            out["tracker"] = vars(self.tracker.stats).copy()
        where = {"pid": os.getpid(), "process": self.process}
        out = {name: {**stats, **where} for name, stats in out.items()}
        for n, server in self.ur_servers.items():
            if isinstance(server, URProcess):
                out[f"arm:{n}"].update(pid=server.pid, process="ur controller")
        return out

    # ---- time ----------------------------------------------------------------------------------

    async def run(self) -> None:
        """Tick every device until cancelled."""
        self.running = True
        try:
            await asyncio.gather(*(server.start() for server in self.ur_servers.values()))  # processes: at once
            if self.natnet is not None:
                await self.natnet.start()
            if self.amplifier is not None:
                self.amplifier.start()
            if self.cid is not None:
                self.cid.start()
            if self.ultrasound is not None:
                await self.ultrasound.start()
            self.ready.set()
            async with asyncio.TaskGroup() as group:
                for name, handle in self.arms.items():
                    group.create_task(self._run_arm(handle), name=f"sim:arm:{name}")
                for name, server in self.ur_servers.items():
                    if isinstance(server, URSimulator):
                        group.create_task(server.tick_forever(), name=f"sim:ur:{name}")
                    else:
                        group.create_task(self._watch(server), name=f"sim:ur:{name}")
                if self.tracker is not None:
                    group.create_task(self._run_tracker(self.tracker), name="sim:tracker")
                if self.natnet is not None:
                    group.create_task(self.natnet.tick_forever(), name="sim:natnet")
                if self.ultrasound is not None:
                    group.create_task(self.ultrasound.tick_forever(), name="sim:ultrasound")
                if self.mockup is not None:
                    group.create_task(self.mockup.tick_forever(), name="sim:mockup")
                await asyncio.Future()  # until cancelled, also with nothing to tick (a drive, a pty: threads)
        finally:
            self.running = False
            self.ready.clear()
            for server in self.ur_servers.values():
                await server.stop()
            if self.natnet is not None:
                await self.natnet.stop()
            if self.amplifier is not None:
                self.amplifier.stop()
            if self.cid is not None:
                self.cid.stop()
            if self.ultrasound is not None:
                await self.ultrasound.stop()

    @staticmethod
    async def _watch(child: URProcess) -> None:
        """A UR controller process that ends by itself ends the simulation, saying so."""
        while child.alive():
            await asyncio.sleep(0.1)
        code = None if child.process is None else child.process.returncode
        raise RuntimeError(f"the simulated UR controller {child.spec.name} at {child.host} exited ({code})")

    @staticmethod
    async def _paced(period: float, stats: LoopStats, tick) -> None:
        def late(seconds: float) -> None:
            stats.worst_lateness_s = max(stats.worst_lateness_s, seconds)

        def overrun() -> None:
            stats.overruns += 1

        def counted() -> None:
            stats.ticks += 1
            tick()

        await paced(period, counted, late, overrun)

    async def _run_arm(self, handle: _ArmHandle) -> None:
        if handle.clock == "loop":
            controller = handle.arm.controller
            elapsed = PeriodCounter(controller.dt)

            def tick() -> None:
                s = controller.tick(elapsed())
                handle.samples.publish(ArmSample(s.q, s.qd, s.time_s, time.monotonic_ns(), s.protective_stop,
                                                 s.speed_scaling))

            await self._paced(controller.dt, handle.stats, tick)
            return
        loop = asyncio.get_running_loop()
        stop = threading.Event()
        thread = threading.Thread(target=self._arm_thread, args=(handle, loop, stop),
                                  name=f"sim-arm-{handle.arm.name}", daemon=True)
        thread.start()
        try:
            await asyncio.Future()  # until cancelled
        finally:
            stop.set()
            await asyncio.to_thread(thread.join, 1.0)

    @staticmethod
    def _arm_thread(handle: _ArmHandle, loop: asyncio.AbstractEventLoop, stop: threading.Event) -> None:
        controller = handle.arm.controller
        stats = handle.stats
        period = controller.dt
        elapsed = PeriodCounter(period)
        deadline = time.monotonic()
        while not stop.is_set():
            deadline += period
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                stats.worst_lateness_s = max(stats.worst_lateness_s, -delay)
                if -delay > period:
                    stats.overruns += 1
                    deadline = time.monotonic()
            stats.ticks += 1
            s = controller.tick(elapsed())
            sample = ArmSample(s.q, s.qd, s.time_s, time.monotonic_ns(), s.protective_stop, s.speed_scaling)
            try:
                loop.call_soon_threadsafe(handle.samples.publish, sample)
            except RuntimeError:  # the loop closed under us: shutting down
                return

    async def _run_tracker(self, handle: _TrackerHandle) -> None:
        frame_number = 0

        def tick() -> None:
            nonlocal frame_number
            frame_number += 1
            t = self.now()
            handle.frames.publish(TrackerFrame(frame_number, t, time.monotonic_ns(), handle.tracker.measure(t)))

        await self._paced(1.0 / handle.rate_hz, handle.stats, tick)


def _pose_mm(pose: np.ndarray) -> list[list[float]]:
    T = np.array(pose, dtype=float)
    T[:3, 3] *= 1e3
    return T.round(6).tolist()


def _simulation(context: DriverContext) -> EmbeddedSimulation:
    if not isinstance(context.sim, EmbeddedSimulation):
        raise RuntimeError("simulated drivers need the embedded simulation in their DriverContext")
    return context.sim


class SimArmDriver(ArmDriver):
    """An arm of the embedded simulation: speedj straight into its controller model."""

    def __init__(self, spec: ArmSpec, config: SimArmDriverConfig, context: DriverContext) -> None:
        self.spec = spec
        self.link = LinkHealth()
        self._sim = _simulation(context)
        self._handle = self._sim.add_arm(spec, config)
        self._reader = LatestReader(self._handle.samples, self.link)

    @property
    def controller(self) -> URControllerModel:
        return self._handle.arm.controller

    async def connect(self) -> None:
        self.link.set(LinkState.CONNECTED)

    async def close(self) -> None:
        self.controller.stopj()
        self.link.set(LinkState.DISCONNECTED)

    async def next_sample(self) -> ArmSample:
        sample = await self._reader.next()
        self.link.received += 1
        return sample

    def sample_waiting(self) -> bool:
        return self._reader.waiting()

    def command_velocity(self, qd: np.ndarray, acceleration: float) -> None:
        self.controller.speedj(qd, acceleration)
        self.link.sent += 1

    def stop(self, acceleration: float) -> None:
        self.controller.stopj(acceleration)
        self.link.sent += 1


class SimTrackerDriver(TrackerDriver):
    def __init__(self, config: SimTrackerDriverConfig, context: DriverContext) -> None:
        self.link = LinkHealth()
        self.rate_hz = config.rate_hz
        self._handle = _simulation(context).add_tracker(config)
        self._reader = LatestReader(self._handle.frames, self.link)

    async def connect(self) -> None:
        self.link.set(LinkState.CONNECTED)

    async def close(self) -> None:
        self.link.set(LinkState.DISCONNECTED)

    async def next_frame(self) -> TrackerFrame:
        frame = await self._reader.next()
        self.link.received += 1
        return frame

    def frame_waiting(self) -> bool:
        return self._reader.waiting()


class SimAmplifierDriver(CoilAmplifierDriver):
    """A current-mode amplifier on an R-L coil, integrated lazily whenever it is read.

    The setpoint ramps towards the target at ``slew_a_s``; a proportional-integral current loop
    drives the coil voltage (±``supply_v``) so that ``L dI/dt = V − R I``. Not modelled: I²t,
    temperature, faults, the CiA 402 state machine (the amplifier simulator adds them).
    """

    supply_v = 90.0
    loop_bandwidth_hz = 500.0

    def __init__(self, config: SimAmplifierDriverConfig, context: DriverContext | None = None) -> None:
        self.link = LinkHealth()
        self.R = config.resistance_ohm
        self.L = config.inductance_h
        self.slew = config.slew_a_s
        self._target = 0.0
        self._setpoint = 0.0
        self._current = 0.0
        self._integral = 0.0
        self._t = time.monotonic()

    async def connect(self) -> None:
        self._t = time.monotonic()
        self.link.set(LinkState.CONNECTED)

    async def close(self) -> None:
        """Ramp to 0 A and wait (bounded) until the coil carries it, as the CiA 402 driver does."""
        self.ramp_to_zero()
        deadline = time.monotonic() + abs(self._setpoint) / self.slew + 1.0
        while abs(self.status().current_a) > 0.02 and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        self.link.set(LinkState.DISCONNECTED)

    def _advance(self) -> None:
        now = time.monotonic()
        elapsed, self._t = now - self._t, now
        h = 1e-4
        kp = 2 * math.pi * self.loop_bandwidth_hz * self.L
        ki = kp * self.R / self.L
        for _ in range(min(int(elapsed / h) + 1, 20_000)):
            delta = self._target - self._setpoint
            self._setpoint += max(-self.slew * h, min(self.slew * h, delta))
            error = self._setpoint - self._current
            voltage = max(-self.supply_v, min(self.supply_v, kp * error + ki * self._integral))
            if abs(voltage) < self.supply_v:
                self._integral += error * h
            self._current += h * (voltage - self.R * self._current) / self.L

    def set_current(self, amps: float) -> None:
        self._advance()
        self._target = float(amps)

    def ramp_to_zero(self) -> None:
        self.set_current(0.0)

    def status(self) -> AmplifierStatus:
        self._advance()
        return AmplifierStatus(current_a=self._current, target_current_a=self._target, enabled=True)


class SimInsertionDevice(InsertionDeviceDriver):
    """The CID as a servo that moves towards its target length at the commanded speed.

    Not modelled: the servo's own position loop, backlash, slip of the catheter in the rollers.
    """

    def __init__(self, config: SimCIDDriverConfig, context: DriverContext | None = None) -> None:
        self.link = LinkHealth()
        self.max_speed = config.max_speed_mm_s * 1e-3
        self._length = 0.0
        self._target = 0.0
        self._speed = 0.0
        self._t = time.monotonic()

    async def connect(self) -> None:
        self._t = time.monotonic()
        self.link.set(LinkState.CONNECTED)

    async def close(self) -> None:
        self.stop()
        self.link.set(LinkState.DISCONNECTED)

    def _advance(self) -> None:
        now = time.monotonic()
        step = self._speed * (now - self._t)
        self._t = now
        delta = self._target - self._length
        self._length += max(-step, min(step, delta))

    def move_to(self, length_m: float, speed_m_s: float) -> None:
        self._advance()
        self._target = float(length_m)
        self._speed = min(abs(float(speed_m_s)), self.max_speed)

    def stop(self) -> None:
        self._advance()
        self._target = self._length

    def status(self) -> InsertionStatus:
        self._advance()
        return InsertionStatus(self._length, self._target, abs(self._target - self._length) > 1e-9)

    def reboot(self) -> None:
        self.stop()  # nothing latches in this model: a reboot only stops it
