"""The velocity potential field of eq. 5 (SPEC §6): what the TCP should do next, as a twist in {G}.

This module holds the attraction (eq. 5b) and the orientation term; repulsion and the tangent of
Algorithm 2b join it with the obstacle-aware planner. Symbols follow the paper: ``p_e`` the TCP
position, ``p_g`` the goal, ``K_a`` the attraction gain (m/s), ``r_g`` the goal radius (m).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin


def attraction(p_e: np.ndarray, p_g: np.ndarray, K_a: float, r_g: float) -> np.ndarray:
    """Eq. 5b: ``v_a = −K_a u_a (1 − exp(−‖p_e − p_g‖ / r_g))`` with ``u_a = (p_e − p_g)/‖p_e − p_g‖``.

    Far from the goal the speed saturates at K_a; within r_g it falls off linearly
    (≈ K_a·‖p_e − p_g‖/r_g), so the TCP converges exponentially with rate K_a/r_g.
    """
    e = p_e - p_g
    distance = float(np.sqrt(e @ e))
    if distance < 1e-12:
        return np.zeros(3)
    return -K_a * (e / distance) * (1.0 - np.exp(-distance / r_g))


def orientation_rate(R_e: np.ndarray, R_g: np.ndarray, K_omega: float, omega_max: float) -> np.ndarray:
    """SPEC §6: ``ω = K_ω · log(R_g R_eᵀ)`` in {G}, clipped in norm to ``omega_max`` (rad/s)."""
    omega = K_omega * np.asarray(pin.log3(R_g @ R_e.T))
    return clip_norm(omega, omega_max)


def clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """Scale ``v`` down (direction kept) so that ‖v‖ ≤ limit."""
    n = float(np.sqrt(v @ v))
    if n > limit > 0.0:
        return v * (limit / n)
    return v
