"""Forward kinematics and Jacobians of the UR5 and UR10 (docs/algorithms.md: joint velocities, eqs. 7–9), built in
pinocchio.

The chain is built from Universal Robots' published standard DH parameters, with the arm's base
pose in ``{G}`` as the placement of joint 1 and the tool (TCP) offset as a frame after the flange,
so every pose and Jacobian this module returns is already in the global frame ``{G}``.

In standard DH, joint i rotates about z_{i-1} of frame {i-1}; pinocchio's joint i frame *is* DH
frame {i-1}, so ``o_{i-1}`` and ``z_{i-1}`` of eq. 8 are the origin and z axis of pinocchio joint i.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
# Row l: which of the six joints move a point fixed to link l (joints 1..l of the serial chain).
_SUPPORT = np.tril(np.ones((7, 6)), -1)


@dataclass(frozen=True)
class URParameters:
    """Published DH parameters and hardware limits of one UR model (SI units)."""

    name: str
    d: tuple[float, ...]
    a: tuple[float, ...]
    alpha: tuple[float, ...]
    reach: float  # the datasheet's reach from the base axis, m
    max_joint_speed: tuple[float, ...]  # hardware joint speed limits, rad/s


_HALF_PI = np.pi / 2
UR_MODELS: dict[str, URParameters] = {
    "ur5": URParameters(
        name="ur5",
        d=(0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823),
        a=(0.0, -0.425, -0.39225, 0.0, 0.0, 0.0),
        alpha=(_HALF_PI, 0.0, 0.0, _HALF_PI, -_HALF_PI, 0.0),
        reach=0.850,
        max_joint_speed=(np.pi,) * 6,
    ),
    "ur10": URParameters(
        name="ur10",
        d=(0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922),
        a=(0.0, -0.612, -0.5723, 0.0, 0.0, 0.0),
        alpha=(_HALF_PI, 0.0, 0.0, _HALF_PI, -_HALF_PI, 0.0),
        reach=1.300,
        max_joint_speed=(2 * np.pi / 3, 2 * np.pi / 3, np.pi, np.pi, np.pi, np.pi),
    ),
}


def dh_link_transform(d: float, a: float, alpha: float) -> np.ndarray:
    """The constant part Tz(d)·Tx(a)·Rx(α) of a standard DH link transform."""
    ca, sa = np.cos(alpha), np.sin(alpha)
    return np.array([[1.0, 0, 0, a], [0, ca, -sa, 0], [0, sa, ca, d], [0, 0, 0, 1.0]])


def build_ur_model(
    params: URParameters,
    base: np.ndarray | None = None,
    tool: np.ndarray | None = None,
    q_lower: np.ndarray | None = None,
    q_upper: np.ndarray | None = None,
) -> pin.Model:
    """A pinocchio model of a UR arm with its base placed in {G} and frames ``flange`` and ``tcp``."""
    model = pin.Model()
    model.name = params.name
    lower = np.full(6, -2 * np.pi) if q_lower is None else np.asarray(q_lower, dtype=float)
    upper = np.full(6, 2 * np.pi) if q_upper is None else np.asarray(q_upper, dtype=float)
    placement = pin.SE3(np.eye(4) if base is None else np.asarray(base, dtype=float))
    parent = 0
    for i in range(6):
        joint_id = model.addJoint(
            parent,
            pin.JointModelRZ(),
            placement,
            f"joint{i + 1}",
            np.array([150.0]),
            np.array([params.max_joint_speed[i]]),
            lower[i : i + 1],
            upper[i : i + 1],
        )
        model.appendBodyToJoint(joint_id, pin.Inertia.Zero(), pin.SE3.Identity())
        placement = pin.SE3(dh_link_transform(params.d[i], params.a[i], params.alpha[i]))
        parent = joint_id
    flange_id = model.addFrame(pin.Frame("flange", parent, placement, pin.FrameType.OP_FRAME))
    tool_placement = placement * pin.SE3(np.eye(4) if tool is None else np.asarray(tool, dtype=float))
    model.addFrame(pin.Frame("tcp", parent, model.frames[flange_id].parentFrame, tool_placement,
                             pin.FrameType.OP_FRAME))
    return model


class ArmKinematics:
    """One arm's kinematics at one configuration: call :meth:`update` once per cycle, then read.

    Holds its own pinocchio ``Data``; not shared between threads.
    """

    def __init__(
        self,
        model_name: str,
        base: np.ndarray | None = None,
        tool: np.ndarray | None = None,
        q_lower: np.ndarray | None = None,
        q_upper: np.ndarray | None = None,
    ) -> None:
        self.params = UR_MODELS[model_name]
        self.model = build_ur_model(self.params, base, tool, q_lower, q_upper)
        self.data = self.model.createData()
        self.tcp_frame = self.model.getFrameId("tcp")
        self.q = np.zeros(6)
        self.q_lower = np.array(self.model.lowerPositionLimit)
        self.q_upper = np.array(self.model.upperPositionLimit)
        self.base = np.eye(4) if base is None else np.asarray(base, dtype=float)
        self.update(self.q)

    def update(self, q: np.ndarray) -> None:
        """Forward kinematics and every joint Jacobian at ``q`` (one pinocchio pass, ~1 µs)."""
        self.q = np.asarray(q, dtype=float)
        pin.computeJointJacobians(self.model, self.data, self.q)
        pin.updateFramePlacement(self.model, self.data, self.tcp_frame)

    def tcp_pose(self) -> np.ndarray:
        """4×4 pose of the TCP in {G}."""
        return self.data.oMf[self.tcp_frame].homogeneous

    def tcp_position(self) -> np.ndarray:
        return self.data.oMf[self.tcp_frame].translation.copy()

    def tcp_rotation(self) -> np.ndarray:
        return self.data.oMf[self.tcp_frame].rotation.copy()

    def tcp_jacobian(self) -> np.ndarray:
        """6×6 geometric Jacobian of the TCP: rows (v, ω) in {G}, v of the TCP point itself."""
        return pin.getFrameJacobian(self.model, self.data, self.tcp_frame, LWA)

    def joint_origin(self, joint: int) -> np.ndarray:
        """Origin in {G} of pinocchio joint ``joint`` (1..6), i.e. DH frame {joint−1}."""
        return self.data.oMi[joint].translation.copy()

    def joint_axis(self, joint: int) -> np.ndarray:
        """Rotation axis z_{joint−1} in {G} of joint ``joint`` (1..6)."""
        return self.data.oMi[joint].rotation[:, 2].copy()

    def chain_points(self) -> np.ndarray:
        """Positions in {G} of joints 1..6, the flange and the TCP: a polyline of the arm (8×3)."""
        points = [self.data.oMi[j].translation for j in range(1, 7)]
        flange = self.data.oMi[6] * self.model.frames[self.model.getFrameId("flange")].placement
        points.append(flange.translation)
        points.append(self.data.oMf[self.tcp_frame].translation)
        return np.array(points)

    def point_jacobian(self, link: int, point: np.ndarray) -> np.ndarray:
        """3×6 contact-point Jacobian J_c,v of a point fixed to link ``link`` (1..6), eqs. 7–9.

        Column i ≤ link is ``z_{i−1} × (p − o_{i−1})``; columns after the link are zero.
        """
        J = pin.getJointJacobian(self.model, self.data, link, LWA)
        r = np.asarray(point, dtype=float) - self.data.oMi[link].translation
        # v_p = v_o + ω × r = J_v − [r]× J_ω
        return J[:3] - pin.skew(r) @ J[3:]

    def normal_row(self, link: int, point: np.ndarray, n_hat: np.ndarray) -> np.ndarray:
        """``n̂ᵀ J_c,v`` (6,) for a point fixed to link ``link``: the speed of the point along n̂
        per joint velocity. Same as ``n̂ @ point_jacobian(link, point)`` without forming J_c,v
        (this runs for every damper row): since n̂ · (r × ω) = ω · (n̂ × r),
        n̂ᵀ(J_v − [r]× J_ω) = [n̂; r × n̂]ᵀ J, written out in floats (np.cross costs ≈ 17 µs)."""
        J = pin.getJointJacobian(self.model, self.data, link, LWA)
        r0, r1, r2 = (point - self.data.oMi[link].translation).tolist()
        n0, n1, n2 = n_hat.tolist()
        return np.array([n0, n1, n2, r1 * n2 - r2 * n1, r2 * n0 - r0 * n2, r0 * n1 - r1 * n0]) @ J

    def normal_rows(self, links: list[int], points: list[list[float]], normals: list[list[float]]) -> np.ndarray:
        """:meth:`normal_row` for m (link, point, n̂) at once, as an m×6 array, from the one world
        Jacobian ``data.J`` that :meth:`update` computed: the velocity of a point p fixed to link
        l is, per joint i ≤ l, ``v_i + ω_i × p`` (WORLD terms), so n̂ · it = [n̂; p × n̂] · (v_i, ω_i);
        the joints after l do not move it. One matrix product for every row, where a row at a
        time costs a Jacobian lookup and a product each."""
        if not links:
            return np.zeros((0, 6))
        weights = [[n0, n1, n2, p1 * n2 - p2 * n1, p2 * n0 - p0 * n2, p0 * n1 - p1 * n0]
                   for (p0, p1, p2), (n0, n1, n2) in zip(points, normals, strict=True)]
        return (np.array(weights) @ self.data.J) * _SUPPORT[links]

    def forward(self, q: np.ndarray) -> np.ndarray:
        """TCP pose at ``q`` without touching the cached state (for IK and checks)."""
        data = self.model.createData()
        pin.framesForwardKinematics(self.model, data, np.asarray(q, dtype=float))
        return data.oMf[self.tcp_frame].homogeneous.copy()


def dh_forward(params: URParameters, q: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
    """Flange pose by the plain DH product Π Rz(θ_i)·Tz(d_i)·Tx(a_i)·Rx(α_i); an independent check."""
    T = np.eye(4) if base is None else np.asarray(base, dtype=float).copy()
    for i, theta in enumerate(q):
        c, s = np.cos(theta), np.sin(theta)
        Rz = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        T = T @ Rz @ dh_link_transform(params.d[i], params.a[i], params.alpha[i])
    return T
