"""One arm: its state machine, its target, and its cycle, one per robot state.

One received state → one step → one command: no sleeping loop races the robot. The loop that
feeds it states, wherever it runs, is :mod:`armm_server.arms.runtime`'s. The
step itself is a pure function of the cycle's inputs (planner/cycle.py: the compiled step, or the
Python reference); this module builds its input from the robot's state, the obstacles the room
hands it and the state machine's phase, and acts on its output: the command, the transitions it
calls for (the hand within the separation distance, a lost obstacle near the arm, the target
reached, no progress), the statistics. The API's commands are methods called on the event loop's
thread, validated before they change anything; they take effect at once (a stop is sent to the
driver immediately, not at the next cycle) and every transition is an event with a reason.

States (docs/api.md): idle, moving, reached, standby, emergency_standby, stalled, estop, fault.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from drivers.base import ArmDriver, ArmSample, ArmSpec
from planner.arm_geometry import ToolShape, coil_tool, probe_tool, ur_capsules
from planner.avoidance import AvoidanceGains
from planner.cycle import (
    HOLD,
    KEY,
    NO_ROWS,
    PLACE,
    RETREAT,
    TRACK,
    ArmDescription,
    CycleInput,
    CycleOutput,
    Step,
    make_cycle,
)
from planner.distance import ArmCollisionModel
from planner.kinematics import ArmKinematics
from planner.limits import JointLimits
from planner.se3 import matrix_to_rotvec, transform_from_rotvec
from planner.step import FreeSpaceGains, ProgressMonitor, Target

from .config import ArmConfig, ArmmConfig, HandConfig, PlannerConfig
from .events import EventSink
from .histogram import LATENCY_BOUNDS_S, PERIOD_BOUNDS_S, STEP_BOUNDS_S, Histogram
from .safety import SeparationDistance, protective_separation

# How far inside the robot's joint limits the planner stops a joint (rad)
JOINT_LIMIT_MARGIN_RAD = 0.01
# the target of a step that has none (every field of an input is given: the defaults' factories cost)
_NO_GOAL, _NO_TURN = np.zeros(3), np.eye(3)


@dataclass(slots=True)
class Surroundings:
    """What an arm's step needs of the rest of the room, handed to it each cycle by whoever runs
    the loop: the world's obstacles as the step's rows (without what this arm carries) and their
    names, the other arm's parts as rows, the tracker frame they come from (its arrival,
    monotonic ns) and the robot state of the other arm its parts were placed from."""

    obstacles: np.ndarray = field(default_factory=lambda: NO_ROWS)
    names: tuple[str, ...] = ()
    others: np.ndarray = field(default_factory=lambda: NO_ROWS)
    other_names: tuple[str, ...] = ()
    other: str | None = None  # the other arm's name
    world_stamp_ns: int = 0
    other_stamp_ns: int = 0
    other_honours_rows: bool = False

    def name_of(self, row: int) -> str:
        """The name of a row of the step's input (the world's, then the other arm's parts)."""
        n = len(self.names)
        return self.names[row] if row < n else self.other_names[row - n]


ObstacleSource = Callable[["Arm"], Surroundings]
NOTHING_AROUND = Surroundings()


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
    """The arm's state, or its holder, does not allow this command (HTTP 409)."""

    def __init__(self, message: str, state: str | None = None, holder: str | None = None) -> None:
        super().__init__(message)
        self.state = state
        self.holder = holder


# Who moves an arm when nobody holds it: the operator at a console (one identity until access
# control tells operators apart). Services hold an arm by name for as long as they move it.
OPERATOR = "operator"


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

    A *deadline miss* is a robot state with no fresh command before the next state: it was
    overwritten by the next before the loop read it (the driver counts those, ``skipped``), or its
    command went out after the next had arrived (``answered_late``). Beside them, two counts that
    are not the loop's doing: ``late`` periods (a state more than 1.5 nominal periods after the
    previous one, by arrival) and ``robot_missed_periods`` (controller periods, by the robot's own
    clock, for which no state arrived at all: a simulator, a controller or a link that fell
    behind; no state, nothing to answer).
    """

    WINDOW = 32_768  # cycles kept: 65 s at 500 Hz

    def __init__(self, nominal_period_s: float) -> None:
        self.nominal_ns = int(nominal_period_s * 1e9)
        self.reset()

    def reset(self) -> None:
        self.cycles = 0
        self.late = 0
        self.answered_late = 0
        self.robot_missed_periods = 0
        self.max_step_ns = 0
        self.last_step_ns = 0
        self.last_period_ns = 0
        self._periods = np.zeros(self.WINDOW, dtype=np.int64)
        self._steps = np.zeros(self.WINDOW, dtype=np.int64)
        # since the last reset, for /metrics: the period, the step, tracker frame → command
        self.period_histogram = Histogram(PERIOD_BOUNDS_S)
        self.step_histogram = Histogram(STEP_BOUNDS_S)
        self.latency_histogram = Histogram(LATENCY_BOUNDS_S)

    def record(self, period_ns: int, step_ns: int) -> None:
        i = self.cycles % self.WINDOW
        self._periods[i] = period_ns
        self._steps[i] = step_ns
        self.cycles += 1
        self.last_period_ns = period_ns
        self.last_step_ns = step_ns
        self.max_step_ns = max(self.max_step_ns, step_ns)
        if period_ns > 0:  # the first cycle has no period
            self.period_histogram.record(period_ns * 1e-9)
        self.step_histogram.record(step_ns * 1e-9)
        if period_ns > 1.5 * self.nominal_ns:
            self.late += 1

    def summary(self) -> dict:
        n = min(self.cycles, self.WINDOW)
        periods = self._periods[:n][self._periods[:n] > 0] / 1e6
        steps = self._steps[:n] / 1e3

        def pct(values: np.ndarray, q: float) -> float | None:
            return None if values.size == 0 else round(float(np.percentile(values, q)), 4)

        return {"cycles": self.cycles, "window": int(n), "late_periods": self.late,
                "answered_late": self.answered_late, "robot_missed_periods": self.robot_missed_periods,
                "nominal_period_ms": self.nominal_ns / 1e6,
                "period_ms": {"p50": pct(periods, 50), "p99": pct(periods, 99), "max": pct(periods, 100)},
                "step_us": {"p50": pct(steps, 50), "p99": pct(steps, 99), "max": pct(steps, 100)},
                "histograms": {"period_s": self.period_histogram.as_dict(), "step_s": self.step_histogram.as_dict(),
                               "frame_to_command_s": self.latency_histogram.as_dict()}}




def pose_transform(position_mm: tuple[float, ...], rotvec_rad: tuple[float, ...]) -> np.ndarray:
    return transform_from_rotvec(np.asarray(position_mm, dtype=float) * 1e-3, np.asarray(rotvec_rad, dtype=float))


def build_kinematics(config: ArmConfig) -> ArmKinematics:
    base = pose_transform(config.base.position_mm, config.base.rotvec_rad)
    tool = pose_transform(config.tool.offset_mm, config.tool.rotvec_rad)
    return ArmKinematics(config.model, base, tool, np.array(config.joint_lower_limits_rad),
                         np.array(config.joint_upper_limits_rad))


def tool_shape(config: ArmConfig) -> ToolShape | None:
    """The arm's tool as the planner's parts take it: the coil's cylinder, the probe's box, or none."""
    if config.tool.kind == "coil":
        return coil_tool(config.tool.radius_mm * 1e-3, max(config.tool.offset_mm[2], 1.0) * 1e-3)
    if config.tool.kind == "us_probe":
        return probe_tool(np.array(config.tool.size_mm) * 1e-3)
    return None


def build_collision_model(config: ArmConfig, kin: ArmKinematics | None = None) -> ArmCollisionModel:
    """The arm's convex parts: link capsules and its tool (also built, as a replica, by the other
    arm, which takes their placements from what this arm publishes)."""
    kin = kin or build_kinematics(config)
    flange = kin.model.frames[kin.model.getFrameId("flange")].placement.homogeneous
    return ArmCollisionModel(ur_capsules(config.model), tool_shape(config), flange)


def arm_spec(config: ArmmConfig, name: str) -> ArmSpec:
    """What the arm's driver needs of the daemon's configuration."""
    c = config.arms[name]
    return ArmSpec(
        name=name, model=c.model, control_rate_hz=float(c.control_rate_hz),
        initial_q=tuple(c.initial_q_rad),
        base=tuple(map(tuple, pose_transform(c.base.position_mm, c.base.rotvec_rad).tolist())),
        tool=tuple(map(tuple, pose_transform(c.tool.offset_mm, c.tool.rotvec_rad).tolist())),
        acceleration_limits=tuple(c.joint_acceleration_limits_rad_s2),
        tool_body=c.tool.body,
    )


def planner_terms(config: ArmConfig, planner: PlannerConfig) -> tuple[JointLimits, FreeSpaceGains, AvoidanceGains]:
    """An arm's joint limits and planner gains from its configuration (SI units)."""
    lower = np.array(config.joint_lower_limits_rad)
    upper = np.array(config.joint_upper_limits_rad)
    # The planner stops a joint JOINT_LIMIT_MARGIN_RAD inside the robot's limits: a joint
    # braked onto its limit converges on it, and the robot protective-stops at the limit itself.
    limits = JointLimits(np.array(config.joint_velocity_limits_rad_s),
                         np.array(config.joint_acceleration_limits_rad_s2),
                         lower + JOINT_LIMIT_MARGIN_RAD, upper - JOINT_LIMIT_MARGIN_RAD)
    gains = FreeSpaceGains(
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
    avoid = AvoidanceGains(
        r_c=planner.critical_radius_mm * 1e-3, K_n=planner.repulsion_normal_mm_s * 1e-3,
        K_t=planner.repulsion_tangent_mm_s * 1e-3, r1=planner.inner_margin_mm * 1e-3,
        r2=planner.outer_margin_mm * 1e-3, rows_within=planner.damper_range_mm * 1e-3,
        v_approach_max=planner.max_approach_speed_mm_s * 1e-3, v_recover=planner.recovery_speed_mm_s * 1e-3,
        qp_solver=planner.qp_solver)
    return limits, gains, avoid


def arm_description(config: ArmConfig, planner: PlannerConfig) -> ArmDescription:
    """Everything an arm's step takes that never changes, from its configuration (the loop and an
    offline re-run of its recorded cycles, armm_server/services/rerun.py, both build it so)."""
    limits, gains, avoid = planner_terms(config, planner)
    return ArmDescription(config.model, pose_transform(config.base.position_mm, config.base.rotvec_rad),
                          pose_transform(config.tool.offset_mm, config.tool.rotvec_rad),
                          np.array(config.joint_lower_limits_rad), np.array(config.joint_upper_limits_rad),
                          tuple(ur_capsules(config.model)), tool_shape(config), limits, gains, avoid)


def arm_cycle(config: ArmConfig, planner: PlannerConfig) -> Step:
    """The arm's step as the configuration chooses it (``planner.backend``)."""
    return make_cycle(arm_description(config, planner), planner.backend, planner.distance_backend)


class Arm:
    def __init__(self, name: str, config: ArmConfig, planner: PlannerConfig, driver: ArmDriver,
                 events: EventSink, hand: HandConfig | None = None,
                 tracker_rate_hz: float = 120.0) -> None:
        self.name = name
        self.config = config
        self.driver = driver
        self.events = events
        self.component = f"arm:{name}"
        self.dt = 1.0 / config.control_rate_hz
        self.step_dt = self.dt  # the period this step's acceleration bound covers (see _held_for)
        self.hold_s, self.slowing_s = self.dt, self.dt  # what this step's command is in for (see _held_for)
        self._kin = build_kinematics(config)  # for IK and the views; the step has its own
        self.limits, self.gains, self.avoid = planner_terms(config, planner)
        self.collision = build_collision_model(config, self._kin)  # the parts' shapes (their placements: self.out)
        self.stepper = arm_cycle(config, planner)
        self.obstacle_source: ObstacleSource = lambda arm: NOTHING_AROUND
        self.surroundings = NOTHING_AROUND
        # this cycle's command came from the planner and keeps its damper rows (see ObstacleInput.reciprocal)
        self.honours_rows = False
        self.stream_silent = False  # this task found the state stream silent and has not seen it back
        self.qp_failures = 0
        self._qp_failing = False
        self.hand = hand or HandConfig()
        self.tracker_period = 1.0 / tracker_rate_hz
        self._latencies = np.zeros(1024)
        self._latency_count = 0
        self._world_stamp_ns = 0  # arrival of the frame the last command was computed from
        self.latency_s = 0.0  # the damper rows' latency (frame → command), refreshed from the measured one
        self.separation: SeparationDistance = protective_separation(
            self.hand, self.tracker_period + 0.01 + self.dt, self.gains.v_tcp_max)
        self.hand_distance = float("inf")
        self._hand_clear_since: float | None = None
        self._before_emergency = ArmState.IDLE
        self.leave_reached = planner.leave_reached_mm * 1e-3
        self.progress = ProgressMonitor(planner.stall_time_s, planner.stall_progress_mm * 1e-3)
        self.stop_acceleration = config.stop_acceleration_rad_s2
        self.max_acceleration = float(np.max(config.joint_acceleration_limits_rad_s2))
        self.state = ArmState.IDLE
        self.reason = "started"
        self.owner: str | None = None  # a service holding the arm: only it may move the arm
        self.owner_purpose = ""
        self.target_seq = 0  # counts accepted targets: a service knows whether the target is still its own
        self.on_transition: Callable[[], None] | None = None  # the handle's wake-up for waiters
        self.on_stepped: Callable[[ArmSample], None] | None = None  # after each cycle's command
        self.target: Target | None = None
        self.target_request: TargetRequest | None = None
        self.sample: ArmSample | None = None
        self.qd_command = np.zeros(6)
        self.stats = LoopStats(self.dt)
        self.min_clearance_m = float("inf")  # the nearest any pair came, since the statistics were reset
        self.silence_s = max(0.1, 20 * self.dt)
        # The turn memory (the one thing a step hands the next) by key, and the keys it is indexed by.
        self._turn_keys: tuple[str, ...] = ()
        self._turn_names: tuple[str, ...] | None = None  # the names the keys were last built from (by identity)
        self._turn_other: str | None = None
        self.turns = np.zeros(0, dtype=np.int8)
        q0 = np.array(config.initial_q_rad)
        # This cycle's step: what it was given and what it answered (a recording keeps both).
        self.input = CycleInput(PLACE, q0, np.zeros(6), 0, self.dt, self.dt, self.dt, np.zeros(6), 0.0)
        self.out: CycleOutput = self.stepper.step(self.input)
        self.last_result: CycleOutput | None = None  # the last cycle that planned a command (TRACK, RETREAT)
        self.part_velocities = self.out.part_velocities  # of the part centres, m/s

    @property
    def kin(self) -> ArmKinematics:
        """The arm's kinematics at its latest measured joints (for IK and poses; not the step's)."""
        q = self.sample.q if self.sample is not None else self.input.q
        if not np.array_equal(self._kin.q, q):
            self._kin.update(q)
        return self._kin

    # ---- state machine ------------------------------------------------------------------------

    def _transition(self, state: ArmState, reason: str, level: int = logging.INFO) -> None:
        if state == self.state and reason == self.reason:
            return
        previous = self.state
        self.state = state
        self.reason = reason
        self.events.emit(self.component, "transition", f"{self.name}: {previous} → {state} ({reason})", level,
                         arm=self.name, previous=str(previous), state=str(state), reason=reason)
        if self.on_transition is not None:
            self.on_transition()

    def _refuse_in(self, command: str, *states: ArmState) -> None:
        if self.state in states:
            raise CommandRefused(f"arm {self.name} is in state {self.state} ({self.reason}): {command} refused",
                                 state=str(self.state))

    # ---- who moves the arm --------------------------------------------------------------------

    def _refuse_unless_holder(self, command: str, requester: str) -> None:
        if self.owner is not None and requester != self.owner:
            raise CommandRefused(
                f"arm {self.name} is held by {self.owner} ({self.owner_purpose}): {command} from {requester} "
                f"refused; wait until {self.owner} is done, cancel it, or POST /api/v1/arms/{self.name}/standby "
                "(which ends its run)", state=str(self.state), holder=self.owner)

    def acquire(self, owner: str, purpose: str) -> None:
        """``owner`` (a service) alone moves the arm until it releases it; an estop releases every hold."""
        self._refuse_unless_holder("hold", owner)
        self._refuse_in("hold", ArmState.ESTOP, ArmState.FAULT, ArmState.EMERGENCY_STANDBY)
        if self.owner != owner:
            self.owner, self.owner_purpose = owner, purpose
            self.events.emit(self.component, "owner", f"{self.name}: held by {owner} ({purpose})", owner=owner)

    def release(self, owner: str) -> None:
        if self.owner == owner:
            self.owner, self.owner_purpose = None, ""
            self.events.emit(self.component, "owner", f"{self.name}: released by {owner}", owner=owner)

    def _release_all(self, reason: str) -> None:
        if self.owner is not None:
            owner, self.owner, self.owner_purpose = self.owner, None, ""
            self.events.emit(self.component, "owner", f"{self.name}: hold of {owner} ended ({reason})", owner=owner)

    def _halt(self) -> None:
        self.honours_rows = False
        self.driver.stop(self.stop_acceleration)

    # ---- commands (API) -----------------------------------------------------------------------

    def check_target_allowed(self, requester: str = OPERATOR) -> None:
        self._refuse_unless_holder("target", requester)
        self._refuse_in("target", ArmState.ESTOP, ArmState.FAULT, ArmState.EMERGENCY_STANDBY)

    def set_target(self, p_g: np.ndarray, R_g: np.ndarray, max_speed: float | None,
                   requester: str = OPERATOR) -> int:
        """Accept a validated, reachable target and start moving towards it; returns its number."""
        self.check_target_allowed(requester)
        self.target_seq += 1
        self.target = Target(np.asarray(p_g, dtype=float), np.asarray(R_g, dtype=float), max_speed)
        self.target_request = TargetRequest(
            tuple((self.target.p_g * 1e3).round(3).tolist()),
            tuple(matrix_to_rotvec(self.target.R_g).round(6).tolist()),
            None if max_speed is None else max_speed * 1e3,
            time.monotonic_ns(),
        )
        self._start_motion("new target")
        return self.target_seq

    def _start_motion(self, reason: str) -> None:
        self.progress.reset(time.monotonic())
        if self.sample is not None:
            self.qd_command = self.sample.qd.copy()
        self._transition(ArmState.MOVING, reason)

    def standby(self, reason: str = "standby requested") -> None:
        self._refuse_in("standby", ArmState.ESTOP, ArmState.FAULT)
        self._halt()
        self._transition(ArmState.STANDBY, reason)

    def resume(self, requester: str = OPERATOR) -> None:
        self._refuse_unless_holder("resume", requester)
        if self.state == ArmState.EMERGENCY_STANDBY:
            if not self._hand_is_clear():
                raise CommandRefused(f"arm {self.name} is in state {self.state}: the hand is "
                                     f"{self.hand_distance * 1e3:.0f} mm away, inside "
                                     f"{(self.separation.total_m + self.hand.hysteresis_mm * 1e-3) * 1e3:.0f} mm",
                                     state=str(self.state))
            self._leave_emergency("resumed, hand clear")
            return
        if self.state not in (ArmState.STANDBY, ArmState.STALLED):
            raise CommandRefused(f"arm {self.name} is in state {self.state} ({self.reason}): "
                                 "resume needs standby, stalled or emergency_standby", state=str(self.state))
        if self.target is None:
            self._transition(ArmState.IDLE, "resumed without a target")
            return
        self._start_motion("resumed")

    def estop(self, reason: str) -> None:
        """Overrides every holder: the arm stops, and whoever held it holds it no more."""
        self._halt()
        self._release_all("estop")
        if self.state != ArmState.FAULT:
            self._transition(ArmState.ESTOP, reason, logging.WARNING)

    def reset_estop(self) -> None:
        if self.state == ArmState.ESTOP:
            self._transition(ArmState.STANDBY, "estop reset: waiting for a target or resume")

    def fault(self, reason: str) -> None:
        self._halt()
        self._release_all("fault")
        self._transition(ArmState.FAULT, reason, logging.ERROR)

    # ---- control ------------------------------------------------------------------------------

    def on_silence(self) -> None:
        """The loop found the stream silent: the arm says so itself (an event, ``stream_silent``);
        the link state is the driver's alone to write."""
        if not self.stream_silent:
            self.stream_silent = True
            self.events.emit(self.component, "link", f"{self.name}: robot state stream silent for "
                             f"{self.silence_s * 1e3:.0f} ms", logging.WARNING)
        if self.state in TRACKING_STATES:
            self._halt()
            self._transition(ArmState.STANDBY, "link lost", logging.WARNING)


    def on_sample(self, sample: ArmSample) -> None:
        """Step the controller for one robot state and send the command (synchronous, no I/O wait)."""
        started = time.perf_counter_ns()
        period = sample.arrival_ns - self.sample.arrival_ns if self.sample is not None else 0
        self._held_for(sample)
        if self.stream_silent:  # the stream this task found silent is back
            self.stream_silent = False
            self.events.emit(self.component, "link", f"{self.name}: robot state stream back")
        self.sample = sample
        if sample.protective_stop and self.state not in (ArmState.FAULT, ArmState.ESTOP):
            self.fault("protective stop reported by the robot")
        if not sample.controllable and self.state in TRACKING_STATES:
            self._halt()
            self._transition(ArmState.STANDBY, "robot not executing commands", logging.WARNING)
        around = self.obstacle_source(self)
        self.surroundings = around
        phase = self._phase()
        inp = self._cycle_input(phase, sample, around)
        out = self.stepper.step(inp)
        if phase != PLACE:
            if out.min_distance < self.min_clearance_m:
                self.min_clearance_m = out.min_distance
            self._watch_hand(out.hand_distance)
            self._watch_tracking(out, around)
            again = self._phase()
            if again != phase:  # this cycle's observation changed what it must do: step once more
                inp.phase, inp.qd_prev = again, self.qd_command
                out = self.stepper.step(inp)
                phase = again
        self.out = out
        self.turns = out.turns
        self.part_velocities = out.part_velocities  # what the other arm feeds forward
        if phase == TRACK:
            self._track(sample, out)
        elif phase == RETREAT:
            self.last_result = out
            self._command(out)
        else:
            self.qd_command = sample.qd.copy()
            self._halt()
        if phase != PLACE:
            world_stamp_ns = around.world_stamp_ns
            if world_stamp_ns != self._world_stamp_ns:  # the first command computed from this frame
                self._world_stamp_ns = world_stamp_ns
                if world_stamp_ns > 0:
                    self._record_latency(time.monotonic_ns() - world_stamp_ns)
        self.stats.record(period, time.perf_counter_ns() - started)
        if self.driver.sample_waiting():  # the next state came before this one's command went out
            self.stats.answered_late += 1
        if self.on_stepped is not None:
            self.on_stepped(sample)

    def _phase(self) -> int:
        """What the state machine asks of this cycle's step."""
        state = self.state
        if state in (ArmState.ESTOP, ArmState.FAULT):
            return PLACE  # still an obstacle to the other arm
        if state == ArmState.EMERGENCY_STANDBY:
            return RETREAT
        if state in TRACKING_STATES and self.target is not None:
            return TRACK
        return HOLD

    def _cycle_input(self, phase: int, sample: ArmSample, around: Surroundings) -> CycleInput:
        names, other = around.names, around.other if len(around.others) else None
        if names is not self._turn_names or other != self._turn_other:
            keys = names if other is None else (*names, other)
            if keys != self._turn_keys:  # another set of obstacles: carry each side remembered by its name
                remembered = dict(zip(self._turn_keys, self.turns.tolist(), strict=True))
                self.turns = np.array([remembered.get(k, 0) for k in keys], dtype=np.int8)
                self._turn_keys = keys
            self._turn_names, self._turn_other = names, other
        others = around.others
        if len(others) and others[0, KEY] != len(names):
            others[:, KEY] = len(names)  # the other arm: one body to go around, the last key
        # one input, filled anew each cycle (its fields' defaults and a new object cost more than
        # the assignments); the parts' placement before is the last step's
        inp = self.input
        inp.parts_before, inp.parts_before_ns = self.out.parts, inp.stamp_ns
        inp.phase, inp.q, inp.qd, inp.stamp_ns = phase, sample.q, sample.qd, sample.arrival_ns
        inp.dt, inp.hold, inp.slowing = self.step_dt, self.hold_s, self.slowing_s
        inp.qd_prev, inp.latency_s = self.qd_command, self.latency_s
        inp.obstacles, inp.others, inp.turns = around.obstacles, others, self.turns
        target = self.target
        if phase == TRACK and target is not None:
            inp.p_g, inp.R_g = target.p_g, target.R_g
            inp.max_speed = math.nan if target.max_speed is None else target.max_speed
        else:
            inp.p_g, inp.R_g, inp.max_speed = _NO_GOAL, _NO_TURN, math.nan
        return inp

    JOINT_LIMIT_MARGIN_RAD = JOINT_LIMIT_MARGIN_RAD
    MAX_HELD_PERIODS = 4
    MAX_HOLD_S = 0.1  # the UR control program's watchdog (10 Hz) stops a robot left on one command

    def _held_for(self, sample: ArmSample) -> None:
        """This step's times, in whole controller periods by the robot's own clock: what its
        acceleration bound covers (``step_dt``), and those of its position bounds (``hold_s``,
        ``slowing_s``: see :mod:`planner.limits`).

        States the link or the reader dropped mean the robot ran on the last command for longer
        than a period. The acceleration bound covers 1 … MAX_HELD_PERIODS of that (a stall of the
        stream does not license a jump); slowing a joint is credited all of it, up to MAX_HOLD_S
        (the controller's ramp shed that much meanwhile). The position bounds leave room for a
        command held MAX_HOLD_S, the longest a robot runs on one before its watchdog stops it,
        whatever the stream did lately: a simulator ticking every 6–11 periods, its commands a
        state late, carried joint 4 past its limit at 1 rad/s under any estimate of the hold from
        recent intervals."""
        previous = self.sample
        cap = max(self.MAX_HOLD_S, self.dt)
        self.hold_s = cap
        if previous is None:
            self.step_dt, self.slowing_s = self.dt, self.dt
            return
        periods = max(1, round((sample.device_time_s - previous.device_time_s) / self.dt))
        self.stats.robot_missed_periods += periods - 1
        held = self.dt * periods
        self.step_dt, self.slowing_s = min(held, self.dt * self.MAX_HELD_PERIODS), min(held, cap)

    def _record_latency(self, latency_ns: int) -> None:
        self._latencies[self._latency_count % self._latencies.size] = latency_ns * 1e-9
        self.stats.latency_histogram.record(latency_ns * 1e-9)
        self._latency_count += 1
        if self._latency_count % 256 == 0:  # refresh the SSM figure a few times a second
            window = self._latencies[: min(self._latency_count, self._latencies.size)]
            p99 = float(np.percentile(window, 99))
            reaction = self.tracker_period + p99 + self.dt
            self.separation = protective_separation(self.hand, reaction, self.gains.v_tcp_max)
            # the damper rows judge a moving obstacle by the oldest frame a command may still use:
            # a frame's latency, then a frame interval until the next one, then one robot period
            self.latency_s = reaction

    @property
    def world_stamp_ns(self) -> int:
        """The arrival of the tracker frame the last command was computed from (0: none yet)."""
        return self._world_stamp_ns

    def latency_summary(self) -> dict:
        """Tracker frame (its arrival at the daemon) → the first command computed from it, over the
        recent window of frames, ms. (A command between two frames uses the last one: its age is this
        plus up to a frame interval, which the separation distance adds.)"""
        window = self._latencies[: min(self._latency_count, self._latencies.size)] * 1e3
        if window.size == 0:
            return {"p50": None, "p99": None, "max": None, "samples": 0}
        p50, p99 = np.percentile(window, [50, 99])
        return {"p50": round(float(p50), 3), "p99": round(float(p99), 3), "max": round(float(window.max()), 3),
                "samples": int(window.size)}

    def _hand_is_clear(self) -> bool:
        return self.hand_distance > self.separation.total_m + self.hand.hysteresis_mm * 1e-3

    def _watch_hand(self, distance: float) -> None:
        """The hand's sphere within S_p of any part → emergency standby; clear → resume."""
        self.hand_distance = distance
        if self.state == ArmState.EMERGENCY_STANDBY:
            if not self._hand_is_clear():
                self._hand_clear_since = None
            elif self.hand.resume == "auto":
                now = time.monotonic()
                if self._hand_clear_since is None:
                    self._hand_clear_since = now
                elif now - self._hand_clear_since >= self.hand.clear_time_s:
                    self._leave_emergency(f"hand clear for {self.hand.clear_time_s:g} s")
        elif distance < self.separation.total_m:
            self._before_emergency = self.state
            self._hand_clear_since = None
            self.qd_command = self.sample.qd.copy() if self.sample is not None else np.zeros(6)
            reason = f"hand {distance * 1e3:.0f} mm from the arm, inside {self.separation.total_m * 1e3:.0f} mm"
            self._transition(ArmState.EMERGENCY_STANDBY, reason, logging.WARNING)

    def _leave_emergency(self, reason: str) -> None:
        if self._before_emergency == ArmState.STANDBY:
            self._halt()
            self._transition(ArmState.STANDBY, reason)
        elif self.target is not None:
            self._start_motion(reason)
        else:
            self._halt()
            self._transition(ArmState.IDLE, reason)

    def _watch_tracking(self, out: CycleOutput, around: Surroundings) -> None:
        """A lost dynamic obstacle within r_c of a moving arm stops it (standby, tracking_lost).

        "Within" is judged on a lower bound of the distance (each link's axis to the obstacle's
        bounding sphere), so it errs on the side of stopping."""
        if self.state not in TRACKING_STATES or out.lost_obstacle < 0:
            return
        self._halt()
        self.qd_command = self.sample.qd.copy() if self.sample is not None else np.zeros(6)
        self._transition(ArmState.STANDBY, "tracking_lost", logging.WARNING)
        name = around.name_of(out.lost_obstacle)
        self.events.emit(self.component, "tracking", f"{self.name}: {name} lost within "
                         f"{max(out.lost_gap, 0.0) * 1e3:.0f} mm of the arm", logging.WARNING, obstacle=name)

    def _command(self, result: CycleOutput) -> bool:
        """Send a step's command; a failed or non-finite one sends zero velocity and an event."""
        qd = result.qd
        if not result.qp_ok or not all(map(math.isfinite, qd.tolist())):
            self.qp_failures += 1
            if not self._qp_failing:
                self._qp_failing = True
                self.events.emit(self.component, "planner", f"{self.name}: QP failed ({result.qp_status}); "
                                 "commanding zero velocity", logging.WARNING, status=result.qp_status)
            self.qd_command = np.zeros(6)
            self.honours_rows = False
            self.driver.command_velocity(self.qd_command, self.stop_acceleration)
            return False
        if self._qp_failing:
            self._qp_failing = False
            self.events.emit(self.component, "planner", f"{self.name}: QP solving again ({result.qp_status})")
        self.qd_command = qd
        self.honours_rows = True
        self.driver.command_velocity(qd, self.max_acceleration)
        return True

    def _track(self, sample: ArmSample, result: CycleOutput) -> None:
        self.last_result = result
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
        self._command(result)

    # ---- views --------------------------------------------------------------------------------

    def pair_names(self, out: CycleOutput | None = None) -> list[tuple[str, str, float]]:
        """(part, obstacle, distance) of every pair of a step (the last one by default)."""
        out = out or self.out
        around = self.surroundings
        parts = self.collision.parts
        return [(parts[p].name, around.name_of(o), d) for p, o, d in
                zip(out.pair_part.tolist(), out.pair_obstacle.tolist(), out.pair_values[:, 0].tolist(), strict=True)]

    def turn_sides(self) -> dict[str, str]:
        """The side the TCP passes each obstacle it is going around, by name."""
        return {k: ("left" if side > 0 else "right")
                for k, side in zip(self._turn_keys, self.turns.tolist(), strict=True) if side}
