"""One arm: its state machine, its target, and its control task paced by the robot's state stream.

One received state → one planner step → one command (DESIGN.md): no sleeping loop races the
robot. The API's commands are methods called on the event loop's thread, validated before they
change anything; they take effect at once (a stop is sent to the driver immediately, not at the
next cycle) and every transition is an event with a reason (SPEC §8).

States (API.md): idle, moving, reached, standby, emergency_standby, stalled, estop, fault.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from drivers.base import ArmDriver, ArmSample, LinkState
from planner.ik import seeds_for, solve_from_seed
from planner.kinematics import ArmKinematics
from planner.limits import JointLimits
from planner.se3 import matrix_to_rotvec, transform_from_rotvec
from planner.step import FreeSpaceGains, ProgressMonitor, StepResult, Target, free_space_step

from .config import ArmConfig, PlannerConfig
from .events import EventLog
from .health import Health


class ArmState(StrEnum):
    IDLE = "idle"
    MOVING = "moving"
    REACHED = "reached"
    STANDBY = "standby"
    EMERGENCY_STANDBY = "emergency_standby"
    STALLED = "stalled"
    ESTOP = "estop"
    FAULT = "fault"


# States in which the arm follows its target; in every other state it is commanded to stand still.
TRACKING_STATES = frozenset({ArmState.MOVING, ArmState.REACHED})


class CommandRefused(Exception):
    """The arm's state does not allow this command (HTTP 409)."""


@dataclass(frozen=True)
class TargetRequest:
    """The target as the client gave it, for echoing back in the API's units."""

    position_mm: tuple[float, float, float]
    rotvec_rad: tuple[float, float, float]
    max_speed_mm_s: float | None
    accepted_ns: int

    def as_dict(self) -> dict:
        return {"position_mm": list(self.position_mm), "rotvec_rad": list(self.rotvec_rad),
                "max_speed_mm_s": self.max_speed_mm_s}


class LoopStats:
    """Pacing of the control loop over a sliding window, for diagnostics and the benchmarks.

    A *deadline miss* is a robot state that got no command of its own: it was overwritten by the
    next state before the loop read it (the driver counts those), or it arrived more than 1.5
    periods after the previous one.
    """

    WINDOW = 32_768  # cycles kept: 65 s at 500 Hz

    def __init__(self, nominal_period_s: float) -> None:
        self.nominal_ns = int(nominal_period_s * 1e9)
        self.reset()

    def reset(self) -> None:
        self.cycles = 0
        self.late = 0
        self.max_step_ns = 0
        self.last_step_ns = 0
        self.last_period_ns = 0
        self._periods = np.zeros(self.WINDOW, dtype=np.int64)
        self._steps = np.zeros(self.WINDOW, dtype=np.int64)

    def record(self, period_ns: int, step_ns: int) -> None:
        i = self.cycles % self.WINDOW
        self._periods[i] = period_ns
        self._steps[i] = step_ns
        self.cycles += 1
        self.last_period_ns = period_ns
        self.last_step_ns = step_ns
        self.max_step_ns = max(self.max_step_ns, step_ns)
        if period_ns > 1.5 * self.nominal_ns:
            self.late += 1

    def summary(self) -> dict:
        n = min(self.cycles, self.WINDOW)
        periods = self._periods[:n][self._periods[:n] > 0] / 1e6
        steps = self._steps[:n] / 1e3

        def pct(values: np.ndarray, q: float) -> float | None:
            return None if values.size == 0 else round(float(np.percentile(values, q)), 4)

        return {"cycles": self.cycles, "window": int(n), "late_periods": self.late,
                "nominal_period_ms": self.nominal_ns / 1e6,
                "period_ms": {"p50": pct(periods, 50), "p99": pct(periods, 99), "max": pct(periods, 100)},
                "step_us": {"p50": pct(steps, 50), "p99": pct(steps, 99), "max": pct(steps, 100)}}


def pose_transform(position_mm: tuple[float, ...], rotvec_rad: tuple[float, ...]) -> np.ndarray:
    return transform_from_rotvec(np.asarray(position_mm, dtype=float) * 1e-3, np.asarray(rotvec_rad, dtype=float))


class Arm:
    def __init__(self, name: str, config: ArmConfig, planner: PlannerConfig, driver: ArmDriver,
                 events: EventLog, health: Health) -> None:
        self.name = name
        self.config = config
        self.driver = driver
        self.events = events
        self.health = health
        self.component = f"arm:{name}"
        self.dt = 1.0 / config.control_rate_hz
        base = pose_transform(config.base.position_mm, config.base.rotvec_rad)
        tool = pose_transform(config.tool.offset_mm, config.tool.rotvec_rad)
        lower = np.array(config.joint_lower_limits_rad)
        upper = np.array(config.joint_upper_limits_rad)
        self.kin = ArmKinematics(config.model, base, tool, lower, upper)
        self.limits = JointLimits(np.array(config.joint_velocity_limits_rad_s),
                                  np.array(config.joint_acceleration_limits_rad_s2), lower, upper)
        self.gains = FreeSpaceGains(
            K_a=planner.attraction_speed_mm_s * 1e-3,
            r_g=planner.goal_radius_mm * 1e-3,
            K_omega=planner.orientation_gain_1_s,
            omega_max=planner.max_angular_speed_rad_s,
            v_tcp_max=planner.max_tcp_speed_mm_s * 1e-3,
            sigma_0=planner.singular_value_threshold,
            lambda_max=planner.max_damping,
            reached_position=planner.reached_tolerance_mm * 1e-3,
            reached_angle=np.deg2rad(planner.reached_tolerance_deg),
        )
        self.leave_reached = planner.leave_reached_mm * 1e-3
        self.progress = ProgressMonitor(planner.stall_time_s, planner.stall_progress_mm * 1e-3)
        self.stop_acceleration = config.stop_acceleration_rad_s2
        self.max_acceleration = float(np.max(config.joint_acceleration_limits_rad_s2))
        self.state = ArmState.IDLE
        self.reason = "started"
        self.target: Target | None = None
        self.target_request: TargetRequest | None = None
        self.sample: ArmSample | None = None
        self.qd_command = np.zeros(6)
        self.last_step: StepResult | None = None
        self.stats = LoopStats(self.dt)
        self.silence_s = max(0.1, 20 * self.dt)
        self.kin.update(np.array(config.initial_q_rad))
        health.register(self.component, max_silence_s=max(0.5, 50 * self.dt))

    # ---- state machine ------------------------------------------------------------------------

    def _transition(self, state: ArmState, reason: str, level: int = logging.INFO) -> None:
        if state == self.state and reason == self.reason:
            return
        previous = self.state
        self.state = state
        self.reason = reason
        self.events.emit(self.component, "transition", f"{self.name}: {previous} → {state} ({reason})", level,
                         arm=self.name, previous=str(previous), state=str(state), reason=reason)

    def _refuse_in(self, command: str, *states: ArmState) -> None:
        if self.state in states:
            raise CommandRefused(f"arm {self.name} is in state {self.state} ({self.reason}): {command} refused")

    def _halt(self) -> None:
        self.driver.stop(self.stop_acceleration)

    # ---- commands (API) -----------------------------------------------------------------------

    def check_target_allowed(self) -> None:
        self._refuse_in("target", ArmState.ESTOP, ArmState.FAULT, ArmState.EMERGENCY_STANDBY)

    async def solve_reachability(self, p_g: np.ndarray, R_g: np.ndarray) -> np.ndarray | None:
        """IK from the current configuration, then the standard seeds; yields between seeds so the
        control loops keep their deadlines while a hard target is being checked."""
        current = self.sample.q if self.sample is not None else self.kin.q
        for seed in seeds_for(current):
            q = solve_from_seed(self.kin, p_g, R_g, seed)
            if q is not None:
                return q
            await asyncio.sleep(0)
        return None

    def set_target(self, p_g: np.ndarray, R_g: np.ndarray, max_speed: float | None) -> None:
        """Accept a validated, reachable target and start moving towards it."""
        self.check_target_allowed()
        self.target = Target(np.asarray(p_g, dtype=float), np.asarray(R_g, dtype=float), max_speed)
        self.target_request = TargetRequest(
            tuple((self.target.p_g * 1e3).round(3).tolist()),
            tuple(matrix_to_rotvec(self.target.R_g).round(6).tolist()),
            None if max_speed is None else max_speed * 1e3,
            time.monotonic_ns(),
        )
        self._start_motion("new target")

    def _start_motion(self, reason: str) -> None:
        self.progress.reset(time.monotonic())
        if self.sample is not None:
            self.qd_command = self.sample.qd.copy()
        self._transition(ArmState.MOVING, reason)

    def standby(self, reason: str = "standby requested") -> None:
        self._refuse_in("standby", ArmState.ESTOP, ArmState.FAULT)
        self._halt()
        self._transition(ArmState.STANDBY, reason)

    def resume(self) -> None:
        if self.state not in (ArmState.STANDBY, ArmState.STALLED):
            raise CommandRefused(f"arm {self.name} is in state {self.state} ({self.reason}): "
                                 "resume needs standby or stalled")
        if self.target is None:
            self._transition(ArmState.IDLE, "resumed without a target")
            return
        self._start_motion("resumed")

    def estop(self, reason: str) -> None:
        self._halt()
        if self.state != ArmState.FAULT:
            self._transition(ArmState.ESTOP, reason, logging.WARNING)

    def reset_estop(self) -> None:
        if self.state == ArmState.ESTOP:
            self._transition(ArmState.STANDBY, "estop reset: waiting for a target or resume")

    def fault(self, reason: str) -> None:
        self._halt()
        self._transition(ArmState.FAULT, reason, logging.ERROR)

    # ---- control ------------------------------------------------------------------------------

    async def run(self) -> None:
        """The control task: one robot state → one step → one command, until cancelled."""
        while True:
            try:
                async with asyncio.timeout(self.silence_s):
                    sample = await self.driver.next_sample()
            except TimeoutError:
                self.health.beat(self.component)
                self._on_silence()
                continue
            self.health.beat(self.component)
            self.on_sample(sample)

    def _on_silence(self) -> None:
        if self.driver.link.set(LinkState.LOST, f"no state for {self.silence_s * 1e3:.0f} ms"):
            self.events.emit(self.component, "link", f"{self.name}: robot state stream silent", logging.WARNING)
        if self.state in TRACKING_STATES:
            self._halt()
            self._transition(ArmState.STANDBY, "link lost", logging.WARNING)

    def on_sample(self, sample: ArmSample) -> None:
        """Step the controller for one robot state and send the command (synchronous, no I/O wait)."""
        started = time.perf_counter_ns()
        period = sample.arrival_ns - self.sample.arrival_ns if self.sample is not None else 0
        if self.driver.link.state != LinkState.CONNECTED and self.driver.link.set(LinkState.CONNECTED):
            self.events.emit(self.component, "link", f"{self.name}: robot state stream back")
        self.sample = sample
        self.kin.update(sample.q)
        if sample.protective_stop and self.state not in (ArmState.FAULT, ArmState.ESTOP):
            self.fault("protective stop reported by the robot")
        if self.state in TRACKING_STATES and self.target is not None:
            self._track(sample)
        else:
            self.qd_command = sample.qd.copy()
            self._halt()
        self.stats.record(period, time.perf_counter_ns() - started)

    def _track(self, sample: ArmSample) -> None:
        assert self.target is not None
        result = free_space_step(self.kin, self.target, self.qd_command, self.dt, self.limits, self.gains)
        self.last_step = result
        if not np.all(np.isfinite(result.qd)):
            self.fault("planner returned a non-finite joint velocity")
            return
        if self.state == ArmState.MOVING:
            if result.reached:
                self._transition(ArmState.REACHED, "within tolerance of the target")
            elif self.progress.update(time.monotonic(), result.position_error, result.angle_error):
                self._halt()
                self.qd_command = sample.qd.copy()
                self._transition(ArmState.STALLED, f"no progress for {self.progress.stall_time:g} s",
                                 logging.WARNING)
                return
        elif result.position_error > self.leave_reached:
            self._start_motion("pushed off the target")
        self.qd_command = result.qd
        self.driver.command_velocity(result.qd, self.max_acceleration)

    # ---- views --------------------------------------------------------------------------------

    def as_dict(self) -> dict:
        pose = self.kin.tcp_pose()
        q = self.kin.q
        qd = self.sample.qd if self.sample is not None else np.zeros(6)
        return {
            "name": self.name,
            "model": self.config.model,
            "tool": self.config.tool.kind,
            "state": str(self.state),
            "reason": self.reason,
            "q_rad": q.round(6).tolist(),
            "qd_rad_s": qd.round(6).tolist(),
            "tcp": {"position_mm": (pose[:3, 3] * 1e3).round(3).tolist(),
                    "rotvec_rad": matrix_to_rotvec(pose[:3, :3]).round(6).tolist()},
            "target": None if self.target_request is None else self.target_request.as_dict(),
            "min_distance_mm": None,
            "control_rate_hz": self.config.control_rate_hz,
            "link": self.driver.link.as_dict(),
        }

    def telemetry(self) -> dict:
        out = self.as_dict()
        step = self.last_step
        out["links_mm"] = (self.kin.chain_points() * 1e3).round(2).tolist()
        out["base_mm"] = list(self.config.base.position_mm)
        out["planner"] = None if step is None else {
            "v_a_mm_s": (step.v_a * 1e3).round(3).tolist(),
            "v_e_mm_s": (step.v_e * 1e3).round(3).tolist(),
            "omega_rad_s": step.omega.round(5).tolist(),
            "qd_cmd_rad_s": step.qd.round(5).tolist(),
            "position_error_mm": round(step.position_error * 1e3, 3),
            "angle_error_deg": round(float(np.rad2deg(step.angle_error)), 4),
            "sigma_min": round(step.sigma_min, 5),
            "damping": round(step.damping, 5),
        }
        out["loop"] = {"cycles": self.stats.cycles, "skipped_samples": self.driver.link.skipped,
                       "late_periods": self.stats.late,
                       "last_step_us": round(self.stats.last_step_ns / 1e3, 1),
                       "max_step_us": round(self.stats.max_step_ns / 1e3, 1),
                       "last_period_ms": round(self.stats.last_period_ns / 1e6, 3)}
        return out
