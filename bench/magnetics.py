"""Magnetic actuation figures (docs/algorithms.md: magnetic actuation).

1. Fit quality of the shipped 1 A field map per representation and order, on the same data
   (RMSE, mean relative error, max error; paper: 1.35 mT, 2.34 %), and each fit against the
   noise-free coil model on points it was not fitted on (what the fit gets wrong, not the noise).
2. Time to evaluate field + gradient at one point (median, p99), and a planning step (the current
   for an angle) and a forward solve (the angle for a current).
3. The seven branch angles of experiment 1: the coil pose, current, field at the tip, force and
   predicted angle for each, with the daemon's default catheter.

    python -m bench.magnetics
"""

from __future__ import annotations

import math
import time

import numpy as np

from armm_server.config import CatheterConfig
from bench.common import percentiles_us, save
from planner.magnetics import (
    REPRESENTATIONS,
    CoilModel,
    DeflectionModel,
    FieldFit,
    coil_pose,
    plan_current,
    read_field_map,
)

MAP = "armm_server/data/coil_field_map_1A.csv"
BRANCH_ANGLES_DEG = (15.0, 25.0, 35.0, 45.0, 55.0, 65.0, 75.0)  # seven take-off angles of the mockup
PAPER = {"rmse_mT": 1.35, "mean_relative_error_pct": 2.34}
LEADS_DEG = (0.0, 10.0, 20.0, 30.0, 45.0)  # the daemon's default catheter.field_leads_deg
STANDOFFS = (0.03, 0.025, 0.02)  # m: the default stand-off, then closer (≥ catheter.min_standoff_mm)


def fit_quality() -> list[dict]:
    data = read_field_map(MAP)
    model = CoilModel()
    rng = np.random.default_rng(3)
    n = 2000
    phi = rng.uniform(0, 2 * np.pi, n)
    rho = rng.uniform(0, 0.1, n)
    held_out = np.stack([rho * np.cos(phi), rho * np.sin(phi), rng.uniform(0.01, 0.2, n)], axis=1)
    truth = model.field(held_out)
    rows = []
    for representation in REPRESENTATIONS:
        for order in (3, 5, 7, 9):
            fit = FieldFit.fit(*data, representation, order)
            error = np.linalg.norm(fit.field_at(held_out, check=False) - truth, axis=1)
            rows.append({"representation": representation, "order": order,
                         **{k: round(v, 4) if isinstance(v, float) else v for k, v in fit.stats.items()},
                         "vs_model_rmse_mT": round(float(np.sqrt((error ** 2).mean()) * 1e3), 4),
                         "vs_model_max_mT": round(float(error.max() * 1e3), 4),
                         "coefficients": int(fit.coefficients.size)})
            print(f"{representation:9s} order {order}: RMSE {rows[-1]['rmse_mT']:.4f} mT, relative "
                  f"{rows[-1]['mean_relative_error_pct']:.2f} %, max {rows[-1]['max_error_mT']:.3f} mT; vs the "
                  f"model {rows[-1]['vs_model_rmse_mT']:.4f} mT RMS")
    return rows


def timing(fit: FieldFit, model: DeflectionModel) -> dict:
    p = np.array([0.01, -0.005, 0.05])
    samples = []
    for _ in range(3000):
        t = time.perf_counter_ns()
        fit.field_and_gradient(p)
        samples.append(time.perf_counter_ns() - t)
    B1, G1 = fit.field_and_gradient(np.array([0.0, 0.0, 0.03]))
    plan, forward = [], []
    for k in range(200):
        angle = math.radians(10 + k % 60)
        t = time.perf_counter_ns()
        current = model.current_for(angle, angle + math.radians(20), B1, G1, 6.0)
        plan.append(time.perf_counter_ns() - t)
        t = time.perf_counter_ns()
        model.tip_angle(-3.0 if current is None else current, angle + math.radians(20), B1, G1)
        forward.append(time.perf_counter_ns() - t)
    return {"field_and_gradient": percentiles_us(samples[100:]), "current_for_angle": percentiles_us(plan),
            "angle_for_current": percentiles_us(forward)}


def branches(fit: FieldFit, model: DeflectionModel, limit: float = 6.0) -> list[dict]:
    """The default catheter frame of config.yaml: base at (-300, -100, 150) mm along +y, bending
    towards +z; for each angle the least-current field direction among the default leads."""
    anchor = np.array([-0.3, -0.1, 0.15])
    e1, e2 = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    out = []
    for angle_deg in BRANCH_ANGLES_DEG:
        angle = math.radians(angle_deg)
        for standoff in STANDOFFS:  # the default first; closer when the current limit binds there
            best, _ = plan_current(model, fit, angle, [angle + math.radians(lead) for lead in LEADS_DEG], standoff,
                                   limit)
            if best is not None:
                break
        if best is None:
            out.append({"angle_deg": angle_deg, "reachable": False})
            continue
        B1, G1 = fit.field_and_gradient(np.array([0.0, 0.0, standoff]))
        current, beta = best.current, best.field_direction
        theta = float(best.path[-1])
        tip = anchor + model.magnet_position(theta)[0] * e1 + model.magnet_position(theta)[1] * e2
        T = coil_pose(tip, math.cos(beta) * e1 + math.sin(beta) * e2, standoff)
        force = model.force(theta, current, beta, B1, G1)
        out.append({"angle_deg": angle_deg, "reachable": True, "standoff_mm": round(standoff * 1e3, 1),
                    "current_a": round(current, 4),
                    "field_direction_deg": round(math.degrees(beta), 2),
                    "field_at_tip_mT": round(abs(current * B1[2]) * 1e3, 3),
                    "force_mN": round(float(np.hypot(*force)) * 1e3, 3),
                    "predicted_angle_deg": round(math.degrees(theta), 4),
                    "coil_position_mm": (T[:3, 3] * 1e3).round(2).tolist(), "coil_axis": T[:3, 2].round(4).tolist()})
        print(f"branch {angle_deg:4.0f}° at {standoff * 1e3:.0f} mm: {current:+.3f} A, field "
              f"{out[-1]['field_at_tip_mT']:.2f} mT along {out[-1]['field_direction_deg']:.0f}°, coil at "
              f"{out[-1]['coil_position_mm']} mm, predicted {out[-1]['predicted_angle_deg']:.3f}°")
    return out


def main() -> None:
    rows = fit_quality()
    fit = FieldFit.fit(*read_field_map(MAP), "multipole", 7)
    catheter = CatheterConfig()  # the daemon's default catheter
    model = DeflectionModel(catheter.bending_stiffness_nm2, catheter.free_length_mm * 1e-3,
                            catheter.magnet_moment_am2, catheter.magnet_length_mm * 1e-3)
    save("magnetics", {"map": MAP, "paper": PAPER, "fits": rows, "timing": timing(fit, model),
                       "experiment1_branches": {"standoffs_tried_mm": [s * 1e3 for s in STANDOFFS], "model": {
                           "bending_stiffness_nm2": model.bending_stiffness, "free_length_mm": model.free_length * 1e3,
                           "magnet_moment_am2": model.magnet_moment}, "rows": branches(fit, model)}})


if __name__ == "__main__":
    main()
