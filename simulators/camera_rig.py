"""The optical tracker as a model of its cameras: eight Flex 13 on a truss, markers, occlusion,
noise, ghosts, dropouts, calibration bias and latency, reconstructed as Motive would (docs/algorithms.md: optical
tracking).

Every frame:

1. **Capture.** Each tracked body carries its markers (its own template, or an asymmetric default
   of 4, each physically off its nominal place by ``marker_placement_mm``); arms carry theirs on
   their tool. Each true camera projects every marker; a marker counts as seen when it is in front,
   in the image, within range, not hidden by an occluder — the bodies' boxes and the arms' links,
   the last ``marker_post_mm`` of the ray excepted (the marker sits on a post above its surface) —
   and not dropped (``dropout_rate`` per observation). Centroids get N(0, σ²) pixel noise.
2. **Reconstruction** with the *calibrated* cameras, which differ from the true ones by a fixed
   random error (``calibration_position_mm``, ``calibration_rotation_deg``): the smooth spatial
   bias a wanding leaves. Normalised DLT + Gauss–Newton for every marker seen twice or more; a
   Poisson number of ghost markers (``ghosts_per_frame``: two cameras' rays of different markers
   paired by mistake); then the points lose their identity.
3. **Labelling and pose** (planner.labelling): tracked bodies by prediction, others by their
   templates' distances; Kabsch on ≥ 3 markers; mean marker error; valid flag.
4. **Latency**: a frame is published ``latency_frames`` ticks after its exposure, stamped with the
   exposure time (as Motive's mid-exposure timestamp).

The rig reports in {O}: ground truth lives in {G}, and ``T_G^O`` takes it to the tracker's frame.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.base import BodySample
from drivers.natnet.rig import read_rig
from planner.arm_geometry import ur_capsules
from planner.kinematics import ArmKinematics
from planner.labelling import MarkerTemplate, label
from planner.se3 import invert_transform
from planner.triangulation import Camera, CameraSet, triangulate
from simulators.world import SimWorld


@dataclass(frozen=True)
class ErrorModel:
    """What separates the rig's output from ground truth."""

    centroid_noise_px: float = 0.1
    dropout_rate: float = 0.005  # per marker and camera
    ghosts_per_frame: float = 0.05
    calibration_position_mm: float = 0.2  # per camera and axis
    calibration_rotation_deg: float = 0.01  # per camera and axis
    marker_placement_mm: float = 0.3  # per marker and axis: the physical marker vs its template
    marker_post_mm: float = 15.0
    latency_frames: int = 1
    max_marker_error_mm: float = 2.0  # a body fit with a larger mean marker error is not valid
    seed: int = 0


def load_rig(path: str | Path | None = None) -> tuple[list[Camera], dict]:
    """The cameras of a rig file (drivers.natnet.rig's format; its default rig when None)."""
    specs, data = read_rig(path)
    cameras = [Camera.looking_at(c.name, np.array(c.position_m), np.array(c.target_m), c.fov_h_deg, c.fov_v_deg,
                                 c.width, c.height, max_range=c.max_range_m) for c in specs]
    return cameras, data


def default_template(index: int) -> np.ndarray:
    """An asymmetric 4-marker template (m), different for every ``index`` < 24: its six pairwise
    distances ≥ 30 mm and ≥ 6 mm apart from one another, and ≥ 6 mm from every other template's
    (sorted) — so a body is recognised from its markers alone and never taken for another."""
    return _default_templates()[index % len(_default_templates())]


@functools.cache
def _default_templates(count: int = 24) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(20200901)  # fixed: the same bodies get the same templates every run
    accepted: list[np.ndarray] = []
    signatures: list[np.ndarray] = []
    while len(accepted) < count:
        m = np.vstack([np.zeros(3), rng.uniform([-0.06, -0.06, 0.0], [0.06, 0.06, 0.04], (3, 3))])
        d = np.linalg.norm(m[:, None] - m[None], axis=2)[np.triu_indices(4, 1)]
        signature = np.sort(d)
        if signature[0] < 0.03 or np.diff(signature).min() < 0.006:
            continue
        if any(np.abs(signature - other).max() < 0.006 for other in signatures):
            continue
        if any(np.linalg.svd(m[list(t)] - m[list(t)].mean(axis=0), compute_uv=False)[1] < 0.01
               for t in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3))):
            continue
        accepted.append(m)
        signatures.append(signature)
    return tuple(accepted)


@dataclass
class _Occluders:
    box_center: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_rotation: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    box_half: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    seg_a: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    seg_b: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    radius: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class Capture:
    """One exposure: what the rig reconstructed, and the ground truth beside it (for reports)."""

    time_s: float
    samples: tuple[BodySample, ...]
    truth: dict[str, tuple[np.ndarray, np.ndarray]]  # name → (position, rotation) in {O}
    points: int  # reconstructed 3-D points, ghosts included
    seen_by: dict[str, np.ndarray]  # name → cameras seeing each of its markers


class CameraRigTracker:
    """A callable ``measure(t)`` for :class:`simulators.tracker.NatNetSimulator`: the bodies of
    ``world`` as the camera rig reports them."""

    def __init__(self, world: SimWorld, cameras: list[Camera] | None = None, error: ErrorModel | None = None,
                 tracker_to_global: np.ndarray | None = None, rate_hz: float = 120.0) -> None:
        self.world = world
        self.cameras = cameras if cameras is not None else load_rig()[0]
        self.error = error or ErrorModel()
        self.rate_hz = rate_hz
        self.rng = np.random.default_rng(self.error.seed)
        calibration_rng = np.random.default_rng(self.error.seed + 1)
        self.calibrated = [c.perturbed(calibration_rng, self.error.calibration_position_mm * 1e-3,
                                       math.radians(self.error.calibration_rotation_deg)) for c in self.cameras]
        self.rig = CameraSet(self.calibrated)
        self.centers = np.stack([c.center for c in self.cameras])
        T_O_G = np.eye(4) if tracker_to_global is None else np.asarray(tracker_to_global, dtype=float)
        self.T_G_O = invert_transform(T_O_G)
        self._templates: dict[str, np.ndarray] = {}
        self._offsets: dict[str, np.ndarray] = {}
        self._marker_templates: dict[str, MarkerTemplate] = {}
        self._last: dict[str, BodySample] = {}  # in {G}, for prediction
        self._velocity: dict[str, np.ndarray] = {}
        self._kinematics: dict[str, ArmKinematics] = {}
        self._pending: deque[Capture] = deque()
        self.last_capture: Capture | None = None
        self.stats = {"frames": 0, "ghosts": 0, "invalid": 0}
        # Drawn here, not on the first frame: the search takes ≈ 50 ms, which on the first frame
        # stalled the event loop (and made the daemon report the tracker silent as it started).
        _default_templates()

    # ---- the bodies' markers -------------------------------------------------------------------

    def template(self, name: str, markers: np.ndarray | None = None) -> np.ndarray:
        if name not in self._templates:
            if markers is not None and len(markers) >= 3:
                self._templates[name] = np.asarray(markers, dtype=float)
            else:
                self._templates[name] = default_template(len(self._templates))
            sigma = self.error.marker_placement_mm * 1e-3
            self._offsets[name] = self.rng.normal(0.0, sigma, self._templates[name].shape)
            self._marker_templates[name] = MarkerTemplate(name, self._templates[name])
        return self._templates[name]

    def _bodies(self, t: float) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
        """(name, position, rotation, template) in {G} of every tracked body at time t."""
        out = []
        for body in self.world.bodies.values():
            out.append((body.name, *self.world.pose_of(body, t), self.template(body.name, body.markers)))
        for arm in self.world.arms.values():
            if arm.tool_body:
                pose = arm.kinematics.forward(arm.controller.q)
                out.append((arm.tool_body, pose[:3, 3].copy(), pose[:3, :3].copy(), self.template(arm.tool_body)))
        return out

    def _occluders(self, t: float) -> _Occluders:
        occ = _Occluders()
        boxes = [(*self.world.pose_of(b, t), b.box) for b in self.world.bodies.values() if b.box is not None]
        if boxes:
            occ.box_center = np.stack([p + R @ box[0] for p, R, box in boxes])
            occ.box_rotation = np.stack([R for _, R, _ in boxes])
            occ.box_half = np.stack([0.5 * np.asarray(box[1]) for _, _, box in boxes])
        a, b, r = [], [], []
        for name, arm in self.world.arms.items():
            kin = self._kinematics.get(name)
            if kin is None:
                kin = self._kinematics[name] = ArmKinematics(arm.kinematics.params.name, arm.kinematics.base)
            kin.update(arm.controller.q)
            for capsule in ur_capsules(kin.params.name):
                M = kin.data.oMi[capsule.link]
                a.append(M.rotation @ capsule.start + M.translation)
                b.append(M.rotation @ capsule.end + M.translation)
                r.append(capsule.radius)
        if a:
            occ.seg_a, occ.seg_b, occ.radius = np.array(a), np.array(b), np.array(r)
        return occ

    # ---- one frame -----------------------------------------------------------------------------

    def measure(self, t: float) -> tuple[BodySample, ...]:
        self._pending.append(self.capture(t))
        while len(self._pending) > self.error.latency_frames + 1:
            self._pending.popleft()
        published = self._pending[0] if len(self._pending) > self.error.latency_frames else self._pending[-1]
        self.last_capture = published
        return published.samples

    @property
    def latency_s(self) -> float:
        return self.error.latency_frames / self.rate_hz

    def capture(self, t: float) -> Capture:
        """Expose, reconstruct and label one frame at time t (no latency applied)."""
        self.stats["frames"] += 1
        bodies = self._bodies(t)
        if not bodies:
            return Capture(t, (), {}, 0, {})
        names, counts, markers = [], [], []
        for name, p, R, template in bodies:
            names.append(name)
            counts.append(len(template))
            markers.append((template + self._offsets[name]) @ R.T + p)
        X = np.concatenate(markers)
        uv, seen = self._observe(X, t)
        tri = triangulate(self.rig, uv, seen)
        points = tri.points[tri.views >= 2]
        ghosts = self._ghosts(uv, seen)
        if len(ghosts):
            points = np.concatenate([points, ghosts])
        points = points[self.rng.permutation(len(points))]
        templates = [self._marker_templates[n] for n in names]
        predictions = {n: (s.rotation, s.position + self._velocity.get(n, np.zeros(3)) / self.rate_hz)
                       for n, s in self._last.items() if s.valid and n in self._templates}
        # markers off their template by σ each: distances mismatch by up to ~4σ, fits by ~2σ on average
        placement = self.error.marker_placement_mm * 1e-3
        labelled = label(points, templates, predictions, tolerance=max(2.5e-3, 4.0 * placement), gate=0.025,
                         max_error=max(self.error.max_marker_error_mm * 1e-3, 4.0 * placement))
        R_GO, p_GO = self.T_G_O[:3, :3], self.T_G_O[:3, 3]
        samples, truth, seen_by = [], {}, {}
        start = 0
        for (name, p, R, _), k in zip(bodies, counts, strict=True):
            seen_by[name] = seen[start:start + k].sum(axis=1)
            start += k
            truth[name] = (R_GO @ p + p_GO, R_GO @ R)
            found = labelled.get(name)
            if found is not None:
                sample = BodySample(name, found.fit.t, found.fit.R, True, found.fit.mean_error)
                previous = self._last.get(name)
                if previous is not None and previous.valid:
                    self._velocity[name] = (found.fit.t - previous.position) * self.rate_hz
                self._last[name] = sample
                samples.append(BodySample(name, R_GO @ sample.position + p_GO, R_GO @ sample.rotation, True,
                                          sample.mean_error))
            else:
                self.stats["invalid"] += 1
                previous = self._last.get(name)  # Motive reports a lost body where it last saw it (or at 0)
                self._last[name] = BodySample(name, previous.position if previous else np.zeros(3),
                                              previous.rotation if previous else np.eye(3), False, 0.0)
                self._velocity.pop(name, None)
                last = self._last[name]
                samples.append(BodySample(name, R_GO @ last.position + p_GO, R_GO @ last.rotation, False, 0.0))
        return Capture(t, tuple(samples), truth, len(points), seen_by)

    def _observe(self, X: np.ndarray, t: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (M×C×2) with noise, and which camera saw which marker (M×C)."""
        M, C = len(X), len(self.cameras)
        uv = np.empty((M, C, 2))
        seen = np.empty((M, C), dtype=bool)
        for c, camera in enumerate(self.cameras):
            uv[:, c], depth = camera.project(X)
            seen[:, c] = camera.in_view(uv[:, c], depth)
        seen &= ~self._occluded(X, t)
        if self.error.dropout_rate > 0:
            seen &= self.rng.random(seen.shape) >= self.error.dropout_rate
        uv += self.rng.normal(0.0, self.error.centroid_noise_px, uv.shape)
        return uv, seen

    def _occluded(self, X: np.ndarray, t: float = 0.0) -> np.ndarray:
        """M×C: the ray from camera c to marker m passes through an occluder at time t."""
        occ = self._occluders(t)
        origin = self.centers[None, :, :]  # 1×C×3
        d = X[:, None, :] - origin  # M×C×3
        length = np.linalg.norm(d, axis=2, keepdims=True)
        E = origin + d * np.clip(1.0 - self.error.marker_post_mm * 1e-3 / length, 0.0, 1.0)  # stop short of the marker
        hidden = np.zeros(d.shape[:2], dtype=bool)
        if len(occ.box_center):
            hidden |= segment_hits_boxes(np.broadcast_to(origin, E.shape), E, occ.box_center, occ.box_rotation,
                                         occ.box_half).any(axis=2)
        if len(occ.radius):
            # broadphase: the ray against each capsule's bounding sphere, then the exact test on the few left
            center = 0.5 * (occ.seg_a + occ.seg_b)
            bound = 0.5 * np.linalg.norm(occ.seg_b - occ.seg_a, axis=1) + occ.radius
            ray = E - origin  # M×C×3
            to_center = center[None, None] - origin[..., None, :]  # 1×C×Q×3
            s = np.clip(np.einsum("mci,mcqi->mcq", ray, np.broadcast_to(to_center, ray.shape[:2] + center.shape))
                        / (ray * ray).sum(-1)[..., None], 0.0, 1.0)
            near = np.linalg.norm(origin[..., None, :] + s[..., None] * ray[..., None, :] - center, axis=-1) < bound
            m, c, q = np.nonzero(near)
            if len(m):
                dist = segment_segment_distance(self.centers[c], E[m, c], occ.seg_a[q], occ.seg_b[q])
                hit = dist < occ.radius[q]
                hidden[m[hit], c[hit]] = True
        return hidden

    def _ghosts(self, uv: np.ndarray, seen: np.ndarray) -> np.ndarray:
        """False correspondences: camera a's image of marker i paired with camera b's of marker j."""
        n = self.rng.poisson(self.error.ghosts_per_frame)
        out = []
        for _ in range(n):
            cams = self.rng.choice(len(self.cameras), 2, replace=False)
            i_choices = np.flatnonzero(seen[:, cams[0]])
            j_choices = np.flatnonzero(seen[:, cams[1]])
            if len(i_choices) == 0 or len(j_choices) == 0:
                continue
            i, j = self.rng.choice(i_choices), self.rng.choice(j_choices)
            if i == j:
                continue
            pair_uv = np.full((1, len(self.cameras), 2), 0.0)
            pair_seen = np.zeros((1, len(self.cameras)), dtype=bool)
            pair_uv[0, cams[0]], pair_uv[0, cams[1]] = uv[i, cams[0]], uv[j, cams[1]]
            pair_seen[0, cams] = True
            point = triangulate(self.rig, pair_uv, pair_seen, iterations=1).points[0]
            if np.isfinite(point).all():
                out.append(point)
        self.stats["ghosts"] += len(out)
        return np.array(out).reshape(-1, 3)


# ---- ray tests --------------------------------------------------------------------------------

def segment_hits_boxes(a: np.ndarray, b: np.ndarray, center: np.ndarray, rotation: np.ndarray,
                       half: np.ndarray) -> np.ndarray:
    """Does segment a→b (…×3) cross each oriented box (B centres, B×3×3 rotations, B half sizes)?
    The slab test in each box's frame; → …×B."""
    o = np.einsum("kji,...kj->...ki", rotation, a[..., None, :] - center)  # Rᵀ (a − c)
    d = np.einsum("kji,...kj->...ki", rotation, (b - a)[..., None, :])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / d
        t2 = (half - o) / d
    parallel = np.abs(d) < 1e-15
    inside = np.abs(o) <= half
    lo = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    hi = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    enter, leave = lo.max(axis=-1), hi.min(axis=-1)
    return (enter <= leave) & (leave >= 0.0) & (enter <= 1.0)


def segment_segment_distance(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Shortest distance between segments p1–q1 and p2–q2, broadcasting (Ericson, *Real-Time
    Collision Detection* §5.1.9)."""
    d1, d2 = q1 - p1, q2 - p2
    r = p1 - p2
    a = (d1 * d1).sum(-1)
    e = (d2 * d2).sum(-1)
    f = (d2 * r).sum(-1)
    c = (d1 * r).sum(-1)
    b = (d1 * d2).sum(-1)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-18, np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
        t = np.where(e > 1e-18, (b * s + f) / e, 0.0)
        s = np.where(t < 0.0, np.where(a > 1e-18, np.clip(-c / a, 0.0, 1.0), 0.0), s)
        s = np.where(t > 1.0, np.where(a > 1e-18, np.clip((b - c) / a, 0.0, 1.0), 0.0), s)
    t = np.clip(t, 0.0, 1.0)
    closest = (p1 + d1 * s[..., None]) - (p2 + d2 * t[..., None])
    return np.linalg.norm(closest, axis=-1)
