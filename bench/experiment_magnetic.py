"""Experiment 1 in full (seven branches, three trajectories, three trials each) against
``armm-server`` on config.yaml's simulated hardware — the run ``armm-experiment 1`` makes, as a
bench: per trajectory its Table 2 rows and the branches' figures (coil pose error, tip angle
error against the simulation's truth, current, field, clearance), beside the report folder.

    python -m bench.experiment_magnetic [--control-rate 500|125] [--quick]
"""

from __future__ import annotations

import argparse
import json

from bench.common import save
from bench.experiment_collaborative import run_experiment


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--control-rate", type=int, default=500, choices=(125, 500))
    parser.add_argument("--quick", action="store_true", help="the suite's shortened run")
    args = parser.parse_args()
    code, seconds, out = run_experiment(1, args.control_rate, ["--quick"] if args.quick else [])
    results = json.loads((out / "results.json").read_text())
    keep = ("trajectory", "trial", "branch", "angle_deg", "achieved_deg", "achieved_span_deg", "predicted_deg",
            "standoff_mm", "current_a", "field_mt", "field_at_tip_mt", "coil_error_mm", "coil_angle_error_deg",
            "insertion_error_pct", "min_clearance_mm", "seconds", "refused")
    figures = {"exit_status": code, "seconds": round(seconds, 1), "report": str(out / "report.md"),
               "complete": results["complete"], "stopped_because": results["stopped_because"],
               "summary": results["summary"], "branches": [{k: b[k] for k in keep} for b in results["branches"]]}
    for traj, s in results["summary"]["trajectories"].items():
        print(f"trajectory {traj}: tracking {s['tracking_mm']}, planner {s['planner_mm']}, tip angle error "
              f"{s['angle_error_deg']}, coil {s['coil_error_mm']}, in branch {s['in_branch']} of {s['branches']}")
    save("experiment_magnetic", figures)


if __name__ == "__main__":
    main()
