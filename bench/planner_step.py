"""Two-arm planner step with obstacles (issue: obstacle-aware planning; SPEC §12).

The daemon's own per-cycle work — both arms' ``Arm.on_sample`` (kinematics, distances to every
object and to the other arm, potential field, DLS or the collision QP, state machine) — timed on
a seeded scene where both arms move near 6 boxes, so damper rows are active; beside it the
planner's share alone (``AvoidancePlanner.pairs`` + ``step``, both arms). Each QP solver the
daemon can be configured with, and each distance backend (coal, python-fcl), runs the same scene
in the same process, so they can be compared as ratios. Then the step time as the number of
obstacles grows (1, 10, 100), and, on the QP problems recorded from the scene, DAQP and OSQP
against a naive baseline: the same QP solved from scratch by scipy.optimize (SLSQP) each step.

    python -m bench.planner_step [--cycles 3000]
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np
from scipy.optimize import minimize

from bench.common import percentiles_us, save
from planner.qp import QP_SOLVERS
from simulators.world import Motion
from tests.scenes import Scene


def scene_with_boxes(count: int, seed: int = 7, qp_solver: str = "daqp", distance_backend: str = "coal") -> Scene:
    scene = Scene(seed, "static", rate_hz=500, qp_solver=qp_solver, distance_backend=distance_backend)
    rng = scene.rng
    p10 = scene.tcp("ur10")[:3, 3]
    p5 = scene.tcp("ur5")[:3, 3]
    scene.set_target("ur10", p10 + np.array([0.0, 0.35, 0.0]))
    scene.set_target("ur5", p5 + np.array([0.0, -0.3, 0.05]))
    for i in range(count):
        near = (p10 if i % 2 == 0 else p5) + np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5),
                                                         rng.uniform(-0.3, 0.1)])
        if i < 6:  # the first six sit close to the paths, so rows are active
            near = (p10 if i % 2 == 0 else p5) + np.array([0.12 * (i - 2.5), 0.15 * (1 if i % 2 == 0 else -1), 0.1])
        scene.add_box(f"OBS{i}", near, np.array([0.08, 0.06, 0.2]), Motion(), static=True)
    return scene


class PlannerClock:
    """Accumulates the time both arms spend in their planners' ``pairs`` and ``step``."""

    def __init__(self, scene: Scene) -> None:
        self.ns = 0
        for arm in scene.system.local_arms.values():
            planner = arm.planner
            for name in ("pairs", "step"):
                setattr(planner, name, self._timed(getattr(planner, name)))

    def _timed(self, method):
        def timed(*args, **kwargs):
            started = time.perf_counter_ns()
            try:
                return method(*args, **kwargs)
            finally:
                self.ns += time.perf_counter_ns() - started
        return timed


def time_steps(scene: Scene, cycles: int, planner_times: list[int] | None = None) -> tuple[list[int], dict]:
    arms = scene.system.local_arms
    times, rows, qp_cycles = [], 0, 0
    clock = PlannerClock(scene) if planner_times is not None else None
    frame = -1
    for step in range(cycles):
        scene.t = step * scene.dt
        if int(scene.t * 120.0) != frame:  # world frames at the tracker's 120 Hz
            frame = int(scene.t * 120.0)
            scene.publish_world()
        samples = {}
        for name, arm in arms.items():
            state = scene.models[name].tick()
            arm.driver.push_sample(state.q, state.qd, state.time_s)  # type: ignore[attr-defined]
            samples[name] = arm.driver._samples.value  # type: ignore[attr-defined]
        if clock is not None:
            clock.ns = 0
        t0 = time.perf_counter_ns()
        for name, arm in arms.items():
            arm.on_sample(samples[name])
        times.append(time.perf_counter_ns() - t0)
        if clock is not None and planner_times is not None:
            planner_times.append(clock.ns)
        for name, arm in arms.items():
            command = arm.driver.commands[-1]  # type: ignore[attr-defined]
            if command.stop:
                scene.models[name].stopj(command.acceleration)
            else:
                scene.models[name].speedj(command.qd, command.acceleration)
            del arm.driver.commands[:-2]  # type: ignore[attr-defined]
            if arm.last_result is not None and arm.last_result.rows:
                rows += arm.last_result.rows
                qp_cycles += 1
    return times, {"qp_arm_cycles": qp_cycles, "mean_rows_when_qp": round(rows / max(qp_cycles, 1), 2)}


def record_qp_problems(cycles: int) -> list[tuple]:
    """The QP problems the scene's arms actually solved (those past the inactive-rows fast path)."""
    scene = scene_with_boxes(6)
    problems: list[tuple] = []
    for arm in scene.system.local_arms.values():
        qp = arm.planner.qp
        solve = qp.solve

        def recording(J, twist, rows, bounds, lower, upper, solve=solve):
            problems.append(tuple(np.array(x, copy=True) for x in (J, twist, rows, bounds, lower, upper)))
            return solve(J, twist, rows, bounds, lower, upper)

        qp.solve = recording
    time_steps(scene, cycles)
    return problems


def scipy_solve(H: np.ndarray, g: np.ndarray, rows: np.ndarray, bounds: np.ndarray, lower: np.ndarray,
                upper: np.ndarray):
    return minimize(lambda x: 0.5 * x @ H @ x + g @ x, np.zeros(6), jac=lambda x: H @ x + g, method="SLSQP",
                    bounds=list(zip(lower, upper, strict=True)),
                    constraints=[{"type": "ineq", "fun": lambda x, r=r, b=b: b - r @ x, "jac": lambda x, r=r: -r}
                                 for r, b in zip(rows, bounds, strict=True)], options={"ftol": 1e-12})


def qp_solvers_versus_scipy(problems: list[tuple]) -> dict:
    """Each configured solver and the SLSQP baseline on the same recorded problems."""
    weights = np.array([1.0, 1.0, 1.0, 0.1, 0.1, 0.1])
    solvers = {name: cls(max_rows=16, weights=weights) for name, cls in QP_SOLVERS.items()}
    times: dict[str, list[int]] = {name: [] for name in [*solvers, "scipy_slsqp"]}
    worst = {name: 0.0 for name in solvers}
    for J, twist, rows, bounds, lower, upper in problems:
        answers = {}
        for name, qp in solvers.items():
            t0 = time.perf_counter_ns()
            answers[name] = qp.solve(J, twist, rows, bounds, lower, upper)
            times[name].append(time.perf_counter_ns() - t0)
        JW = J.T * weights
        t0 = time.perf_counter_ns()
        ref = scipy_solve(JW @ J + 1e-4 * np.eye(6), -(JW @ twist), rows, bounds, lower, upper)
        times["scipy_slsqp"].append(time.perf_counter_ns() - t0)
        if ref.success:
            for name, result in answers.items():
                if result.ok:
                    worst[name] = max(worst[name], float(np.max(np.abs(result.qd - ref.x))))
    figures: dict = {name: percentiles_us(t[20:]) for name, t in times.items()}
    base = figures["scipy_slsqp"]["median_us"]
    for name in solvers:
        figures[name]["max_abs_difference_to_slsqp_rad_s"] = worst[name]
        figures[name]["median_ratio_slsqp_over_this"] = round(base / figures[name]["median_us"], 2)
    figures["problems"] = len(problems)
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cycles", type=int, default=3000)
    args = parser.parse_args()
    logging.getLogger("armm").setLevel(logging.ERROR)  # the scenes' transitions are counted, not printed
    figures: dict = {"goal": "two-arm step with 6 obstacles: median ≤ 250 µs, p99 ≤ 500 µs"}
    for solver in QP_SOLVERS:  # the same scene with each solver, in this one run
        planner_ns: list[int] = []
        times, info = time_steps(scene_with_boxes(6, qp_solver=solver), args.cycles, planner_ns)
        figures[f"two_arm_step_6_obstacles_{solver}"] = {
            "control_cycle": percentiles_us(times[200:]), "planner_only": percentiles_us(planner_ns[200:]), **info}
    daqp, osqp = figures["two_arm_step_6_obstacles_daqp"], figures["two_arm_step_6_obstacles_osqp"]
    figures["median_ratio_osqp_over_daqp"] = round(osqp["control_cycle"]["median_us"]
                                                   / daqp["control_cycle"]["median_us"], 2)
    # the same scene (DAQP) with python-fcl answering the distances instead of coal
    planner_ns = []
    times, info = time_steps(scene_with_boxes(6, distance_backend="fcl"), args.cycles, planner_ns)
    fcl_run = figures["two_arm_step_6_obstacles_daqp_fcl"] = {
        "control_cycle": percentiles_us(times[200:]), "planner_only": percentiles_us(planner_ns[200:]), **info}
    figures["median_ratio_fcl_over_coal"] = {part: round(fcl_run[part]["median_us"] / daqp[part]["median_us"], 2)
                                             for part in ("control_cycle", "planner_only")}
    scaling = {}
    for count in (1, 10, 100):
        t, info = time_steps(scene_with_boxes(count), max(600, args.cycles // 5))
        scaling[str(count)] = {**percentiles_us(t[100:]), **info}
    figures["two_arm_step_by_obstacle_count"] = scaling
    figures["qp_solvers_vs_scipy"] = qp_solvers_versus_scipy(record_qp_problems(1500))
    save("planner_step", figures)


if __name__ == "__main__":
    main()
