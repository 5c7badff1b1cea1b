"""Joint-velocity bounds for one control cycle (docs/algorithms.md: joint velocities): velocity, acceleration and
position limits.

The bounds are a box ``l_b ≤ q̇ ≤ u_b`` that the free-space step and the QP both honour:
- velocity: ``|q̇_i| ≤ v_max,i`` (±1.05 rad/s joints 1–3, ±1.57 rad/s joints 4–6 by default);
- acceleration: ``|q̇_i − q̇_prev,i| ≤ a_max,i · dt``;
- position: the joint can still stop before its limit braking at ``a_max`` in steps of ``dt``:
  ``q̇_i ≤ −a dt + √((a dt)² + 2 a (q_max − q))`` and ``q̇_i ≤ (q_max − q)/dt``; mirrored at
  ``q_min``: the command held for dt, then braking at a, stops within the room left (the
  discrete braking distance from v, ``dt·Σ (v − k a dt)``, is less).
When the position bound asks for more braking than the acceleration limit allows, braking at the
acceleration limit wins: the box never becomes empty.

A :class:`Cycle` says what a late stream changes. ``hold`` (≥ dt) is how long the robot may run on
this command before a next one takes effect: a robot's controller holds a command until its
watchdog stops it, so a client that stalls, or a stream whose states arrive late, leaves it in
force. The position terms use hold instead of dt: ``room / hold``, and the braking bound of a
command held for ``hold`` before braking starts, ``v hold + v²/2a ≤ room``. ``slowing`` (≥ dt) is
the time since the last command: slowing a joint towards zero is credited ``a · slowing``, what the
controller's own ramp shed meanwhile; speeding up stays at ``a · dt``. ``qd_robot``, the robot's
measured joint velocities, moves the room one ``slowing`` ahead along them: the command takes
effect about a state later, and the robot, lagging its commands, is faster than the last one.
Without a Cycle (or with both times at dt and no velocities) the box is the one above, with the
continuous braking bound ``v dt + v²/2a ≤ room``.

Found by a simulated UR10 that, fed a state every 6–11 controller periods with its commands a
state late, carried joint 4 past −2π at 1 rad/s: the steps assumed the next state within 4
periods and decelerations the robot never got. tests/unit/test_limits.py drives a joint so,
against a controller model of its own.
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


@dataclass(frozen=True)
class Cycle:
    """What one control cycle's command is in for beyond its nominal period (module docstring)."""

    hold: float  # s, how long the robot may run on this command (≥ dt)
    slowing: float  # s, how long it ran on the last one (≥ dt)
    qd_robot: np.ndarray | None = None  # rad/s, the robot's measured joint velocities


def velocity_bounds(
    q: np.ndarray, qd_prev: np.ndarray, dt: float, limits: JointLimits, acceleration_limited: bool = True,
    cycle: Cycle | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The box (l_b, u_b) of joint velocities allowed this cycle.

    ``acceleration_limited=False`` drops the ``q̇_prev ± a dt`` terms (velocity and position limits
    only), for a collision QP that cannot otherwise be satisfied this cycle. ``cycle``: see the
    module docstring (None: a nominal cycle).
    """
    lower, upper = velocity_bound_lists(q, qd_prev, dt, limits, acceleration_limited, cycle)
    return np.array(lower), np.array(upper)


def velocity_bound_lists(
    q: np.ndarray, qd_prev: np.ndarray, dt: float, limits: JointLimits, acceleration_limited: bool = True,
    cycle: Cycle | None = None,
) -> tuple[list[float], list[float]]:
    """:func:`velocity_bounds` as two lists of floats.

    Plain float arithmetic over the six joints: on 6-vectors a numpy call costs about as much as
    the whole scalar expression, and this runs every control cycle. What depends only on the
    limits and dt is computed once per (limits, dt).
    """
    lower, upper = [], []
    hold = slowing = dt
    q_list = q.tolist()
    if cycle is not None:
        hold = cycle.hold if cycle.hold > dt else dt
        slowing = cycle.slowing if cycle.slowing > dt else dt
        if cycle.qd_robot is not None:  # the room where the command will take effect
            q_list = [q_i + v_i * slowing for q_i, v_i in zip(q_list, cycle.qd_robot.tolist(), strict=True)]
    inv_hold = 1.0 / hold
    # min/max written out as comparisons: the same values, without eight builtin calls per joint
    for q_i, p_i, (v_i, two_a, a_dt, a_slow, half, half2, slack, lo_i, hi_i) in zip(
            q_list, qd_prev.tolist(), _per_joint(limits, dt, hold, slowing), strict=True):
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
        u = v_i  # min(v_max, q̇_prev + a dt (a slowing while slowing), braking bound, room / hold)
        if acceleration_limited:
            reach = p_i + a_dt
            if p_i < 0.0:  # slowing towards zero: what the controller's ramp shed meanwhile
                slowed = p_i + a_slow
                if slowed > 0.0:
                    slowed = 0.0
                if slowed > reach:
                    reach = slowed
            if reach < u:
                u = reach
        if brake_up < u:
            u = brake_up
        if room_up * inv_hold < u:
            u = room_up * inv_hold
        lo = -v_i  # max(−v_max, q̇_prev − a dt (a slowing while slowing), −braking bound, −room / hold)
        if acceleration_limited:
            reach = p_i - a_dt
            if p_i > 0.0:
                slowed = p_i - a_slow
                if slowed < 0.0:
                    slowed = 0.0
                if slowed < reach:
                    reach = slowed
            if reach > lo:
                lo = reach
        if -brake_down > lo:
            lo = -brake_down
        if -room_down * inv_hold > lo:
            lo = -room_down * inv_hold
        if lo > u:  # already too fast towards a limit: brake as hard as allowed, never an empty box
            lo = u = p_i - a_slow if p_i > a_slow else (p_i + a_slow if p_i < -a_slow else 0.0)
        lower.append(lo)
        upper.append(u)
    return lower, upper


def _per_joint(limits: JointLimits, dt: float, hold: float, slowing: float) -> list[tuple[float, ...]]:
    """Per joint (v_max, 2 a_max, a dt, a slowing, a hold, (a hold)², slack 0, q_min, q_max), for
    this (dt, hold, slowing)."""
    cache = limits.__dict__.setdefault("_per_joint", {})
    key = (dt, hold, slowing)
    found = cache.get(key)
    if found is None:
        found = []
        for v_i, a_i, lo_i, hi_i in zip(*limits.as_lists(), strict=True):
            a_hold = a_i * hold
            found.append((v_i, 2.0 * a_i, a_i * dt, a_i * slowing, a_hold, a_hold * a_hold, 0.0, lo_i, hi_i))
        if len(cache) > 64:
            cache.clear()
        cache[key] = found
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
