"""200 seeded randomised closed-loop scenes on the simulated hardware (tests/scenes.py): static
boxes between TCP and target, boxes crossing at up to 0.3 m/s, 5 mm breathing, the other arm
crossing, the hand intruding. Zero collisions; clearance to static obstacles ≥ r1 − 2 mm; every
hand intrusion ends in emergency standby before its sphere is breached."""

from __future__ import annotations

import numpy as np

from tests.scenes import KINDS, run_batch

R1 = 0.030


def test_two_hundred_random_scenes() -> None:
    results = run_batch(200, first_seed=1000)
    by_kind = {kind: [r for r in results if r.kind == kind] for kind in KINDS}
    report = []
    for kind, rs in by_kind.items():
        reached = [r for r in rs if r.reached]
        times = [r.time_to_reach_s for r in reached if r.time_to_reach_s is not None]
        report.append(f"{kind}: {len(reached)}/{len(rs)} reached, "
                      f"median {np.median(times) if times else float('nan'):.2f} s, "
                      f"min distance {min(r.min_distance_m for r in rs) * 1e3:.1f} mm")
    print("\n".join(report))
    collided = [(r.seed, r.kind, round(r.min_distance_m * 1e3, 1)) for r in results if r.collided]
    assert not collided, collided
    static = [r for r in results if r.kind in ("static", "breathing")]
    too_close = [(r.seed, round(r.min_static_clearance_m * 1e3, 1)) for r in static
                 if r.min_static_clearance_m < R1 - 0.002]
    assert not too_close, too_close
    for r in by_kind["hand"]:
        assert r.hand_standby and r.standby_before_breach and not r.hand_breached, r
    # Reach rate is a measured figure (SPEC §6: a potential field has local minima). With the detour
    # weighted by the straight way's clearance the 1000-scene bench reaches 0.985–1.0 of every kind
    # (0.90–0.935 before): a drop below 0.95 here (40 scenes a kind) is a regression, not noise.
    for kind in ("static", "moving", "breathing", "crossing"):
        rate = np.mean([r.reached for r in by_kind[kind]])
        assert rate >= 0.95, f"{kind}: reach rate {rate:.2f}"
