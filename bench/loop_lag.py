"""Event-loop lag while the daemon's heavy planning runs: on the loop (as it did before the planning
worker; the same pure functions called inline) against the planning worker's process
(armm_server/worker.py), where the daemon runs it, in the same run.

A probe task sleeps 1 ms in a loop and records how late it wakes: what an arm's control task, paced
by a robot state every 2 ms, would see of the loop. Meanwhile, back to back:

1. deflection: the catheter's whole planning of a deflection (CatheterService: plan_current for the
   field directions, then the IK of the twelve coil rolls) for the branch angles of experiment 1.
   On the loop: the current search in ``asyncio.to_thread``, then the roll search. Worker: both in it.
2. registration: the workspace fit with its leave-one-out refits, 20 pairs (the automatic run's
   default) and 200 (the most the configuration accepts).
3. reachability: the IK of a target — the 20 reference points of the automatic run, and 4 poses
   beyond the UR10's reach (every seed fails: the worst case). On the loop: yielding between seeds.

Lag is the wake-up delay beyond the 1 ms asked (an idle phase first gives the floor). The machine
may be shared: the load average is recorded with the figures.

    python -m bench.loop_lag [--rounds 3] [--uvloop]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import time
from collections.abc import Awaitable, Callable

import numpy as np

from armm_server.config import ArmmConfig, load_config
from armm_server.events import EventLog
from armm_server.services.catheter import ROLLS_RAD, CatheterService
from armm_server.worker import Worker, kinematics_spec, roll_search
from bench.common import save
from drivers.latest import Latest
from drivers.mock import MockAmplifier, MockInsertionDevice
from planner.ik import seeds_for, solve_from_seed
from planner.registration import fit_registration
from planner.se3 import rotvec_to_matrix

CONFIG = "config.yaml"
# the branch angles of experiment 1 the default catheter reaches (bench/magnetics: 65° and 75° need
# a closer coil; 75° is out of the current limit even at 20 mm)
DEFLECTIONS = ((15.0, None), (25.0, None), (35.0, None), (45.0, None), (55.0, None), (65.0, 20.0))
PAIRS = (20, 200)
PROBE_S = 0.001


class InlineArm:
    """The UR10 as the catheter and the registration see it, its IK on the loop, yielding between seeds."""

    name = "ur10"
    sample = None

    def __init__(self, config: ArmmConfig) -> None:
        self.config = config.arms["ur10"]
        self.kin = kinematics_spec(self.config).build()
        self.kin.update(np.array(self.config.initial_q_rad))

    async def solve_reachability(self, p_g: np.ndarray, R_g: np.ndarray) -> np.ndarray | None:
        for seed in seeds_for(self.kin.q):
            q = solve_from_seed(self.kin, p_g, R_g, seed)
            if q is not None:
                return q
            await asyncio.sleep(0)
        return None


class Probe:
    """Sleeps 1 ms at a time and keeps how late each wake-up was (ns)."""

    def __init__(self) -> None:
        self.lags: list[int] = []
        self._task: asyncio.Task | None = None

    async def _run(self) -> None:
        while True:
            t = time.perf_counter_ns()
            await asyncio.sleep(PROBE_S)
            self.lags.append(time.perf_counter_ns() - t - int(PROBE_S * 1e9))

    def start(self) -> None:
        self.lags = []
        self._task = asyncio.get_running_loop().create_task(self._run(), name="bench:probe")

    async def stop(self) -> np.ndarray:
        assert self._task is not None
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        return np.asarray(self.lags, dtype=float) / 1e6  # ms


def lag_figures(lag_ms: np.ndarray) -> dict:
    return {"p50_ms": round(float(np.median(lag_ms)), 3), "p99_ms": round(float(np.percentile(lag_ms, 99)), 3),
            "p999_ms": round(float(np.percentile(lag_ms, 99.9)), 3), "max_ms": round(float(lag_ms.max()), 3),
            "over_2ms_pct": round(float((lag_ms > 2.0).mean() * 100), 3),
            "over_5ms_pct": round(float((lag_ms > 5.0).mean() * 100), 3), "wakeups": int(lag_ms.size)}


async def phase(name: str, mode: str, calls: list[Callable[[], Awaitable[object]]], rounds: int) -> dict:
    probe = Probe()
    probe.start()
    await asyncio.sleep(0.05)
    durations = []
    began = time.perf_counter()
    for _ in range(rounds):
        for call in calls:
            t = time.perf_counter_ns()
            await call()
            durations.append((time.perf_counter_ns() - t) / 1e6)
            await asyncio.sleep(0)  # the next request is another task: the loop turns in between
    wall = time.perf_counter() - began
    await asyncio.sleep(0.01)  # the probe's last wake-up, however late, is counted
    lag = await probe.stop()
    d = np.asarray(durations)
    row = {"workload": name, "mode": mode, "calls": len(durations), "wall_s": round(wall, 3),
           "call_ms": {"median": round(float(np.median(d)), 2), "p99": round(float(np.percentile(d, 99)), 2),
                       "max": round(float(d.max()), 2)},
           "lag": lag_figures(lag)}
    print(f"{name:13s} {mode:7s}: {len(durations):4d} calls, {row['call_ms']['median']:7.2f} ms median | loop lag "
          f"p50 {row['lag']['p50_ms']:.3f}  p99 {row['lag']['p99_ms']:.3f}  max {row['lag']['max_ms']:.3f} ms, "
          f"{row['lag']['over_5ms_pct']:.2f} % of wake-ups > 5 ms")
    return row


def _no_jobs(*args: object) -> asyncio.Task:
    raise AssertionError("the bench started a catheter job")


def workloads(config: ArmmConfig, service: CatheterService, worker: Worker | None
              ) -> dict[str, list[Callable[[], Awaitable[object]]]]:
    """The planning calls, in the worker, or on the loop (``worker`` None)."""
    arm = InlineArm(config)

    def deflect(angle: float, standoff: float | None) -> Callable[[], Awaitable[object]]:
        async def run() -> object:
            if worker is not None:
                plan = await service.plan_deflection_off_loop(angle, None, standoff)
                return await service._choose_roll(arm, plan)
            plan = await asyncio.to_thread(service.plan_deflection, angle, None, standoff)
            return roll_search(arm.kin, arm.kin.q, plan.coil, ROLLS_RAD)
        return run

    rng = np.random.default_rng(11)
    R_true = rotvec_to_matrix(np.array([0.05, -0.02, 1.2]))

    def fit(n: int) -> Callable[[], Awaitable[object]]:
        source = rng.uniform(-0.6, 0.6, (n, 3))
        target = source @ R_true.T + np.array([0.2, -0.1, 0.05]) + rng.normal(0, 2e-4, (n, 3))
        if worker is None:
            async def here() -> object:
                return fit_registration(source, target, 0.01)
            return here

        async def there() -> object:
            return await worker.fit_registration(source, target, 0.01)
        return there

    R_tool = rotvec_to_matrix(np.asarray(config.tracking.registration.tool_rotvec_rad))
    points = [np.asarray(p) * 1e-3 for p in config.tracking.registration.reference_points_mm]
    points += [arm.kin.base[:3, 3] + np.array(far) for far in ((1.6, 0, 0.3), (0, 1.7, 0.2), (-1.5, -0.8, 0.5),
                                                                (0.9, 0.9, 1.4))]
    spec, q_current = kinematics_spec(arm.config), arm.kin.q

    def reach(p: np.ndarray) -> Callable[[], Awaitable[object]]:
        if worker is None:
            async def here() -> object:
                return await arm.solve_reachability(p, R_tool)
            return here

        async def there() -> object:
            return await worker.reachability_of(spec, q_current, p, R_tool)
        return there

    return {"deflection": [deflect(a, s) for a, s in DEFLECTIONS],
            "registration": [fit(n) for n in PAIRS],
            "reachability": [reach(p) for p in points]}


async def run(rounds: int) -> dict:
    config = ArmmConfig.model_validate(load_config(CONFIG).model_dump())
    load_before = os.getloadavg()
    worker = Worker(timeout_s=120.0)
    started = time.perf_counter()
    await worker.start()
    start_s = time.perf_counter() - started
    print(f"planning worker warm in {start_s:.2f} s (pid {worker.pids})")
    try:
        rows = [await phase("idle", "-", [lambda: asyncio.sleep(0.25)], 8)]
        # the service for its plans alone: no arm of its own (the InlineArm is passed to it), inert devices
        service = CatheterService(config.catheter, config.coil, config.cid, arms={}, amplifier=MockAmplifier(),
                                  cid=MockInsertionDevice(), world=Latest(), events=EventLog(), start_job=_no_jobs,
                                  estop_latched=lambda: False, worker=worker)
        inline, off = workloads(config, service, None), workloads(config, service, worker)
        for name in inline:
            for call in off[name]:  # the worker builds its models at the first call: not measured
                await call()
            rows.append(await phase(name, "on the loop", inline[name], rounds))
            rows.append(await phase(name, "worker", off[name], rounds))
    finally:
        await worker.close()
    return {"rounds": rounds, "probe_sleep_ms": PROBE_S * 1e3, "worker_start_s": round(start_s, 3),
            "load_average_before": [round(v, 2) for v in load_before],
            "load_average_after": [round(v, 2) for v in os.getloadavg()], "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3, help="repetitions of each workload's calls")
    parser.add_argument("--uvloop", action="store_true", help="on uvloop (what uvicorn runs the daemon on)")
    args = parser.parse_args()
    if args.uvloop:
        import uvloop

        figures = uvloop.run(run(args.rounds))
    else:
        figures = asyncio.run(run(args.rounds))
    save("loop_lag_uvloop" if args.uvloop else "loop_lag", {"loop": "uvloop" if args.uvloop else "asyncio",
                                                             **figures})


if __name__ == "__main__":
    main()
