"""120 seeded randomised closed-loop scenes on the simulated hardware (tests/scenes.py): static
boxes between TCP and target, boxes crossing at up to 0.3 m/s, 5 mm breathing, the other arm
crossing, the hand intruding. Zero collisions; clearance to static obstacles ≥ r1 − 2 mm; every
hand intrusion ends in emergency standby before its sphere is breached (the compiled step, the
daemon's default). The same, on fewer scenes, with the Python reference step and with the fcl
distance backend."""

from __future__ import annotations

import numpy as np

from tests.scenes import KINDS, SceneResult, run_batch

R1 = 0.030


def check_safety(results: list[SceneResult]) -> dict[str, list[SceneResult]]:
    """Zero collisions, static clearance ≥ r1 − 2 mm, every hand intrusion met by standby in time;
    the results by kind."""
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
    return by_kind


def test_a_hundred_and_twenty_random_scenes() -> None:
    by_kind = check_safety(run_batch(120, first_seed=1000))
    # Reach rate is a measured figure (a potential field has local minima). With the detour
    # weighted by the straight way's clearance the 1000-scene bench (bench/scenes.py, where the
    # rate is judged) reaches 0.985–1.0 of every kind (0.90–0.935 before); here, 24 scenes a kind
    # (the suite's time: 200 took 67 s), three misses in a kind (below 0.9) are a regression, not
    # noise (at 0.985, three of 24 happen once in ≈ 200 runs).
    for kind in ("static", "moving", "breathing", "crossing"):
        rate = np.mean([r.reached for r in by_kind[kind]])
        assert rate >= 0.9, f"{kind}: reach rate {rate:.2f}"


def test_scenes_with_the_fcl_distance_backend() -> None:
    """The same closed loop with python-fcl answering the distances (25 of the scenes above, 5 a
    kind: the fcl backend is the second opinion, not the one the daemon runs by default)."""
    by_kind = check_safety(run_batch(25, first_seed=1000, distance_backend="fcl"))
    for kind in ("static", "moving", "breathing", "crossing"):
        assert all(r.reached for r in by_kind[kind]), [(r.seed, r.final_error_m) for r in by_kind[kind]]


def test_scenes_with_the_python_reference_step() -> None:
    """The same closed loop through the Python reference of the step (planner.backend: python),
    on 25 of the scenes above."""
    by_kind = check_safety(run_batch(25, first_seed=1000, backend="python"))
    for kind in ("static", "moving", "breathing", "crossing"):
        assert all(r.reached for r in by_kind[kind]), [(r.seed, r.final_error_m) for r in by_kind[kind]]


def test_a_scene_unlinks_the_shared_memory_its_system_made() -> None:
    """A scene's System is built and never run (the scene drives its arms): the scene releases
    its cycle rings itself, so a batch of 200 leaves nothing for the resource tracker at exit."""
    from pathlib import Path

    from tests.scenes import Scene

    scene = Scene(0, KINDS[0])
    blocks = scene.system.blocks
    names = [ring.shm.name for ring in blocks.cycles.values()] + [blocks.world.name]
    names += [block.name for block in blocks.geometry.values()]
    assert names and all((Path("/dev/shm") / name).exists() for name in names)
    scene.run(duration_s=0.2)
    assert not [name for name in names if (Path("/dev/shm") / name).exists()]
