"""Seeded, randomised closed-loop scenes on the simulated hardware, run headless and faster than
real time: the daemon's own System (arms, state machines, object registry, planner) with mock
drivers whose commands drive the kinematic UR controller models; the world model is fed ground
truth each cycle. Used by tests/integration/test_scenes.py (200 scenes) and bench/scenes.py (1000).

Scene kinds: ``static`` (a box between the UR10's TCP and its target), ``moving`` (a box crossing
the path at up to 0.3 m/s), ``breathing`` (a box with a 5 mm sine), ``crossing`` (both arms swap
sides, each the other's moving obstacle), ``hand`` (the hand's sphere driven at the UR5).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from armm_server.arm import ArmState
from armm_server.config import ArmmConfig, load_config
from armm_server.system import System
from armm_server.tracking import BodyState, WorldModel
from simulators.ur_controller import URControllerModel
from simulators.world import Motion

ROOT = Path(__file__).resolve().parent.parent
KINDS = ("static", "moving", "breathing", "crossing", "hand")


@dataclass
class SceneResult:
    seed: int
    kind: str
    reached: bool
    time_to_reach_s: float | None
    min_distance_m: float  # over every pair of every arm, the whole run
    min_static_clearance_m: float  # to static / breathing boxes only
    collided: bool
    hand_breached: bool  # the hand's sphere touched an arm
    hand_standby: bool  # emergency standby was entered
    standby_before_breach: bool  # it was entered before any touch (or there was none)
    final_error_m: float
    qp_failures: int


def scene_config(rate_hz: int, qp_solver: str | None = None, distance_backend: str | None = None,
                 backend: str | None = None) -> ArmmConfig:
    data = load_config(ROOT / "config.yaml").model_dump()
    mock = {"kind": "mock"}
    for arm in data["arms"].values():
        arm["driver"] = mock
        arm["control_rate_hz"] = rate_hz
    for section in ("tracking", "coil", "cid"):
        data[section]["driver"] = mock
    data["simulation"] = {"ur_arms": [], "tracker": None, "amplifier": None, "cid": False}
    data["ultrasound"]["enabled"] = False
    data["hand"]["stopping_time_s"] = 0.1
    data["hand"]["clear_time_s"] = 0.5
    data["planner"]["stall_time_s"] = 2.0
    if qp_solver is not None:
        data["planner"]["qp_solver"] = qp_solver
    if distance_backend is not None:
        data["planner"]["distance_backend"] = distance_backend
    if backend is not None:
        data["planner"]["backend"] = backend
    elif data["planner"]["qp_solver"] != "daqp" or data["planner"]["distance_backend"] != "coal":
        data["planner"]["backend"] = "python"  # the compiled step runs coal and DAQP only
    return ArmmConfig.model_validate(data)


class Scene:
    def __init__(self, seed: int, kind: str, rate_hz: int = 125, qp_solver: str | None = None,
                 distance_backend: str | None = None, backend: str | None = None) -> None:
        self.seed, self.kind = seed, kind
        self.rng = np.random.default_rng(seed)
        self.system = System(scene_config(rate_hz, qp_solver, distance_backend, backend))
        self.dt = 1.0 / rate_hz
        self.models = {name: URControllerModel(arm.config.model, np.array(arm.config.initial_q_rad), rate_hz,
                                               watchdog_s=10.0)
                       for name, arm in self.system.local_arms.items()}
        self.bodies: dict[str, tuple[np.ndarray, Motion]] = {}
        self.static_labels: set[str] = set()
        self.t = 0.0

    # ---- the room ------------------------------------------------------------------------------

    def publish_world(self) -> None:
        bodies = {}
        for name, (origin, motion) in self.bodies.items():
            p = origin + motion.displacement(self.t, origin)
            v = motion.velocity(self.t, origin)
            bodies[name] = BodyState(name, p, np.eye(3), True, False, v, time.monotonic_ns(), 0.0)
        self.system.tracking.world.publish(WorldModel(time.monotonic_ns(), int(self.t / self.dt), self.t, bodies))
        self.system.write_world()  # what the arms' steps read (the daemon's world task does it when it runs)

    def add_box(self, label: str, corner: np.ndarray, dims: np.ndarray, motion: Motion, static: bool) -> None:
        self.bodies[label] = (corner, motion)
        self.publish_world()
        self.system.objects.register(label, label, dims, not static, self.system.tracking.world.value)
        self.system.write_world()
        if static:
            self.static_labels.add(label)

    def tcp(self, name: str) -> np.ndarray:
        arm = self.system.local_arms[name]
        return arm.kin.forward(self.models[name].q)

    def set_target(self, name: str, position: np.ndarray) -> bool:
        arm = self.system.local_arms[name]
        R = self.tcp(name)[:3, :3]
        from planner.ik import inverse_kinematics

        if inverse_kinematics(arm.kin, position, R, self.models[name].q) is None:
            return False
        arm.set_target(position, R, None)
        return True

    # ---- building ----------------------------------------------------------------------------

    def build(self) -> None:
        rng = self.rng
        p0 = self.tcp("ur10")[:3, 3]
        if self.kind in ("static", "moving", "breathing"):
            for _ in range(20):
                goal = p0 + np.array([rng.uniform(-0.1, 0.1), rng.uniform(0.3, 0.45), rng.uniform(-0.05, 0.05)])
                if self.set_target("ur10", goal):
                    break
            mid = 0.5 * (p0 + goal)
            dims = np.array([rng.uniform(0.08, 0.18), rng.uniform(0.04, 0.08), rng.uniform(0.15, 0.3)])
            # the marker corner: the box hangs from it towards the origin of {G} and downwards
            corner = mid + np.array([0.5 * dims[0], 0.5 * dims[1], rng.uniform(0.0, 0.08)])
            if self.kind == "static":
                self.add_box("OBS", corner, dims, Motion(), static=True)
            elif self.kind == "breathing":
                # a dynamic object (it follows its body), held to the static clearance bound
                self.add_box("OBS", corner, dims, Motion("sine", (0.0, 0.0, 1.0), 0.005, 4.0), static=False)
                self.static_labels.add("OBS")
            else:
                speed = rng.uniform(0.05, 0.3)
                start = corner + np.array([-0.4, 0.0, 0.0])
                self.add_box("OBS", start, dims, Motion("path", waypoints=(tuple(corner + np.array([0.3, 0.0, 0.0])),),
                                                         speed=speed), static=False)
        elif self.kind == "crossing":
            p5 = self.tcp("ur5")[:3, 3]
            self.set_target("ur10", p0 + np.array([rng.uniform(-0.05, 0.1), -rng.uniform(0.25, 0.4), 0.0]))
            self.set_target("ur5", p5 + np.array([rng.uniform(-0.1, 0.05), rng.uniform(0.25, 0.4), 0.05]))
        elif self.kind == "hand":
            p5 = self.tcp("ur5")[:3, 3]
            self.set_target("ur5", p5 + np.array([0.0, -0.1, 0.05]))
            speed = rng.uniform(0.5, 1.5)
            start = p5 + np.array([rng.uniform(-0.2, 0.2), -1.2, rng.uniform(0.0, 0.3)])
            # the clinician reaches to within 0.3–0.45 m of the transducer, then withdraws
            reach = p5 + np.array([0.0, -rng.uniform(0.3, 0.45), 0.1])
            self.bodies["HAND"] = (start, Motion("path", waypoints=(tuple(reach),), speed=speed))
            self.publish_world()
            self.system.objects.register("HAND", "HAND", np.full(3, 0.1), True, self.system.tracking.world.value)
            self.system.write_world()

    # ---- running -----------------------------------------------------------------------------

    def close(self) -> None:
        """The System's shared memory unlinked (its owner never ran, so nothing else does)."""
        self.system.close()

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, duration_s: float = 5.0) -> SceneResult:
        """Build the scene, run it for ``duration_s`` of simulated time, release it."""
        try:
            return self._run(duration_s)
        finally:
            self.close()

    def _run(self, duration_s: float) -> SceneResult:
        self.build()
        arms = self.system.local_arms
        min_distance = np.inf
        min_static = np.inf
        hand_breached = False
        hand_standby = False
        standby_before_breach = True
        reached_at: float | None = None
        watched = "ur5" if self.kind == "hand" else "ur10"
        frame = -1
        for step in range(int(duration_s / self.dt)):
            self.t = step * self.dt
            if int(self.t * 120.0) != frame:  # the tracker's 120 Hz, whatever the control rate
                frame = int(self.t * 120.0)
                self.publish_world()
            for name, arm in arms.items():
                model = self.models[name]
                state = model.tick()
                arm.driver.push_sample(state.q, state.qd, state.time_s)  # type: ignore[attr-defined]
                arm.on_sample(arm.driver._samples.value)  # type: ignore[attr-defined]
                command = arm.driver.commands[-1]  # type: ignore[attr-defined]
                if command.stop:
                    model.stopj(command.acceleration)
                else:
                    model.speedj(command.qd, command.acceleration)
                if len(arm.driver.commands) > 64:  # type: ignore[attr-defined]
                    del arm.driver.commands[:-8]  # type: ignore[attr-defined]
                for _, other, d in arm.pair_names():
                    min_distance = min(min_distance, d)
                    if other in self.static_labels:
                        min_static = min(min_static, d)
                hand_standby |= arm.state == ArmState.EMERGENCY_STANDBY
                if arm.hand_distance <= 0.0:
                    hand_breached = True
                    standby_before_breach &= arm.state == ArmState.EMERGENCY_STANDBY
            if reached_at is None and arms[watched].state == ArmState.REACHED:
                reached_at = self.t
                if self.kind not in ("hand", "crossing"):
                    break
        arm = arms[watched]
        error = float(np.linalg.norm(arm.kin.tcp_position() - arm.target.p_g)) if arm.target is not None else np.inf
        return SceneResult(self.seed, self.kind, reached_at is not None, reached_at, float(min_distance),
                           float(min_static), bool(min_distance <= 0.0), hand_breached, hand_standby,
                           standby_before_breach, error,
                           sum(a.qp_failures for a in arms.values()))


def run_batch(count: int, first_seed: int = 0, rate_hz: int = 125, distance_backend: str | None = None,
              backend: str | None = None) -> list[SceneResult]:
    return [Scene(first_seed + i, KINDS[i % len(KINDS)], rate_hz, distance_backend=distance_backend,
                  backend=backend).run() for i in range(count)]
