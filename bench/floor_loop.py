"""The machine's floor for a 2 ms control loop: a bare loop of the arm loop's shape — a process of
its own, woken every 2 ms, ≈ 200 µs of numpy work — and the fraction of its periods it overran
(its work ended after the next period began). Run beside the daemon under the same load, at the
same priority, it says which misses are the machine's and which are the daemon's.

    python -m bench.floor_loop [--seconds 30] [--fifo PRIORITY]   # prints one JSON line
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def work(a: np.ndarray, rounds: int) -> float:
    x = 0.0
    for _ in range(rounds):
        x += float((a @ a).trace())
    return x


def calibrate(a: np.ndarray, target_s: float = 200e-6) -> int:
    rounds = 1
    while True:
        t = time.perf_counter()
        for _ in range(20):
            work(a, rounds)
        per = (time.perf_counter() - t) / 20
        if per >= target_s:
            return rounds
        rounds = max(rounds + 1, int(rounds * target_s / max(per, 1e-9)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--fifo", type=int, default=0, help="SCHED_FIFO priority (0: normal)")
    parser.add_argument("--period-ms", type=float, default=2.0)
    args = parser.parse_args()
    policy = "SCHED_OTHER"
    if args.fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
            policy = "SCHED_FIFO"
        except OSError as exc:
            policy = f"SCHED_OTHER (FIFO refused: {exc})"
    a = np.random.default_rng(1).standard_normal((24, 24))
    rounds = calibrate(a)
    period = args.period_ms / 1e3
    n = int(args.seconds / period)
    overruns = 0
    work_us = np.zeros(n)
    wake_late_us = np.zeros(n)
    next_t = time.monotonic() + period
    for i in range(n):
        delay = next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        woke = time.monotonic()
        wake_late_us[i] = (woke - next_t) * 1e6
        work(a, rounds)
        done = time.monotonic()
        work_us[i] = (done - woke) * 1e6
        if done > next_t + period:
            overruns += 1
        next_t += period
        if next_t < done:  # skip the periods already lost, as a robot's state stream would
            next_t += period * int((done - next_t) / period + 1)
    print(json.dumps({"policy": policy, "periods": n, "overruns": overruns, "overrun_rate": round(overruns / n, 6),
                      "work_us": {"p50": round(float(np.median(work_us)), 1),
                                  "p99": round(float(np.percentile(work_us, 99)), 1)},
                      "wake_late_us": {"p50": round(float(np.median(wake_late_us)), 1),
                                       "p99": round(float(np.percentile(wake_late_us, 99)), 1)}}), flush=True)


if __name__ == "__main__":
    main()
