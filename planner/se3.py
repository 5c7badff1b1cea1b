"""Rotations and rigid transforms in the conventions of docs/algorithms.md: frames, units and conventions.

Orientations cross the API as rotation vectors (axis·angle, rad) or unit quaternions (w, x, y, z);
inside, they are 3×3 rotation matrices and 4×4 homogeneous transforms (eq. 1 of the paper).
pinocchio's ``exp3``/``log3`` are used because they cost ~1 µs, against ~20 µs for scipy's Rotation
on a single rotation, and these run inside the control loop.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

Vector3 = np.ndarray
Matrix3 = np.ndarray
Transform = np.ndarray


def rotvec_to_matrix(rotvec: Vector3) -> Matrix3:
    """Rodrigues: rotation vector (axis·angle) → rotation matrix."""
    return np.asarray(pin.exp3(np.asarray(rotvec, dtype=float)))


def matrix_to_rotvec(R: Matrix3) -> Vector3:
    """Rotation matrix → rotation vector with angle in [0, π]."""
    return np.asarray(pin.log3(np.asarray(R, dtype=float)))


def quat_wxyz_to_matrix(quat_wxyz: np.ndarray) -> Matrix3:
    """Unit quaternion (w, x, y, z) → rotation matrix. The quaternion is normalised first."""
    w, x, y, z = np.asarray(quat_wxyz, dtype=float) / np.linalg.norm(quat_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat_wxyz(R: Matrix3) -> np.ndarray:
    """Rotation matrix → unit quaternion (w, x, y, z) with w ≥ 0."""
    q = pin.Quaternion(np.asarray(R, dtype=float))
    out = np.array([q.w, q.x, q.y, q.z])
    return out if out[0] >= 0 else -out


def make_transform(position: Vector3, R: Matrix3 | None = None) -> Transform:
    """Homogeneous transform from a translation and a rotation matrix (identity when omitted)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = position
    return T


def transform_from_rotvec(position: Vector3, rotvec: Vector3) -> Transform:
    return make_transform(np.asarray(position, dtype=float), rotvec_to_matrix(rotvec))


def invert_transform(T: Transform) -> Transform:
    """Inverse of a rigid transform without a general matrix inverse."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def rotation_angle(R: Matrix3) -> float:
    """Angle of a rotation matrix in [0, π], robust near 0 and π."""
    return float(np.linalg.norm(pin.log3(np.asarray(R, dtype=float))))
