"""Inverse kinematics: round trips through the forward model, refusal of unreachable poses."""

from __future__ import annotations

import numpy as np
import pytest

from planner.ik import inverse_kinematics
from planner.kinematics import ArmKinematics


@pytest.mark.parametrize("model", ["ur5", "ur10"])
def test_ik_round_trip(model: str) -> None:
    rng = np.random.default_rng(11)
    kin = ArmKinematics(model)
    solved = 0
    for _ in range(30):
        q = rng.uniform(-np.pi, np.pi, 6)
        T = kin.forward(q)
        sol = inverse_kinematics(kin, T[:3, 3], T[:3, :3], np.zeros(6))
        if sol is not None:
            np.testing.assert_allclose(kin.forward(sol), T, atol=1e-5)
            solved += 1
    assert solved >= 27


def test_ik_refuses_a_pose_out_of_reach() -> None:
    kin = ArmKinematics("ur5")
    assert inverse_kinematics(kin, np.array([1.5, 0.0, 0.2]), np.eye(3), np.zeros(6)) is None


def test_ik_respects_joint_limits() -> None:
    lower, upper = np.full(6, -0.5), np.full(6, 0.5)
    kin = ArmKinematics("ur5", q_lower=lower, q_upper=upper)
    T = kin.forward(np.array([2.5, -1.0, 1.0, 0.0, 1.0, 0.0]))  # needs joint 1 at 2.5 rad (or −0.64 rad)
    sol = inverse_kinematics(kin, T[:3, 3], T[:3, :3], np.zeros(6))
    assert sol is None or (np.all(sol >= lower) and np.all(sol <= upper))
