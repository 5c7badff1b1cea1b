"""The simple simulated tracker: every body of the world, in {O}, with Gaussian noise.

Each frame reports ground truth transformed into the tracker frame (``T_G^O = (T_O^G)⁻¹``) with
independent N(0, σ²) noise per position axis and a small random rotation. Not modelled: cameras,
markers, occlusion, dropouts, latency, calibration bias (the camera-rig simulator adds those).
"""

from __future__ import annotations

import numpy as np

from drivers.base import BodySample
from planner.se3 import invert_transform, rotvec_to_matrix
from simulators.world import SimWorld


class NoisyTracker:
    def __init__(self, world: SimWorld, noise_m: float, noise_rad: float, seed: int = 0,
                 tracker_to_global: np.ndarray | None = None) -> None:
        self.world = world
        self.noise_m = noise_m
        self.noise_rad = noise_rad
        self.rng = np.random.default_rng(seed)
        T_O_G = np.eye(4) if tracker_to_global is None else np.asarray(tracker_to_global, dtype=float)
        self.T_G_O = invert_transform(T_O_G)

    def measure(self, t: float) -> tuple[BodySample, ...]:
        R_GO, p_GO = self.T_G_O[:3, :3], self.T_G_O[:3, 3]
        samples = []
        for name, position, rotation in self.world.ground_truth(t):
            p = R_GO @ position + p_GO + self.rng.normal(0.0, self.noise_m, 3)
            R = rotvec_to_matrix(self.rng.normal(0.0, self.noise_rad, 3)) @ R_GO @ rotation
            samples.append(BodySample(name, p, R, True, self.noise_m * np.sqrt(3)))
        return tuple(samples)
