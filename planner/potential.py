"""The velocity potential field of eq. 5 (docs/algorithms.md: the potential field): what the TCP should do next, as a
twist in {G}.

This module holds the attraction (eq. 5b) and the orientation term; repulsion and the tangent of
Algorithm 2b join it with the obstacle-aware planner. Symbols follow the paper: ``p_e`` the TCP
position, ``p_g`` the goal, ``K_a`` the attraction gain (m/s), ``r_g`` the goal radius (m).
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin


def attraction(p_e: np.ndarray, p_g: np.ndarray, K_a: float, r_g: float) -> np.ndarray:
    """Eq. 5b: ``v_a = −K_a u_a (1 − exp(−‖p_e − p_g‖ / r_g))`` with ``u_a = (p_e − p_g)/‖p_e − p_g‖``.

    Far from the goal the speed saturates at K_a; within r_g it falls off linearly
    (≈ K_a·‖p_e − p_g‖/r_g), so the TCP converges exponentially with rate K_a/r_g.
    """
    e = p_e - p_g
    distance = math.sqrt(float(e @ e))
    if distance < 1e-12:
        return np.zeros(3)
    return e * (-K_a * (1.0 - math.exp(-distance / r_g)) / distance)


def orientation_rate(R_e: np.ndarray, R_g: np.ndarray, K_omega: float, omega_max: float) -> np.ndarray:
    """The orientation term (docs/algorithms.md: the potential field): ``ω = K_ω · log(R_g R_eᵀ)`` in {G}, clipped in
    norm to ``omega_max`` (rad/s)."""
    omega = K_omega * np.asarray(pin.log3(R_g @ R_e.T))
    return clip_norm(omega, omega_max)


def clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """Scale ``v`` down (direction kept) so that ‖v‖ ≤ limit."""
    n = math.sqrt(float(v @ v))
    if n > limit > 0.0:
        return v * (limit / n)
    return v


def turn_side(p_e: np.ndarray, p_g: np.ndarray, c: np.ndarray) -> str:
    """Which way the TCP goes around an obstacle with centroid ``c``, seen from above (docs/algorithms.md: distances).

    With ``g`` the horizontal direction to the goal, the sign of ``((c − p_e) × g)_z`` tells on
    which side of the straight path the obstacle lies. The TCP keeps the side it is already on, so
    it goes around the short way; with the tangents of Algorithm 2b (left: ``(n̂_y, −n̂_x)``, right:
    ``(−n̂_y, n̂_x)``) that is ``left`` for a positive z component. (The paper's "turn right when …
    positive" with those tangents would send the TCP across the path, the long way round; the stated
    intent is the one built, and ``test_turn_goes_around_the_short_way`` shows it.)
    """
    a = c - p_e
    g = p_g - p_e
    cross_z = a[0] * g[1] - a[1] * g[0]
    return "left" if cross_z > 0.0 else "right"


def tangent(n_hat: np.ndarray, turn: str, above_top: bool) -> np.ndarray:
    """u_t of Algorithm 2b: sideways around the obstacle, and upwards too when below its top.

    left: ``(n̂_y, −n̂_x, 0)``; right: ``(−n̂_y, n̂_x, 0)``; below the top (z_e < z_max) the z
    component is 1 (go up and around); normalised. A purely vertical n̂ (the TCP right above the
    obstacle) has no sideways direction: u_t is then zero above the top and straight up below it.
    """
    x, y = float(n_hat[1]), -float(n_hat[0])
    if turn != "left":
        x, y = -x, -y
    z = 0.0 if above_top else 1.0
    norm = math.sqrt(x * x + y * y + z * z)
    return np.array([x / norm, y / norm, z / norm]) if norm > 1e-12 else np.zeros(3)


def repulsion(n_hat: np.ndarray, d: float, u_t: np.ndarray, K_n: float, K_t: float, r_c: float) -> np.ndarray:
    """Eq. 5c with the repulsion pushing away (docs/algorithms.md: the potential field):
    ``v_r = (K_n n̂ + K_t u_t) exp(−d/r_c)`` for d ≤ r_c, else 0.

    ``n̂`` points from the obstacle towards the arm, so the normal term pushes the arm away (the
    paper's printed ``−K_n u_n`` with ``u_n`` from obstacle to arm would pull it in).
    """
    if d > r_c:
        return np.zeros(3)
    return (K_n * n_hat + K_t * u_t) * math.exp(-max(d, 0.0) / r_c)


def detour_weight(d: float, n_hat: np.ndarray, to_goal: np.ndarray, r1: float, r2: float,
                  closing: float = 0.0) -> float:
    """How much one pair's repulsion counts, in [0, 1]: by how close the straight remaining move
    ``to_goal`` (``p_g − p_e``) would bring the arm part to the obstacle, ``closing`` being how far
    a moving obstacle comes towards the part (along n̂) meanwhile.

    The plane through the closest pair, normal ``n̂`` (obstacle → arm), separates the two convex
    shapes, so a translation ``t`` of the part leaves at least ``d + n̂·t`` between them; along the
    straight move the clearance is at least ``d − a`` with ``a = −n̂·to_goal + closing`` the approach
    (exact for a part that translates with the TCP and a static convex obstacle; for a link that
    turns as the arm moves, an estimate — the damper rows keep r1 regardless).
    Weight 1 while that bound is below r1 (the move would cut into the margin: detour), 0 once
    it is beyond r2 (the way is clear: repelling would only hold the TCP short of a goal that lies
    within r_c of the obstacle, below its top — the "go up" tangent against the attraction is an
    equilibrium), and 0 for a goal away from the obstacle (a ≤ 0: already passed). Continuous
    everywhere (the factor ``min(1, a/r1)`` brings it in from a = 0), so noise on ``n̂`` or on a
    breathing obstacle cannot switch the full repulsion on and off.
    """
    approach = closing - float(n_hat @ to_goal)
    if approach <= 0.0:
        return 0.0
    return (1.0 - smoothing(d - approach, r1, r2)) * min(1.0, approach / r1)


def smoothing(d: float, r1: float, r2: float) -> float:
    """s(d) of the damper rows (docs/algorithms.md: joint velocities): 0 for d ≤ r1, sin²(π/2 · (d − r1)/(r2 − r1))
    between, 1 beyond r2."""
    if d <= r1:
        return 0.0
    if d >= r2:
        return 1.0
    return math.sin(0.5 * math.pi * (d - r1) / (r2 - r1)) ** 2
