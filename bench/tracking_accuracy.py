"""Tracking accuracy as the paper's Table 2, from the camera-rig model (docs/algorithms.md: optical tracking).

The arterial mockup (a 4-marker rigid body) is tracked by the 8-camera rig while the UR10 sweeps
its coil over it (occluding cameras now and then) and the UR5 holds it:

- ``static``: the mockup still, no breathing, the arms still;
- ``trajectory 1``: the mockup in place, breathing 5 mm (sine along z, period 4 s);
- ``trajectory 2``: displaced 100 mm horizontally, breathing;
- ``trajectory 3``: displaced 100 mm vertically, breathing.

Three trials each (different noise seeds and calibrations), for two error models: ``default``,
the daemon's simulated tracker as configured (0.1 px, a good wanding, one frame of latency,
0.3 mm marker placement), and ``paper stack``, the terms most likely behind the paper's figures
on a rig of that kind: a ~33 ms tracker-to-robot asynchrony, a 0.4 mm
calibration bias and 1.5 mm marker / shape error, whose effect on the body's origin changes as
the sweeping coil hides one marker or another. The 3-D reconstruction error is the
distance between the reported body position and ground truth: ``delivered`` against where the
body is when the frame reaches the daemon (what the planner has to live with: reconstruction +
calibration bias + latency), ``exposure`` against where it was at the exposure (reconstruction
and bias alone). Beside it: the triangulation floor for 2, 4 and 8 cameras (noise only), and the
processing time of one frame with 30 markers and 8 cameras against the 8.3 ms frame budget.

    python -m bench.tracking_accuracy [--seconds 20]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from bench.common import percentiles_us, save
from planner.kinematics import ArmKinematics
from planner.se3 import rotvec_to_matrix, transform_from_rotvec
from planner.triangulation import CameraSet, triangulate
from simulators.camera_rig import CameraRigTracker, ErrorModel, load_rig
from simulators.ur_controller import URControllerModel
from simulators.world import Motion, SimArm, SimBody, SimWorld

RATE = 120.0
PAPER = {
    "static": {"mean_mm": 0.5, "std_mm": 0.3},
    "dynamic": {"mean_mm": 2.3, "std_mm": 0.6},
    "trajectory 1": {"max_mm": 3.79, "mean_mm": 2.92, "rms_mm": 2.99},
    "trajectory 2": {"max_mm": 2.15, "mean_mm": 1.65, "rms_mm": 1.82},
    "trajectory 3": {"max_mm": 2.58, "mean_mm": 1.98, "rms_mm": 2.07},
}
MOCKUP = np.array([0.05, 0.0, 0.25])  # on the table between the arms, {G}
BREATHING = {"kind": "sine", "axis": (0.0, 0.0, 1.0), "amplitude": 0.005, "period": 4.0}
UR10_Q = np.array([0.0, -1.9, 1.9, -1.57, -1.57, 0.0])
UR5_Q = np.array([3.1416, -1.4, 1.6, -1.77, -1.57, 0.0])


def room(seed: int) -> SimWorld:
    world = SimWorld()
    for name, x, q, tool in (("ur10", -0.65, UR10_Q, 0.18), ("ur5", 0.65, UR5_Q, 0.12)):
        kin = ArmKinematics(name, transform_from_rotvec(np.array([x, 0.0, 0.0]), np.zeros(3)),
                            transform_from_rotvec(np.array([0.0, 0.0, tool]), np.zeros(3)))
        world.arms[name] = SimArm(name, URControllerModel(name, q.copy(), 500.0), kin, name.upper())
    return world


def trajectory(name: str) -> list[Motion]:
    """The mockup's motions, summed: breathing, plus a displacement for trajectories 2 and 3."""
    if name == "static":
        return []
    return [Motion(**BREATHING)]


def place(name: str) -> np.ndarray:
    return MOCKUP + {"trajectory 2": np.array([0.1, 0.0, 0.0]),
                     "trajectory 3": np.array([0.0, 0.0, 0.1])}.get(name, np.zeros(3))


def run(name: str, seconds: float, seed: int, error: ErrorModel) -> dict:
    world = room(seed)
    motions = trajectory(name)
    origin = place(name)
    mockup = SimBody("MOCKUP", origin.copy(), rotvec_to_matrix(np.array([0.0, 0.0, 0.3])), np.zeros((0, 3)))
    world.add_body(mockup)
    rig = CameraRigTracker(world, error=dataclasses.replace(error, seed=seed), rate_hz=RATE)
    sweep = world.arms["ur10"].controller

    def truth(t: float) -> np.ndarray:
        return origin + sum((m.displacement(t, origin) for m in motions), np.zeros(3))

    delivered, exposure, views = [], [], []
    invalid = 0
    frames = int(seconds * RATE)
    for k in range(frames):
        t = k / RATE
        mockup.position = truth(t)  # the summed motion, placed directly (SimBody carries one motion)
        if name != "static":
            sweep.q = UR10_Q + np.array([0.35 * np.sin(2 * np.pi * t / 6.0), 0.15 * np.sin(2 * np.pi * t / 4.0),
                                         0.0, 0.0, 0.0, 0.0])  # the coil visiting poses over the mockup
        sample = {s.name: s for s in rig.measure(t)}["MOCKUP"]
        capture = rig.last_capture
        views.append(float(capture.seen_by["MOCKUP"].mean()))
        if not sample.valid:
            invalid += 1
            continue
        delivered.append(np.linalg.norm(sample.position - truth(t)))
        exposure.append(np.linalg.norm(sample.position - truth(capture.time_s)))
    return {"delivered": np.array(delivered), "exposure": np.array(exposure), "invalid": invalid,
            "frames": frames, "views": float(np.mean(views)), "ghosts": rig.stats["ghosts"]}


def stats_mm(errors: np.ndarray) -> dict[str, float]:
    mm = errors * 1e3
    return {"max_mm": round(float(mm.max()), 3), "mean_mm": round(float(mm.mean()), 3),
            "std_mm": round(float(mm.std()), 3), "rms_mm": round(float(np.sqrt((mm ** 2).mean())), 3)}


def floor(cameras: list[str], sigma_px: float, n: int = 2000) -> float:
    """3-D RMS (mm) of triangulating points near the mockup from these cameras, pixel noise only."""
    all_cameras, _ = load_rig()
    chosen = [c for c in all_cameras if c.name in cameras]
    rig = CameraSet(chosen)
    rng = np.random.default_rng(11)
    X = MOCKUP + rng.uniform(-0.15, 0.15, (n, 3))
    uv = np.stack([c.project(X)[0] for c in chosen], axis=1) + rng.normal(0, sigma_px, (n, len(chosen), 2))
    seen = np.stack([c.in_view(*c.project(X)) for c in chosen], axis=1)
    result = triangulate(rig, uv, seen)
    ok = result.views == len(chosen)
    return round(float(np.sqrt(((result.points[ok] - X[ok]) ** 2).sum(axis=1).mean())) * 1e3, 4)


def frame_time(error: ErrorModel, frames: int = 2000) -> dict:
    """One tracker frame with 30 markers (6 bodies of 4, 2 of 3) and 8 cameras."""
    world = room(0)
    for arm in world.arms.values():  # the arms still occlude; their bodies are not counted
        arm.tool_body = None
    rng = np.random.default_rng(5)
    for k in range(8):
        markers = None
        if k >= 6:
            markers = np.array([[0.0, 0.0, 0.0], [0.05 + 0.02 * k, 0.0, 0.0], [0.0, 0.07 + 0.015 * k, 0.01]])
        world.add_body(SimBody(f"B{k}", rng.uniform([-0.5, -0.3, 0.2], [0.5, 0.3, 0.6]), np.eye(3),
                               np.zeros((0, 3)) if markers is None else markers))
    rig = CameraRigTracker(world, error=error, rate_hz=RATE)
    samples = []
    markers = sum(len(rig.template(b.name, b.markers)) for b in world.bodies.values())
    for k in range(frames):
        started = time.perf_counter_ns()
        rig.measure(k / RATE)
        samples.append(time.perf_counter_ns() - started)
    timing = percentiles_us(samples[100:])
    return {"markers": markers, "cameras": len(rig.cameras), **timing,
            "budget_share_median": round(timing["median_us"] / (1e6 / RATE), 3),
            "budget_share_p99": round(timing["p99_us"] / (1e6 / RATE), 3)}


MODELS = {
    "default": ErrorModel(),
    "paper stack": ErrorModel(latency_frames=4, calibration_position_mm=0.4, marker_placement_mm=1.5),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--trials", type=int, default=3)
    args = parser.parse_args()
    models = {}
    for model, error in MODELS.items():
        table = {}
        dynamic = []
        for name in ("static", "trajectory 1", "trajectory 2", "trajectory 3"):
            runs = [run(name, args.seconds, 100 + trial, error) for trial in range(args.trials)]
            delivered = np.concatenate([r["delivered"] for r in runs])
            exposure = np.concatenate([r["exposure"] for r in runs])
            if name != "static":
                dynamic.append(delivered)
            table[name] = {"delivered": stats_mm(delivered), "exposure": stats_mm(exposure),
                           "valid_share": round(1 - sum(r["invalid"] for r in runs)
                                                / sum(r["frames"] for r in runs), 4),
                           "mean_cameras_per_marker": round(float(np.mean([r["views"] for r in runs])), 2),
                           "paper": PAPER[name]}
            print(f"{model:11s} {name:13s} delivered {table[name]['delivered']}  valid {table[name]['valid_share']}"
                  f"  cameras/marker {table[name]['mean_cameras_per_marker']}")
        table["dynamic (trajectories 1-3)"] = {**stats_mm(np.concatenate(dynamic)), "paper": PAPER["dynamic"]}
        models[model] = {"error_model": dataclasses.asdict(error), "table2": table}
    sigma = MODELS["default"].centroid_noise_px
    floors = {f"{len(c)}_cameras": floor(c, sigma)
              for c in (["2", "6"], ["2", "4", "6", "8"], [str(k) for k in range(1, 9)])}
    save("tracking_accuracy", {
        "rate_hz": RATE,
        "seconds_per_trial": args.seconds,
        "trials": args.trials,
        "models": models,
        "triangulation_floor_rms_mm": {"sigma_px": sigma, **floors},
        "frame_processing": frame_time(MODELS["default"]),
    })


if __name__ == "__main__":
    main()
