"""Marker-to-body labelling: which reconstructed 3-D points belong to which rigid body.

Two ways, as a motion-capture pipeline does it:

1. **Tracking.** A body known last frame is predicted (its last pose moved by its last velocity);
   its template markers placed there are matched one-to-one to the nearest points by the
   Hungarian assignment, each within a gate.
2. **Recognition.** A body without a prediction (new, or lost) is found from its template's
   pairwise distances alone, which an asymmetric template makes unique: every pair of points whose
   distance matches a template pair seeds a candidate; the markers that fit both of its ends are
   added; the first candidate with all the template's markers wins, else the one with most
   markers and then least residual.

Each body takes its points out of the pool before the next is labelled; points nobody takes are
ghosts (false cross-camera correspondences) or stray reflections, and are reported as unlabelled.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from planner.registration import BodyFit, DegenerateError, check_spread, fit_body


@dataclass(frozen=True)
class MarkerTemplate:
    """A body's markers in its own frame (K×3, m) — the rigid-body definition."""

    name: str
    markers: np.ndarray

    def __post_init__(self) -> None:
        m = np.asarray(self.markers, dtype=float)
        if m.ndim != 2 or m.shape[1] != 3 or len(m) < 3:
            raise DegenerateError(f"body {self.name}: a template needs at least 3 markers (K×3)")
        for triple in itertools.combinations(range(len(m)), 3):  # every 3 of them must fix a pose
            check_spread(m[list(triple)], 2e-3)
        object.__setattr__(self, "markers", m)

    @property
    def distances(self) -> np.ndarray:
        return np.linalg.norm(self.markers[:, None] - self.markers[None], axis=2)


@dataclass(frozen=True)
class Labelled:
    fit: BodyFit
    indices: np.ndarray  # K, index into the points per template marker; −1 where not found


def template_ambiguity(template: MarkerTemplate) -> float:
    """The smallest difference between two of the template's pairwise distances (m): a template
    is recognisable when this exceeds the points' noise by a margin (≥ ~5 mm in practice)."""
    d = template.distances[np.triu_indices(len(template.markers), 1)]
    d = np.sort(d)
    return float(np.diff(d).min()) if len(d) > 1 else float("inf")


def label(points: np.ndarray, templates: list[MarkerTemplate],
          predictions: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
          tolerance: float = 2e-3, gate: float = 0.02, max_error: float = 2e-3) -> dict[str, Labelled]:
    """Label ``points`` (N×3) as the bodies of ``templates``. ``predictions``: name → (R, t) where
    a body is expected this frame. ``tolerance``: distance mismatch allowed in recognition;
    ``gate``: how far a tracked marker may be from its prediction; ``max_error``: the largest mean
    marker error of an accepted fit."""
    points = np.asarray(points, dtype=float)
    free = np.ones(len(points), dtype=bool)
    predictions = predictions or {}
    out: dict[str, Labelled] = {}
    order = sorted(templates, key=lambda tpl: tpl.name not in predictions)  # tracked first: cheaper, surer
    tracked = [tpl for tpl in order if tpl.name in predictions]
    if tracked:
        out.update(_track_all(points, tracked, predictions, gate, max_error))
        for found in out.values():
            free[found.indices[found.indices >= 0]] = False
    for template in order:
        if template.name in out:
            continue
        found = None
        if template.name in predictions:
            found = _track(points, free, template, *predictions[template.name], gate, max_error)
        if found is None:
            found = _recognise(points, free, template, tolerance, max_error)
        if found is not None:
            out[template.name] = found
            free[found.indices[found.indices >= 0]] = False
    return out


def _accept(points: np.ndarray, template: MarkerTemplate, indices: np.ndarray, max_error: float) -> Labelled | None:
    have = indices >= 0
    if have.sum() < 3:
        return None
    try:
        fit = fit_body(template.markers[have], points[indices[have]], checked=True)
    except DegenerateError:
        return None
    if fit.mean_error > max_error:
        return None
    return Labelled(fit, indices)


def _track_all(points: np.ndarray, templates: list[MarkerTemplate],
               predictions: dict[str, tuple[np.ndarray, np.ndarray]], gate: float,
               max_error: float) -> dict[str, Labelled]:
    """The fast path for every tracked body at once: each predicted marker takes its nearest
    point within the gate, and the bodies whose markers claimed distinct points are fitted by one
    batched weighted Kabsch. Bodies with a contested point are left to the one-by-one path."""
    if len(points) == 0:
        return {}
    K = max(len(t.markers) for t in templates)
    B = len(templates)
    A = np.zeros((B, K, 3))
    W = np.zeros((B, K))
    predicted = np.full((B, K, 3), np.inf)
    for b, tpl in enumerate(templates):
        k = len(tpl.markers)
        R, t = predictions[tpl.name]
        A[b, :k] = tpl.markers
        W[b, :k] = 1.0
        predicted[b, :k] = tpl.markers @ np.asarray(R).T + np.asarray(t)
    D = np.linalg.norm(predicted[:, :, None, :] - points[None, None], axis=3)  # B×K×N
    nearest = D.argmin(axis=2)
    hit = (np.take_along_axis(D, nearest[..., None], axis=2)[..., 0] < gate) & (W > 0)
    claimed = np.bincount(nearest[hit], minlength=len(points))
    contested = np.array([(claimed[nearest[b][hit[b]]] > 1).any() for b in range(B)])
    usable = (hit.sum(axis=1) >= 3) & ~contested
    if not usable.any():
        return {}
    w = hit[usable].astype(float)
    a = A[usable]
    m = points[nearest[usable]]
    wn = w / w.sum(axis=1, keepdims=True)
    a_mean = np.einsum("bk,bki->bi", wn, a)
    m_mean = np.einsum("bk,bki->bi", wn, m)
    H = np.einsum("bk,bki,bkj->bij", wn, a - a_mean[:, None], m - m_mean[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.transpose(Vt, (0, 2, 1)) @ np.transpose(U, (0, 2, 1))))
    d[d == 0] = 1.0
    D3 = np.zeros((len(d), 3, 3))
    D3[:, 0, 0] = D3[:, 1, 1] = 1.0
    D3[:, 2, 2] = d
    R = np.transpose(Vt, (0, 2, 1)) @ D3 @ np.transpose(U, (0, 2, 1))
    t = m_mean - np.einsum("bij,bj->bi", R, a_mean)
    residual = np.linalg.norm(np.einsum("bij,bkj->bki", R, a) + t[:, None] - m, axis=2)
    mean_error = (residual * w).sum(axis=1) / w.sum(axis=1)
    out = {}
    for row, b in enumerate(np.flatnonzero(usable)):
        if mean_error[row] > max_error:
            continue
        k = len(templates[b].markers)
        indices = np.where(hit[b, :k], nearest[b, :k], -1)
        out[templates[b].name] = Labelled(BodyFit(R[row], t[row], float(mean_error[row]), int(hit[b].sum())),
                                          indices)
    return out


def _track(points: np.ndarray, free: np.ndarray, template: MarkerTemplate, R: np.ndarray, t: np.ndarray,
           gate: float, max_error: float) -> Labelled | None:
    candidates = np.flatnonzero(free)
    if len(candidates) < 3:
        return None
    predicted = template.markers @ np.asarray(R).T + np.asarray(t)
    cost = np.linalg.norm(predicted[:, None] - points[candidates][None], axis=2)
    rows, cols = linear_sum_assignment(cost)
    indices = np.full(len(template.markers), -1)
    near = cost[rows, cols] < gate
    indices[rows[near]] = candidates[cols[near]]
    return _accept(points, template, indices, max_error)


def _recognise(points: np.ndarray, free: np.ndarray, template: MarkerTemplate, tolerance: float,
               max_error: float) -> Labelled | None:
    candidates = np.flatnonzero(free)
    K = len(template.markers)
    if len(candidates) < 3:
        return None
    P = points[candidates]
    D = np.linalg.norm(P[:, None] - P[None], axis=2)
    T = template.distances
    best: Labelled | None = None
    best_key = (0, np.inf)
    tried: set[tuple[int, ...]] = set()
    for a in range(K):
        for b in range(a + 1, K):
            seeds = np.argwhere(np.abs(D - T[a, b]) < tolerance)
            for i, j in seeds:
                if i == j:
                    continue
                indices = np.full(K, -1)
                indices[a], indices[b] = i, j
                for k in range(K):
                    if k in (a, b):
                        continue
                    fits = (np.abs(D[i] - T[a, k]) < tolerance) & (np.abs(D[j] - T[b, k]) < tolerance)
                    fits[[i, j]] = False
                    fits[indices[indices >= 0]] = False
                    if fits.any():
                        errors = np.abs(D[i] - T[a, k]) + np.abs(D[j] - T[b, k])
                        indices[k] = int(np.argmin(np.where(fits, errors, np.inf)))
                key = tuple(indices)
                if key in tried or (indices >= 0).sum() < max(3, best_key[0]):
                    continue
                tried.add(key)
                local = np.where(indices >= 0, indices, -1)
                accepted = _accept(P, template, local, max_error)
                if accepted is None:
                    continue
                rank = (int((local >= 0).sum()), accepted.fit.mean_error)
                if rank[0] > best_key[0] or (rank[0] == best_key[0] and rank[1] < best_key[1]):
                    best_key = rank
                    best = Labelled(accepted.fit, np.where(local >= 0, candidates[np.maximum(local, 0)], -1))
            if best is not None and best_key[0] == K:
                return best
    return best
