"""UR kinematics against independent truths: published zero-pose values, a hand-written DH
product, and finite differences for the Jacobians."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from planner.kinematics import UR_MODELS, ArmKinematics, dh_forward
from planner.se3 import transform_from_rotvec

RNG = np.random.default_rng(20261212)

# Flange position at q = 0 from the published DH tables: (a2 + a3, −(d4 + d6), d1 − d5).
PUBLISHED_ZERO_POSE = {
    "ur5": (-0.81725, -0.19145, -0.005491),
    "ur10": (-1.1843, -0.256141, 0.0116),
}


@pytest.mark.parametrize("model", ["ur5", "ur10"])
def test_zero_pose_matches_published_value(model: str) -> None:
    kin = ArmKinematics(model)
    kin.update(np.zeros(6))
    np.testing.assert_allclose(kin.tcp_position(), PUBLISHED_ZERO_POSE[model], atol=1e-9)
    # At q = 0 the flange's z axis points along −y of the base (wrist 3 axis), x along −x.
    np.testing.assert_allclose(kin.tcp_rotation() @ [0, 0, 1], [0, -1, 0], atol=1e-9)


@pytest.mark.parametrize("model", ["ur5", "ur10"])
def test_forward_kinematics_matches_hand_written_dh_chain(model: str) -> None:
    base = transform_from_rotvec(np.array([0.3, -0.2, 0.05]), np.array([0.0, 0.0, 0.7]))
    kin = ArmKinematics(model, base=base)
    for _ in range(50):
        q = RNG.uniform(-np.pi, np.pi, 6)
        kin.update(q)
        np.testing.assert_allclose(kin.tcp_pose(), dh_forward(UR_MODELS[model], q, base), atol=1e-12)


@pytest.mark.parametrize("model", ["ur5", "ur10"])
def test_tool_offset_is_applied_in_the_flange_frame(model: str) -> None:
    tool = transform_from_rotvec(np.array([0.0, 0.0, 0.18]), np.zeros(3))
    kin = ArmKinematics(model, tool=tool)
    q = RNG.uniform(-np.pi, np.pi, 6)
    kin.update(q)
    flange = dh_forward(UR_MODELS[model], q)
    np.testing.assert_allclose(kin.tcp_position(), flange[:3, 3] + 0.18 * flange[:3, 2], atol=1e-12)


def _numeric_tcp_jacobian(kin: ArmKinematics, q: np.ndarray, h: float = 1e-7) -> np.ndarray:
    J = np.zeros((6, 6))
    T0 = kin.forward(q)
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        Tp, Tm = kin.forward(q + dq), kin.forward(q - dq)
        J[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        J[3:, i] = (pin.log3(Tp[:3, :3] @ T0[:3, :3].T) - pin.log3(Tm[:3, :3] @ T0[:3, :3].T)) / (2 * h)
    return J


@pytest.mark.parametrize("model", ["ur5", "ur10"])
def test_geometric_jacobian_matches_finite_differences(model: str) -> None:
    tool = transform_from_rotvec(np.array([0.01, 0.02, 0.15]), np.array([0.1, 0.0, 0.0]))
    kin = ArmKinematics(model, tool=tool)
    for _ in range(20):
        q = RNG.uniform(-np.pi, np.pi, 6)
        kin.update(q)
        np.testing.assert_allclose(kin.tcp_jacobian(), _numeric_tcp_jacobian(kin, q), atol=1e-6)


@pytest.mark.parametrize("model", ["ur5", "ur10"])
@pytest.mark.parametrize("link", [1, 2, 3, 4, 5, 6])
def test_contact_point_jacobian_matches_finite_differences(model: str, link: int) -> None:
    kin = ArmKinematics(model)
    q = RNG.uniform(-np.pi, np.pi, 6)
    kin.update(q)
    local = RNG.uniform(-0.1, 0.1, 3)  # a point fixed to the link, in the link's frame
    M = kin.data.oMi[link]
    point = M.rotation @ local + M.translation
    J = kin.point_jacobian(link, point)

    def point_at(qq: np.ndarray) -> np.ndarray:
        data = kin.model.createData()
        pin.forwardKinematics(kin.model, data, qq)
        m = data.oMi[link]
        return m.rotation @ local + m.translation

    h = 1e-7
    numeric = np.column_stack([(point_at(q + h * e) - point_at(q - h * e)) / (2 * h) for e in np.eye(6)])
    np.testing.assert_allclose(J, numeric, atol=1e-6)
    # the damper row's shortcut: n̂ᵀ J_c,v without forming J_c,v
    n_hat = RNG.normal(size=3)
    n_hat /= np.linalg.norm(n_hat)
    np.testing.assert_allclose(kin.normal_row(link, point, n_hat), n_hat @ numeric, atol=1e-6)
    # all rows at once, from the world Jacobian: the same row, and zero for the joints after the link
    rows = kin.normal_rows([link, link], [point.tolist(), point.tolist()], [n_hat.tolist(), (-n_hat).tolist()])
    np.testing.assert_allclose(rows[0], n_hat @ numeric, atol=1e-6)
    np.testing.assert_allclose(rows[1], -rows[0], atol=1e-15)
    assert not rows[:, link:].any()
    # eq. 8: column i ≤ link is z_{i−1} × (p − o_{i−1}); columns after the link are zero (eq. 9)
    for i in range(1, 7):
        expected = np.cross(kin.joint_axis(i), point - kin.joint_origin(i)) if i <= link else np.zeros(3)
        np.testing.assert_allclose(J[:, i - 1], expected, atol=1e-12)


def test_chain_points_end_at_the_tcp() -> None:
    kin = ArmKinematics("ur10", tool=transform_from_rotvec(np.array([0, 0, 0.2]), np.zeros(3)))
    kin.update(RNG.uniform(-np.pi, np.pi, 6))
    points = kin.chain_points()
    assert points.shape == (8, 3)
    np.testing.assert_allclose(points[-1], kin.tcp_position())
    np.testing.assert_allclose(np.linalg.norm(points[-1] - points[-2]), 0.2, atol=1e-12)
