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

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class JointLimits:
    velocity: np.ndarray  # rad/s, per joint, > 0
    acceleration: np.ndarray  # rad/s², per joint, > 0
    lower: np.ndarray  # rad
    upper: np.ndarray  # rad

    def as_lists(self) -> tuple[list[float], list[float], list[float], list[float]]:
        cached = self.__dict__.get("_lists")
        if cached is None:
            cached = (self.velocity.tolist(), self.acceleration.tolist(), self.lower.tolist(), self.upper.tolist())
            object.__setattr__(self, "_lists", cached)
        return cached


def velocity_bounds(
    q: np.ndarray, qd_prev: np.ndarray, dt: float, limits: JointLimits, acceleration_limited: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """The box (l_b, u_b) of joint velocities allowed this cycle.

    ``acceleration_limited=False`` drops the ``q̇_prev ± a dt`` terms (velocity and position limits
    only), for a collision QP that cannot otherwise be satisfied this cycle.
    """
    lower, upper = velocity_bound_lists(q, qd_prev, dt, limits, acceleration_limited)
    return np.array(lower), np.array(upper)


def velocity_bound_lists(
    q: np.ndarray, qd_prev: np.ndarray, dt: float, limits: JointLimits, acceleration_limited: bool = True
) -> tuple[list[float], list[float]]:
    """:func:`velocity_bounds` as two lists of floats.

    Plain float arithmetic over the six joints: on 6-vectors a numpy call costs about as much as
    the whole scalar expression, and this runs every control cycle. What depends only on the
    limits and dt is computed once per (limits, dt).
    """
    lower, upper = [], []
    # min/max written out as comparisons: the same values, without eight builtin calls per joint
    for q_i, p_i, (v_i, two_a, a_dt, half, half2, slack, lo_i, hi_i) in zip(
            q.tolist(), qd_prev.tolist(), _per_joint(limits, dt), strict=True):
        room_up = hi_i - q_i
        if room_up < 0.0:
            room_up = 0.0
        room_down = q_i - lo_i
        if room_down < 0.0:
            room_down = 0.0
        excess = room_up - slack
        brake_up = math.sqrt(half2 + two_a * excess if excess > 0.0 else half2) - half
        excess = room_down - slack
        brake_down = math.sqrt(half2 + two_a * excess if excess > 0.0 else half2) - half
        u = v_i  # min(v_max, q̇_prev + a dt, braking bound, room / dt)
        reach = p_i + a_dt if acceleration_limited else v_i
        if reach < u:
            u = reach
        if brake_up < u:
            u = brake_up
        if room_up / dt < u:
            u = room_up / dt
        lo = -v_i  # max(−v_max, q̇_prev − a dt, −braking bound, −room / dt)
        reach = p_i - a_dt if acceleration_limited else -v_i
        if reach > lo:
            lo = reach
        if -brake_down > lo:
            lo = -brake_down
        if -room_down / dt > lo:
            lo = -room_down / dt
        if lo > u:  # already too fast towards a limit: brake as hard as allowed, never an empty box
            lo = u = min(max(0.0, p_i - a_dt), p_i + a_dt)
        lower.append(lo)
        upper.append(u)
    return lower, upper


def _per_joint(limits: JointLimits, dt: float) -> list[tuple[float, ...]]:
    """Per joint (v_max, 2 a_max, a dt, a dt/2, (a dt/2)², a dt²/8, q_min, q_max), for this dt."""
    cache = limits.__dict__.setdefault("_per_joint", {})
    found = cache.get(dt)
    if found is None:
        found = []
        for v_i, a_i, lo_i, hi_i in zip(*limits.as_lists(), strict=True):
            a_dt = a_i * dt
            half = 0.5 * a_dt
            found.append((v_i, 2.0 * a_i, a_dt, half, half * half, 0.25 * half * dt, lo_i, hi_i))
        if len(cache) > 8:
            cache.clear()
        cache[dt] = found
    return found


def scale_into_box(
    qd_wanted: np.ndarray, qd_prev: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> np.ndarray:
    """The point on the segment qd_prev → qd_wanted farthest along it that lies inside the box.

    Moving along the segment keeps the direction of the change (MoveIt Servo and Drake scale the
    same way), so the TCP path bends less than per-joint clipping would bend it. If qd_prev itself
    lies outside the box (a limit just tightened), the result is clipped into it.
    """
    wanted, prev = qd_wanted.tolist(), qd_prev.tolist()
    lo = lower.tolist() if isinstance(lower, np.ndarray) else lower
    hi = upper.tolist() if isinstance(upper, np.ndarray) else upper
    step = [w - p for w, p in zip(wanted, prev, strict=True)]
    alpha = 1.0
    for s_i, p_i, lo_i, hi_i in zip(step, prev, lo, hi, strict=True):
        if s_i > 1e-15:
            alpha = min(alpha, (hi_i - p_i) / s_i)
        elif s_i < -1e-15:
            alpha = min(alpha, (lo_i - p_i) / s_i)
    alpha = max(alpha, 0.0)
    # as np.clip(qd_prev + alpha (qd_wanted − qd_prev), lower, upper), element by element
    return np.array([min(max(p_i + alpha * s_i, lo_i), hi_i) for p_i, s_i, lo_i, hi_i in zip(prev, step, lo, hi,
                                                                                               strict=True)])
