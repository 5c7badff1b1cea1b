"""Joint-velocity bounds for one control cycle (SPEC §7): velocity, acceleration and position limits.

The bounds are a box ``l_b ≤ q̇ ≤ u_b`` that the free-space step and the QP both honour:
- velocity: ``|q̇_i| ≤ v_max,i`` (±1.05 rad/s joints 1–3, ±1.57 rad/s joints 4–6 by default);
- acceleration: ``|q̇_i − q̇_prev,i| ≤ a_max,i · dt``;
- position: the joint can still stop before its limit braking at ``a_max`` in steps of ``dt``:
  ``q̇_i ≤ −a dt/2 + √((a dt/2)² + 2 a (q_max − q − a dt²/8))`` and ``q̇_i ≤ (q_max − q)/dt``;
  mirrored at ``q_min``. The discrete braking distance from v, ``dt·Σ (v − k a dt)``, is at most
  ``v²/2a + v dt/2 + a dt²/8``; the bound makes that fit in the room left.
When the position bound asks for more braking than the acceleration limit allows, braking at the
acceleration limit wins: the box never becomes empty.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class JointLimits:
    velocity: np.ndarray  # rad/s, per joint, > 0
    acceleration: np.ndarray  # rad/s², per joint, > 0
    lower: np.ndarray  # rad
    upper: np.ndarray  # rad


def velocity_bounds(
    q: np.ndarray, qd_prev: np.ndarray, dt: float, limits: JointLimits
) -> tuple[np.ndarray, np.ndarray]:
    """The box (l_b, u_b) of joint velocities allowed this cycle."""
    a_dt = limits.acceleration * dt
    room_up = np.maximum(limits.upper - q, 0.0)
    room_down = np.maximum(q - limits.lower, 0.0)
    half = 0.5 * a_dt
    two_a = 2.0 * limits.acceleration
    slack = 0.125 * a_dt * dt
    brake_up = np.sqrt(half * half + two_a * np.maximum(room_up - slack, 0.0)) - half
    brake_down = np.sqrt(half * half + two_a * np.maximum(room_down - slack, 0.0)) - half
    upper = np.minimum.reduce([limits.velocity, qd_prev + a_dt, brake_up, room_up / dt])
    lower = np.maximum.reduce([-limits.velocity, qd_prev - a_dt, -brake_down, -room_down / dt])
    # A joint already too fast towards its limit: brake as hard as allowed, never an empty box.
    empty = lower > upper
    if np.any(empty):
        braking = np.clip(0.0, qd_prev - a_dt, qd_prev + a_dt)
        lower = np.where(empty, braking, lower)
        upper = np.where(empty, braking, upper)
    return lower, upper


def scale_into_box(
    qd_wanted: np.ndarray, qd_prev: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> np.ndarray:
    """The point on the segment qd_prev → qd_wanted farthest along it that lies inside the box.

    Moving along the segment keeps the direction of the change (MoveIt Servo and Drake scale the
    same way), so the TCP path bends less than per-joint clipping would bend it. If qd_prev itself
    lies outside the box (a limit just tightened), the result is clipped into it.
    """
    step = qd_wanted - qd_prev
    alpha = 1.0
    for i in range(step.shape[0]):
        s = step[i]
        if s > 1e-15:
            alpha = min(alpha, (upper[i] - qd_prev[i]) / s)
        elif s < -1e-15:
            alpha = min(alpha, (lower[i] - qd_prev[i]) / s)
    alpha = max(alpha, 0.0)
    return np.clip(qd_prev + alpha * step, lower, upper)
