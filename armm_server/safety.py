"""Speed-and-separation monitoring for the clinician's hand (docs/algorithms.md: standby and the clinician's hand;
ISO/TS 15066, ISO 13855).

The trigger distance between the hand's sphere and any link is the protective separation
distance ``S_p = S_h + S_r + S_s + C + Z_d + Z_r`` with
- ``S_h = v_h (T_r + T_s)``: the hand's travel during reaction and stopping;
- ``S_r = v_r T_r``: the arm's travel during the reaction time at its TCP speed limit;
- ``S_s = v_r T_s / 2``: the arm's stopping distance, braking linearly;
- ``C`` intrusion, ``Z_d`` tracking and ``Z_r`` robot position uncertainty.
``T_r`` is measured: one tracker frame (detection) + the p99 latency from tracker frame to the
command that used it + one control period. ``v_h`` is 2.0 m/s, or 1.6 m/s when that already gives
more than 0.5 m (ISO 13855), never less than 0.5 m then.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from .config import HandConfig


@dataclass(frozen=True)
class SeparationDistance:
    total_m: float
    human_m: float
    robot_reaction_m: float
    robot_stopping_m: float
    intrusion_m: float
    tracking_uncertainty_m: float
    robot_uncertainty_m: float
    reaction_time_s: float
    stopping_time_s: float
    human_speed_m_s: float
    robot_speed_m_s: float

    def as_dict(self) -> dict:
        # (read at the status rate of every arm process: dataclasses.asdict deep-copies each field)
        return {k: round(getattr(self, k), 5) for k in _SEPARATION_FIELDS}


_SEPARATION_FIELDS = tuple(f.name for f in fields(SeparationDistance))


def protective_separation(hand: HandConfig, reaction_time_s: float, robot_speed_m_s: float) -> SeparationDistance:
    T_r, T_s = reaction_time_s, hand.stopping_time_s
    fixed = (hand.intrusion_mm + hand.tracking_uncertainty_mm + hand.robot_uncertainty_mm) * 1e-3

    def total(v_h: float) -> tuple[float, float]:
        S_h = v_h * (T_r + T_s)
        return S_h, S_h + robot_speed_m_s * T_r + 0.5 * robot_speed_m_s * T_s + fixed

    v_h = hand.human_speed_mm_s * 1e-3
    S_h, S_p = total(v_h)
    if S_p > 0.5:
        v_far = hand.human_speed_far_mm_s * 1e-3
        S_h_far, S_p_far = total(v_far)
        if S_p_far >= 0.5:
            v_h, S_h, S_p = v_far, S_h_far, S_p_far
        else:
            S_h, S_p = S_h_far + (0.5 - S_p_far), 0.5
            v_h = v_far
    return SeparationDistance(S_p, S_h, robot_speed_m_s * T_r, 0.5 * robot_speed_m_s * T_s,
                              hand.intrusion_mm * 1e-3, hand.tracking_uncertainty_mm * 1e-3,
                              hand.robot_uncertainty_mm * 1e-3, T_r, T_s, v_h, robot_speed_m_s)
