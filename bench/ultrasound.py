"""The ultrasound view: what a frame costs and how well the tip is found (simulators/ultrasound.py,
planner/ultrasound.py), on the simulated phantom.

1. **frame time**: a B-mode frame with the probe still (the tissue's scatter field kept) and
   moving (rebuilt every frame), and the PNG encoding of one;
2. **detection time**: the template matched in the window around a prediction, and over the
   whole frame;
3. **detection error**: ``--trials`` tips at random in the tube's lumen, at random angles to the
   image plane and offsets from it, the probe turned at random about its beam: the distance from
   the detection to where the tip's axis truly crosses the plane (mm), found rate; and the false
   detections on as many frames with the tip out of the slice.

    python -m bench.ultrasound [--trials 200] [--seed 1]
"""

from __future__ import annotations

import argparse
import math
import time

import cv2
import numpy as np

from bench.common import save
from planner.ultrasound import detect_tip, global_to_pixel, pixel_to_global, tip_template
from simulators.ultrasound import BModeSimulator, Tip

PHANTOM = np.eye(4)


def probe_above(x_m: float = 0.0, y_m: float = 0.0, turn_rad: float = 0.0) -> np.ndarray:
    c, s = math.cos(turn_rad), math.sin(turn_rad)
    x_axis, z_axis = np.array([s, c, 0.0]), np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x_axis, np.cross(z_axis, x_axis), z_axis])
    T[:3, 3] = [x_m, y_m, 0.060]
    return T


def template(sim: BModeSimulator, radius_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    im = sim.imaging
    sx, sz = im.pixel_mm
    fwhm = 2.0 * math.sqrt(2.0 * math.log(2.0))
    return tip_template((im.axial_fwhm_mm / fwhm / sz, im.lateral_fwhm_mm / fwhm / sx),
                        (radius_mm / sz, radius_mm / sx))


def timed(fn, repeats: int) -> dict:
    samples = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - started)
    ms = np.array(samples) * 1e3
    return {"median_ms": round(float(np.median(ms)), 3), "p95_ms": round(float(np.percentile(ms, 95)), 3)}


def run(args: argparse.Namespace) -> dict:
    sim = BModeSimulator()
    tip = Tip(np.array([0.0, 0.0, 0.040]), np.array([1.0, 0.0, 0.0]))
    still = probe_above()
    sim.image(still, PHANTOM, tip)
    moving = iter(probe_above(x_m=1e-4 * k) for k in range(10_000))
    image = sim.image(still, PHANTOM, tip)
    tmpl = template(sim)
    u, v, _ = global_to_pixel(sim.image_to_probe, still, tip.position)
    figures = {
        "image": {"rows": sim.imaging.rows, "columns": sim.imaging.columns},
        "frame_still": timed(lambda: sim.image(still, PHANTOM, tip), 50),
        "frame_moving": timed(lambda: sim.image(next(moving), PHANTOM, tip), 30),
        "png_encode": timed(lambda: cv2.imencode(".png", image), 50),
        "detect_window": timed(lambda: detect_tip(image, tmpl, (u + 5, v + 5), 40), 100),
        "detect_whole_frame": timed(lambda: detect_tip(image, tmpl, None), 30),
    }
    rng = np.random.default_rng(args.seed)
    errors, found, false_found = [], 0, 0
    lumen = sim.phantom.tube_inner_radius_mm - 1.0  # the tip's centre stays a radius inside the lumen
    for _ in range(args.trials):
        r, a = lumen * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
        d = np.array([1.0, rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1)])
        d /= np.linalg.norm(d)
        centre = np.array([rng.uniform(-2.0, 2.0), r * math.cos(a), 40.0 + r * math.sin(a)]) * 1e-3
        probe = probe_above(turn_rad=math.radians(rng.uniform(-30, 30)))
        t = Tip(centre, d)
        normal, origin = probe[:3, 1], probe[:3, 3]
        crossing = centre + float(normal @ (origin - centre)) / float(normal @ d) * d
        pu, pv, _ = global_to_pixel(sim.image_to_probe, probe, crossing + rng.normal(0, 0.002, 3))
        hit = detect_tip(sim.image(probe, PHANTOM, t), tmpl, (pu, pv))
        if hit.found:
            found += 1
            point = pixel_to_global(sim.image_to_probe, probe, hit.u, hit.v)
            errors.append(float(np.linalg.norm(point - crossing)) * 1e3)
        away = Tip(centre + np.array([0.008, 0.0, 0.0]), d)  # 8 mm out of the slice
        if detect_tip(sim.image(probe, PHANTOM, away), tmpl, (pu, pv)).found:
            false_found += 1
    e = np.array(errors) if errors else np.array([np.nan])
    figures["detection"] = {
        "trials": args.trials, "found_rate": round(found / args.trials, 4),
        "error_mm": {"median": round(float(np.median(e)), 4), "p95": round(float(np.percentile(e, 95)), 4),
                     "max": round(float(e.max()), 4), "rms": round(float(np.sqrt(np.mean(e ** 2))), 4)},
        "false_detections_tip_out_of_slice": false_found}
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    figures = run(args)
    save("ultrasound", figures)


if __name__ == "__main__":
    main()
