"""Two-arm planner step with obstacles (issue: obstacle-aware planning; SPEC §12).

The daemon's own per-cycle work — both arms' ``Arm.on_sample`` (kinematics, distances to every
object and to the other arm, potential field, DLS or the OSQP QP, state machine) — timed on a
seeded scene where both arms move near 6 boxes, so damper rows are active. Then the step time as
the number of obstacles grows (1, 10, 100), and, on the same recorded QP problems, OSQP against
a naive baseline: the same QP solved from scratch by scipy.optimize (SLSQP) each step.

    python -m bench.planner_step [--cycles 3000]
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np
from scipy.optimize import minimize

from bench.common import percentiles_us, save
from planner.qp import CollisionQP
from simulators.world import Motion
from tests.scenes import Scene


def scene_with_boxes(count: int, seed: int = 7) -> Scene:
    scene = Scene(seed, "static", rate_hz=500)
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


def time_steps(scene: Scene, cycles: int) -> tuple[list[int], dict]:
    arms = scene.system.arms
    times, rows, qp_cycles = [], 0, 0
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
        t0 = time.perf_counter_ns()
        for name, arm in arms.items():
            arm.on_sample(samples[name])
        times.append(time.perf_counter_ns() - t0)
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


def qp_versus_scipy(problems: int, seed: int = 3) -> dict:
    rng = np.random.default_rng(seed)
    from planner.kinematics import ArmKinematics

    kin = ArmKinematics("ur10")
    qp = CollisionQP(max_rows=8)
    osqp_ns, scipy_ns, errors = [], [], []
    v = np.array([1.05] * 3 + [1.57] * 3)
    for _ in range(problems):
        q = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-2.0, -1.0), rng.uniform(0.6, 2.0),
                      rng.uniform(-2.5, -0.5), rng.uniform(-2.5, -0.8), rng.uniform(-np.pi, np.pi)])
        kin.update(q)
        J = kin.tcp_jacobian()
        twist = np.concatenate([rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.2])
        m = 4
        rows = np.array([-(rng.normal(size=3) / 1.0) @ kin.point_jacobian(int(rng.integers(2, 7)), kin.tcp_position())
                         for _ in range(m)])
        bounds = rng.uniform(0.0, 0.1, m)
        t0 = time.perf_counter_ns()
        result = qp.solve(J, twist, rows, bounds, -v, v)
        osqp_ns.append(time.perf_counter_ns() - t0)
        H = J.T @ J + 1e-4 * np.eye(6)
        g = -J.T @ twist
        t0 = time.perf_counter_ns()
        ref = minimize(lambda x, H=H, g=g: 0.5 * x @ H @ x + g @ x, np.zeros(6), jac=lambda x, H=H, g=g: H @ x + g,
                       method="SLSQP",
                       bounds=list(zip(-v, v, strict=True)),
                       constraints=[{"type": "ineq", "fun": lambda x, r=r, b=b: b - r @ x, "jac": lambda x, r=r: -r}
                                    for r, b in zip(rows, bounds, strict=True)], options={"ftol": 1e-12})
        scipy_ns.append(time.perf_counter_ns() - t0)
        if result.ok and ref.success:
            errors.append(float(np.max(np.abs(result.qd - ref.x))))
    o, s = percentiles_us(osqp_ns[50:]), percentiles_us(scipy_ns[50:])
    return {"osqp": o, "scipy_slsqp": s, "median_ratio_scipy_over_osqp": round(s["median_us"] / o["median_us"], 2),
            "max_abs_difference_rad_s": max(errors) if errors else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cycles", type=int, default=3000)
    args = parser.parse_args()
    logging.getLogger("armm").setLevel(logging.ERROR)  # the scenes' transitions are counted, not printed
    scene = scene_with_boxes(6)
    times, info = time_steps(scene, args.cycles)
    figures = {"two_arm_step_6_obstacles": {**percentiles_us(times[200:]), **info,
                                            "goal": "median ≤ 250 µs, p99 ≤ 1000 µs"}}
    scaling = {}
    for count in (1, 10, 100):
        t, info = time_steps(scene_with_boxes(count), max(600, args.cycles // 5))
        scaling[str(count)] = {**percentiles_us(t[100:]), **info}
    figures["two_arm_step_by_obstacle_count"] = scaling
    figures["qp_osqp_vs_scipy"] = qp_versus_scipy(600)
    save("planner_step", figures)


if __name__ == "__main__":
    main()
