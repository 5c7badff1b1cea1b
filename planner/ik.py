"""Numerical inverse kinematics, used to refuse targets an arm cannot reach (API: 422).

Levenberg–Marquardt on the 6-D pose error in {G}, from several seeds (the current configuration
first, then the elbow-up/down × wrist-flip families). A closed-form UR solver would be faster, but
this runs once per accepted target, off the control loop's hot path, and stays correct for any
tool offset and joint limits the configuration gives.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from planner.kinematics import ArmKinematics

SEEDS = np.array(
    [
        [0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0],
        [0.0, -np.pi / 2, -np.pi / 2, -np.pi / 2, np.pi / 2, 0.0],
        [np.pi / 2, -np.pi / 3, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0],
        [-np.pi / 2, -2 * np.pi / 3, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0],
        [np.pi, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0],
        [0.0, -np.pi / 4, np.pi / 3, np.pi / 2, np.pi / 2, np.pi / 2],
    ]
)


def solve_from_seed(
    kin: ArmKinematics,
    p_g: np.ndarray,
    R_g: np.ndarray,
    seed: np.ndarray,
    tolerance: float = 1e-6,
    max_iterations: int = 60,
) -> np.ndarray | None:
    """A configuration within the joint limits whose TCP pose is (p_g, R_g), or None.

    ``tolerance`` bounds the norm of the 6-D error (m and rad).
    """
    model = kin.model
    data = model.createData()
    target = pin.SE3(R_g, p_g)
    q = np.array(seed, dtype=float)
    damping = 1e-3
    for _ in range(max_iterations):
        pin.framesForwardKinematics(model, data, q)
        current = data.oMf[kin.tcp_frame]
        error = np.concatenate([target.translation - current.translation,
                                pin.log3(target.rotation @ current.rotation.T)])
        if float(np.linalg.norm(error)) < tolerance:
            if np.all(q >= kin.q_lower) and np.all(q <= kin.q_upper):
                return q
            return None
        J = pin.computeFrameJacobian(model, data, q, kin.tcp_frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        step = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), error)
        norm = float(np.linalg.norm(step))
        if norm > 0.5:
            step *= 0.5 / norm
        q = q + step
        # wrap into (−π, π] about the seed so the limits of ±2π are not crossed by winding
        q = seed + np.mod(q - seed + np.pi, 2 * np.pi) - np.pi
    return None


def seeds_for(q_current: np.ndarray) -> list[np.ndarray]:
    """Seeds in the order tried: the current configuration, then the standard families."""
    return [np.asarray(q_current, dtype=float), *SEEDS]


def inverse_kinematics(kin: ArmKinematics, p_g: np.ndarray, R_g: np.ndarray,
                       q_current: np.ndarray) -> np.ndarray | None:
    """First solution found over :func:`seeds_for`; None when the pose is out of reach."""
    for seed in seeds_for(q_current):
        q = solve_from_seed(kin, p_g, R_g, seed)
        if q is not None:
            return q
    return None
