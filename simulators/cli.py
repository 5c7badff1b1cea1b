"""``armm-sim``: run a simulator on its own.

``armm-sim ur`` runs the kinematic UR controller model (the core the RTDE simulator wraps) under a
constant speedj for a while and prints its state as JSON lines: a quick way to see the model's
ramping, speed limits and protective stop. The wire protocols (RTDE, NatNet, CiA 402, Dynamixel)
and their subcommands come with the protocol simulators.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from simulators.ur_controller import URControllerModel


def _run_ur(args: argparse.Namespace) -> int:
    model = URControllerModel(args.model, np.array(args.q0), args.rate, watchdog_s=args.duration + 1.0)
    model.speedj(np.array(args.qd), args.acceleration)
    ticks = int(args.duration * args.rate)
    every = max(1, int(args.rate / args.print_hz))
    start = time.monotonic()
    for k in range(1, ticks + 1):
        state = model.tick()
        if k % every == 0 or state.protective_stop:
            print(json.dumps({"t_s": round(state.time_s, 4), "q_rad": state.q.round(5).tolist(),
                              "qd_rad_s": state.qd.round(5).tolist(), "protective_stop": state.protective_stop,
                              "reason": model.protective_stop_reason}), flush=True)
        if state.protective_stop:
            return 1
        if args.realtime:
            time.sleep(max(0.0, start + k / args.rate - time.monotonic()))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="armm-sim", description="Run an ARMM simulator on its own.")
    sub = parser.add_subparsers(dest="device", required=True)
    ur = sub.add_parser("ur", help="the kinematic UR controller model under a constant speedj")
    ur.add_argument("--model", choices=["ur5", "ur10"], default="ur10")
    ur.add_argument("--rate", type=float, default=500.0, help="controller rate, Hz (125 CB3, 500 e-Series)")
    ur.add_argument("--q0", type=float, nargs=6, default=[0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
    ur.add_argument("--qd", type=float, nargs=6, default=[0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    ur.add_argument("--acceleration", type=float, default=1.0)
    ur.add_argument("--duration", type=float, default=2.0)
    ur.add_argument("--print-hz", type=float, default=10.0)
    ur.add_argument("--realtime", action="store_true", help="pace the ticks on the wall clock")
    args = parser.parse_args(argv)
    if args.device == "ur":
        return _run_ur(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
