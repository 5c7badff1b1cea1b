"""Free-space control step time per arm: median and p99 (the Python reference step; bench.planner_step compares both).

Three layers are timed on the same closed-loop trajectories, in the same run, so their ratios are
comparable: the kinematics update alone (FK + all joint Jacobians), the planner's free-space step
(twist, DLS via SVD, limits), and the whole per-cycle work of the arm task (``Arm.on_sample``:
kinematics, state machine, step, command to a mock driver). The arm is driven by its own commands
through an ideal velocity-tracking model between random reachable targets.

    python -m bench.step_time [--cycles 20000]
"""

from __future__ import annotations

import argparse
import gc
import time
from pathlib import Path

import numpy as np

from armm_server.config import load_config
from bench.common import percentiles_us, save
from planner.ik import inverse_kinematics
from planner.step import free_space_step
from tests.unit.test_arm import make_arm

ROOT = Path(__file__).resolve().parent.parent


def run(name: str, cycles: int, rng: np.random.Generator) -> dict:
    config = load_config(ROOT / "config.yaml")
    arm, driver = make_arm(config, name)
    q = np.array(arm.config.initial_q_rad)
    qd = np.zeros(6)
    kin_ns, planner_ns, cycle_ns = [], [], []
    targets = 0

    def new_target() -> None:
        nonlocal targets
        for _ in range(50):
            T = arm.kin.forward(q)
            offset = rng.normal(size=3)
            offset *= rng.uniform(0.1, 0.3) / np.linalg.norm(offset)
            if inverse_kinematics(arm.kin, T[:3, 3] + offset, T[:3, :3], q) is not None:
                arm.set_target(T[:3, 3] + offset, T[:3, :3], None)
                targets += 1
                return

    driver.push_sample(q, qd)
    arm.on_sample(driver._samples.value)  # type: ignore[arg-type]
    new_target()
    gc.disable()
    try:
        for k in range(cycles):
            driver.push_sample(q, qd)
            sample = driver._samples.value
            t0 = time.perf_counter_ns()
            arm.on_sample(sample)  # type: ignore[arg-type]
            t1 = time.perf_counter_ns()
            cycle_ns.append(t1 - t0)
            if arm.target is not None:
                t0 = time.perf_counter_ns()
                arm.kin.update(q)
                t1 = time.perf_counter_ns()
                free_space_step(arm.kin, arm.target, arm.qd_command, arm.dt, arm.limits, arm.gains)
                t2 = time.perf_counter_ns()
                kin_ns.append(t1 - t0)
                planner_ns.append(t2 - t1)
            qd = driver.commands[-1].qd
            q = q + qd * arm.dt
            if arm.state.value == "reached" or k % 3000 == 2999:
                new_target()
            if len(driver.commands) > 1000:
                del driver.commands[:-10]
    finally:
        gc.enable()
    return {"model": arm.config.model, "targets": targets,
            "kinematics_update": percentiles_us(kin_ns[500:]),
            "free_space_step": percentiles_us(planner_ns[500:]),
            "arm_cycle_on_sample": percentiles_us(cycle_ns[500:])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cycles", type=int, default=20_000)
    args = parser.parse_args()
    rng = np.random.default_rng(2026)
    arms = {name: run(name, args.cycles, rng) for name in ("ur10", "ur5")}
    both = {k: round(arms["ur10"]["arm_cycle_on_sample"][k] + arms["ur5"]["arm_cycle_on_sample"][k], 2)
            for k in ("median_us", "p99_us")}
    save("step_time", {"cycles_per_arm": args.cycles, "arms": arms, "both_arms_sequential_sum": both})


if __name__ == "__main__":
    main()
