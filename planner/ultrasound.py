"""The catheter tip in an ultrasound image: template matching, and the pixel in {G}.

The tip's cross-section shows as a bright blob with an acoustic shadow under it. It is found by
normalised cross-correlation of a template with the image (OpenCV's ``matchTemplate``,
``TM_CCOEFF_NORMED``: invariant to the image's gain and offset), searched only in a window around
where the tip is predicted to be (its plan and insertion say roughly where; a search of the
whole frame would find the tube's bright wall as readily), the peak refined to a fraction of a
pixel by a parabola through it and its neighbours in each direction, and refused below a
score (``min_score``): "not found" is an answer, not a guess.

A pixel (u, v) — column, row — is a point of the probe's frame by the calibration ImageToProbe
(4×4, mm per pixel, as PLUS names it), then of {G} by the probe's pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class TipDetection:
    found: bool
    u: float  # column, px (sub-pixel); NaN when not found
    v: float  # row, px
    score: float  # the peak's normalised cross-correlation, −1 … 1
    brightness: float  # the image's mean (0–255) over the 3 × 3 pixels at the peak
    window: tuple[int, int, int, int]  # the searched window: u0, v0, u1, v1 (px, exclusive ends)


def tip_template(sigma_px: tuple[float, float], radius_px: tuple[float, float], shadow_rows: int = 14,
                 ring_px: float = 3.0, ring: float = 0.25, shadow: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """An analytic template of the tip's echo and the mask of what it compares (float32 both, the
    centre the blob's): the tip's bright cross-section, an ellipse of ``radius_px`` (axial,
    lateral), a ring ``ring_px`` wide around it darker (the vessel's lumen or the gel: anything is
    darker than the tip's echo), and the shadow under it, blurred by the PSF (``sigma_px``:
    axial, lateral). Only the ellipse, the ring and the shadow are compared: a vessel's lumen is
    not centred on the tip, and a template that drew it would pull the match towards its middle."""
    ra, rl = radius_px
    sa, sl = sigma_px
    half_rows = math.ceil(ra + ring_px + 3 * sa) + shadow_rows
    half_cols = math.ceil(rl + ring_px + 3 * sl) + 1
    v, u = np.mgrid[-half_rows:half_rows + 1, -half_cols:half_cols + 1].astype(float)
    disk = (v / max(ra, 0.5)) ** 2 + (u / max(rl, 0.5)) ** 2 <= 1.0
    around = (v / (ra + ring_px)) ** 2 + (u / (rl + ring_px)) ** 2 <= 1.0
    column = (v > 0) & (np.abs(u) <= rl)
    out = np.full(v.shape, ring)
    out[column] = shadow
    out[disk] = 1.0
    out = cv2.GaussianBlur(out, (0, 0), sigmaX=max(sl, 0.3), sigmaY=max(sa, 0.3))
    mask = (around | column).astype(np.float32)
    return out.astype(np.float32), mask


def _parabola(minus: float, centre: float, plus: float) -> float:
    """The offset (−0.5 … 0.5) of a parabola's peak through three equally spaced samples."""
    denominator = minus - 2.0 * centre + plus
    if denominator >= 0.0:  # not a peak (flat or a valley): no refinement
        return 0.0
    return float(np.clip(0.5 * (minus - plus) / denominator, -0.5, 0.5))


def detect_tip(image: np.ndarray, template: tuple[np.ndarray, np.ndarray], predicted_px: tuple[float, float] | None,
               search_px: int = 40, min_score: float = 0.6, min_brightness: float = 230.0) -> TipDetection:
    """The template's best match within ``search_px`` of ``predicted_px`` (u, v), or in the whole
    image when no prediction is given. Found only if its score reaches ``min_score`` and the image
    at the peak is as bright as a tip's echo (``min_brightness``, 0–255): the correlation is blind
    to brightness, and a vessel's wall over its dark lumen has a tip's shape at a tenth of its echo."""
    rows, cols = image.shape
    template, mask = template
    th, tw = template.shape
    cy, cx = th // 2, tw // 2
    if predicted_px is None:
        u0, v0, u1, v1 = 0, 0, cols, rows
    else:
        pu, pv = predicted_px
        u0 = max(0, round(pu) - search_px - cx)
        v0 = max(0, round(pv) - search_px - cy)
        u1 = min(cols, round(pu) + search_px + cx + 1)
        v1 = min(rows, round(pv) + search_px + cy + 1)
    window = (u0, v0, u1, v1)
    if u1 - u0 < tw or v1 - v0 < th:
        return TipDetection(False, math.nan, math.nan, -1.0, 0.0, window)
    roi = np.ascontiguousarray(image[v0:v1, u0:u1], dtype=np.float32)
    scores = cv2.matchTemplate(roi, template, cv2.TM_CCOEFF_NORMED, mask=mask)
    scores = np.nan_to_num(scores, nan=-1.0, posinf=-1.0, neginf=-1.0)  # a flat patch has no correlation
    _, best, _, (bu, bv) = cv2.minMaxLoc(scores)
    du = dv = 0.0
    if 0 < bu < scores.shape[1] - 1:
        du = _parabola(scores[bv, bu - 1], scores[bv, bu], scores[bv, bu + 1])
    if 0 < bv < scores.shape[0] - 1:
        dv = _parabola(scores[bv - 1, bu], scores[bv, bu], scores[bv + 1, bu])
    u, v = u0 + bu + du + cx, v0 + bv + dv + cy
    pu, pv = round(u), round(v)
    brightness = float(image[max(pv - 1, 0):pv + 2, max(pu - 1, 0):pu + 2].mean())
    if best < min_score or brightness < min_brightness:
        return TipDetection(False, math.nan, math.nan, float(best), brightness, window)
    return TipDetection(True, float(u), float(v), float(best), brightness, window)


def pixel_to_global(image_to_probe: np.ndarray, probe_pose: np.ndarray, u: float, v: float) -> np.ndarray:
    """A pixel's point in {G} (m): ImageToProbe (mm per pixel) into the probe's frame (mm), then
    the probe's pose (4×4 in {G}, m)."""
    in_probe_mm = (np.asarray(image_to_probe, dtype=float) @ np.array([u, v, 0.0, 1.0]))[:3]
    pose = np.asarray(probe_pose, dtype=float)
    return pose[:3, :3] @ (in_probe_mm * 1e-3) + pose[:3, 3]


def global_to_pixel(image_to_probe: np.ndarray, probe_pose: np.ndarray, point: np.ndarray
                    ) -> tuple[float, float, float]:
    """A point of {G} (m) as (u, v) in the image and its distance from the image plane (mm, along
    the probe's y): where to look for a tip predicted at ``point``."""
    pose = np.asarray(probe_pose, dtype=float)
    in_probe_mm = pose[:3, :3].T @ (np.asarray(point, dtype=float) - pose[:3, 3]) * 1e3
    pixel = np.linalg.solve(np.asarray(image_to_probe, dtype=float), np.append(in_probe_mm, 1.0))
    return float(pixel[0]), float(pixel[1]), float(pixel[2])
