"""Moving obstacles: the margin against obstacle speed, the velocity feed-forward and the latency
from tracker frame to command (docs/algorithms.md: joint velocities: both count).

A box is driven straight at the UR10's coil while the arm holds its pose; the planner sees the
box ``latency`` late (its position and velocity as the tracker last reported them), without the
obstacle-velocity feed-forward of the damper rows, with it, and with it plus the latency
compensation (the rows judge the box where it will be), at 500 Hz on an ideal velocity-tracking
arm. Reported: the smallest clearance reached (r1 = 30 mm is the margin).

    python -m bench.latency
"""

from __future__ import annotations

import numpy as np

from bench.common import save
from planner.avoidance import box_input
from planner.step import Target
from tests.unit.test_avoidance import DT, Q0, make_planner


def run(speed: float, latency_s: float, feed_forward: bool, compensate: bool, seconds: float = 2.0) -> float:
    planner = make_planner()
    planner.latency_s = latency_s if compensate else 0.0
    kin = planner.kin
    q, qd = Q0.copy(), np.zeros(6)
    kin.update(q)
    T = kin.forward(q)
    target = Target(T[:3, 3].copy(), T[:3, :3])
    half = np.array([0.05, 0.05, 0.05])
    start = T[:3, 3] + np.array([0.0, -0.45, 0.0])
    velocity = np.array([0.0, speed, 0.0])
    drive = 0.5 / speed  # the box travels 0.5 m, then stops
    clearance = np.inf
    for k in range(int(seconds / DT)):
        t = k * DT
        seen = max(t - latency_s, 0.0)
        center_seen = start + velocity * min(seen, drive)
        moving = velocity if seen < drive and feed_forward else np.zeros(3)
        kin.update(q)
        result = planner.step(target, [box_input("BOX", center_seen, np.eye(3), half, moving)], qd, DT)
        # the true clearance, against where the box really is now
        true = planner.pairs([box_input("BOX", start + velocity * min(t, drive), np.eye(3), half)])
        if true:
            clearance = min(clearance, min(p.distance for p in true))
        qd = result.qd
        q = q + qd * DT
    return float(clearance)


def main() -> None:
    rows = []
    for speed in (0.25, 0.5):
        for latency in (0.0, 0.025, 0.05):
            for ff, compensate in ((False, False), (True, False), (True, True)):
                c = run(speed, latency, ff, compensate)
                rows.append({"speed_m_s": speed, "latency_ms": latency * 1e3, "feed_forward": ff,
                             "latency_compensated": compensate, "min_clearance_mm": round(c * 1e3, 2),
                             "held_r1": c >= 0.030 - 0.002})
    save("latency", {"rate_hz": 1 / DT, "r1_mm": 30.0, "runs": rows})


if __name__ == "__main__":
    main()
