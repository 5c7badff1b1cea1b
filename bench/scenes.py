"""The randomised closed-loop batch at scale (docs/algorithms.md: the paper's experiments, random scenes).

1000 seeded scenes of tests/scenes.py (static boxes between TCP and target, boxes crossing at up
to 0.3 m/s, 5 mm breathing, both arms swapping sides, the hand intruding), at the CB3 rate of
125 Hz: collisions, minimum clearance, reach rate, time to reach and the TCP error at the goal.

    python -m bench.scenes [--scenes 1000] [--rate 125]
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from bench.common import save
from tests.scenes import KINDS, run_batch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=1000)
    parser.add_argument("--rate", type=int, default=125)
    args = parser.parse_args()
    logging.getLogger("armm").setLevel(logging.ERROR)  # the scenes' transitions are counted, not printed
    started = time.perf_counter()
    results = run_batch(args.scenes, first_seed=50_000, rate_hz=args.rate)
    elapsed = time.perf_counter() - started
    per_kind = {}
    for kind in KINDS:
        rs = [r for r in results if r.kind == kind]
        reached = [r for r in rs if r.reached]
        errors = np.array([r.final_error_m for r in reached])
        per_kind[kind] = {
            "scenes": len(rs),
            "collisions": sum(r.collided for r in rs),
            "reach_rate": round(len(reached) / max(len(rs), 1), 3),
            "time_to_reach_s_median": round(float(np.median([r.time_to_reach_s for r in reached])), 3)
            if reached else None,
            "min_distance_mm": round(min(r.min_distance_m for r in rs) * 1e3, 2),
            "min_static_clearance_mm": round(min(r.min_static_clearance_m for r in rs) * 1e3, 2)
            if kind in ("static", "breathing") else None,
            "tcp_rmse_at_goal_mm": round(float(np.sqrt(np.mean(errors**2))) * 1e3, 3) if reached else None,
            "qp_failures": sum(r.qp_failures for r in rs),
            "hand_standby_before_breach": sum(r.standby_before_breach and r.hand_standby for r in rs)
            if kind == "hand" else None,
            "hand_breaches": sum(r.hand_breached for r in rs) if kind == "hand" else None,
        }
    save("scenes", {"scenes": args.scenes, "rate_hz": args.rate, "wall_time_s": round(elapsed, 1),
                    "collisions_total": sum(r.collided for r in results), "by_kind": per_kind})


if __name__ == "__main__":
    main()
