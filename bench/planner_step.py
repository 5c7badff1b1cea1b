"""The arm's step, compiled against the Python reference, in one run.

A seeded scene of the daemon's own System with both arms moving near 6 boxes (damper rows
active), the other arm's parts among each arm's obstacles, stepped at 500 Hz with the world at the
tracker's 120 Hz: per backend (``planner.backend``: compiled, python), the time of both arms'
whole control cycle (``Arm.on_sample``: the input built, the step, the state machine, the
command) and of the step alone (both arms' ``step`` calls; one arm's), then the same as the
number of obstacles grows (1, 10, 100), with the ratio python / compiled. Beside them, for the
reference only, python-fcl against coal on the same scene, and on the QP problems recorded from
the scene DAQP and OSQP against a naive baseline (the same QP solved from scratch by
scipy.optimize's SLSQP each step).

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

GOALS = {"two_arm_step_6_obstacles": "median ≤ 50 µs, p99 ≤ 100 µs (compiled)",
         "one_arm_step_100_obstacles": "p99 ≤ 250 µs (compiled)"}


def scene_with_boxes(count: int, seed: int = 7, backend: str = "compiled", qp_solver: str = "daqp",
                     distance_backend: str = "coal") -> Scene:
    scene = Scene(seed, "static", rate_hz=500, qp_solver=qp_solver, distance_backend=distance_backend,
                  backend=backend)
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


class StepClock:
    """Times each arm's ``step`` calls (what the compiled extension replaces)."""

    def __init__(self, scene: Scene) -> None:
        self.ns = {name: 0 for name in scene.system.local_arms}
        for name, arm in scene.system.local_arms.items():
            arm.stepper = _Timed(arm.stepper, self.ns, name)

    def reset(self) -> None:
        for name in self.ns:
            self.ns[name] = 0


class _Timed:
    def __init__(self, inner, ns: dict[str, int], name: str) -> None:
        self.inner, self.ns, self.name, self.backend = inner, ns, name, inner.backend

    def step(self, inp):
        started = time.perf_counter_ns()
        try:
            return self.inner.step(inp)
        finally:
            self.ns[self.name] += time.perf_counter_ns() - started


def time_steps(scene: Scene, cycles: int, clock: StepClock | None = None
               ) -> tuple[list[int], dict[str, list[int]], dict]:
    arms = scene.system.local_arms
    times: list[int] = []
    steps: dict[str, list[int]] = {name: [] for name in arms}
    rows, qp_cycles = 0, 0
    frame = -1
    for k in range(cycles):
        scene.t = k * scene.dt
        if int(scene.t * 120.0) != frame:  # world frames at the tracker's 120 Hz
            frame = int(scene.t * 120.0)
            scene.publish_world()
        samples = {}
        for name, arm in arms.items():
            state = scene.models[name].tick()
            arm.driver.push_sample(state.q, state.qd, state.time_s)  # type: ignore[attr-defined]
            samples[name] = arm.driver._samples.value  # type: ignore[attr-defined]
        if clock is not None:
            clock.reset()
        t0 = time.perf_counter_ns()
        for name, arm in arms.items():
            arm.on_sample(samples[name])
        times.append(time.perf_counter_ns() - t0)
        if clock is not None:
            for name in arms:
                steps[name].append(clock.ns[name])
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
    return times, steps, {"qp_arm_cycles": qp_cycles, "mean_rows_when_qp": round(rows / max(qp_cycles, 1), 2)}


def backend_run(count: int, backend: str, cycles: int, warm: int, **scene: str) -> dict:
    with scene_with_boxes(count, backend=backend, **scene) as s:
        clock = StepClock(s)
        times, steps, info = time_steps(s, cycles, clock)
    both = np.sum([steps[name] for name in steps], axis=0)
    return {"control_cycle_two_arms": percentiles_us(times[warm:]), "step_two_arms": percentiles_us(both[warm:]),
            **{f"step_{name}": percentiles_us(v[warm:]) for name, v in steps.items()}, **info}


def ratios(python: dict, compiled: dict) -> dict:
    return {key: round(python[key]["median_us"] / compiled[key]["median_us"], 1)
            for key in python if isinstance(python[key], dict) and key in compiled}


def record_qp_problems(cycles: int) -> list[tuple]:
    """The QP problems the reference's arms solved on the scene (those past the inactive-rows fast path)."""
    problems: list[tuple] = []
    with scene_with_boxes(6, backend="python") as scene:
        for arm in scene.system.local_arms.values():
            qp = arm.stepper.planner.qp  # type: ignore[attr-defined]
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
    warm = 200
    figures: dict = {"goals": GOALS}
    runs = {backend: backend_run(6, backend, args.cycles, warm) for backend in ("compiled", "python")}
    figures["two_arm_6_obstacles"] = {**runs, "ratio_python_over_compiled": ratios(runs["python"], runs["compiled"])}
    scaling: dict = {}
    for count in (1, 10, 100):
        cycles = max(600, args.cycles // 3)
        by_backend = {backend: backend_run(count, backend, cycles, 100) for backend in ("compiled", "python")}
        scaling[str(count)] = {**by_backend,
                               "ratio_python_over_compiled": ratios(by_backend["python"], by_backend["compiled"])}
    figures["by_obstacle_count"] = scaling
    # the reference's own second opinions: python-fcl for the distances, OSQP for the QP
    fcl = backend_run(6, "python", args.cycles // 2, warm, distance_backend="fcl")
    osqp = backend_run(6, "python", args.cycles // 2, warm, qp_solver="osqp")
    reference = runs["python"]
    figures["reference_variants"] = {
        "fcl": fcl, "osqp": osqp,
        "median_ratio_fcl_over_coal": round(fcl["step_two_arms"]["median_us"]
                                            / reference["step_two_arms"]["median_us"], 2),
        "median_ratio_osqp_over_daqp": round(osqp["step_two_arms"]["median_us"]
                                             / reference["step_two_arms"]["median_us"], 2)}
    figures["qp_solvers_vs_scipy"] = qp_solvers_versus_scipy(record_qp_problems(1500))
    save("planner_step", figures)


if __name__ == "__main__":
    main()
