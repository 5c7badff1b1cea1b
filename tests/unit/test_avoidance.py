"""The obstacle-aware step in closed loop on an ideal velocity-tracking UR10: static boxes between
the TCP and its goal, and a box driven at the arm. Zero collisions; clearance never below r1 − 2 mm."""

from __future__ import annotations

import numpy as np
import pytest

from planner.arm_geometry import coil_tool, ur_capsules
from planner.avoidance import AvoidanceGains, AvoidancePlanner, ObstacleInput, sphere_input
from planner.avoidance import box_input as make_box
from planner.distance import ArmCollisionModel
from planner.kinematics import ArmKinematics
from planner.limits import JointLimits
from planner.se3 import transform_from_rotvec
from planner.step import FreeSpaceGains, Target

DT = 0.002
Q0 = np.array([3.1416, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
LIMITS = JointLimits(np.array([1.05] * 3 + [1.57] * 3), np.full(6, 3.0), np.full(6, -2 * np.pi),
                     np.full(6, 2 * np.pi))
R1 = AvoidanceGains().r1


def make_planner() -> AvoidancePlanner:
    base = transform_from_rotvec(np.array([-0.65, 0.0, 0.0]), np.zeros(3))
    tool = transform_from_rotvec(np.array([0.0, 0.0, 0.18]), np.zeros(3))
    kin = ArmKinematics("ur10", base, tool)
    flange = kin.model.frames[kin.model.getFrameId("flange")].placement.homogeneous
    model = ArmCollisionModel(ur_capsules("ur10"), coil_tool(0.05, 0.16, 0.02), flange)
    return AvoidancePlanner(kin, model, LIMITS, FreeSpaceGains())


def box_input(center: np.ndarray, half: np.ndarray, velocity: np.ndarray | None = None) -> ObstacleInput:
    return make_box("OBS", center, np.eye(3), half, velocity)


def test_arm_goes_around_static_boxes_between_tcp_and_goal() -> None:
    rng = np.random.default_rng(2026)
    reached = 0
    scenes = 6
    for _ in range(scenes):
        planner = make_planner()
        kin = planner.kin
        q, qd = Q0.copy(), np.zeros(6)
        kin.update(q)
        T = kin.forward(q)
        p0 = T[:3, 3]
        goal = p0 + np.array([rng.uniform(-0.1, 0.1), -rng.uniform(0.35, 0.5), rng.uniform(-0.05, 0.05)])
        center = 0.5 * (p0 + goal) + np.array([rng.uniform(-0.03, 0.03), 0.0, rng.uniform(-0.12, -0.04)])
        half = np.array([rng.uniform(0.04, 0.09), rng.uniform(0.02, 0.04), rng.uniform(0.08, 0.15)])
        obstacle = box_input(center, half)
        target = Target(goal, T[:3, :3])
        clearance = np.inf
        for _ in range(6000):
            kin.update(q)
            result = planner.step(target, [obstacle], qd, DT)
            clearance = min(clearance, result.min_distance)
            assert result.qp_ok, result.qp_status
            if result.reached:
                reached += 1
                break
            qd = result.qd
            q = q + qd * DT
        assert clearance > 0.0, "collision"
        assert clearance >= R1 - 0.002, f"clearance {clearance * 1e3:.1f} mm"
    assert reached >= scenes - 1


def test_a_box_driven_at_the_arm_is_kept_beyond_r1_by_the_feed_forward() -> None:
    planner = make_planner()
    kin = planner.kin
    q, qd = Q0.copy(), np.zeros(6)
    kin.update(q)
    T = kin.forward(q)
    target = Target(T[:3, 3].copy(), T[:3, :3])  # hold the pose
    half = np.array([0.05, 0.05, 0.05])
    start = T[:3, 3] + np.array([0.0, -0.35, 0.0])
    velocity = np.array([0.0, 0.2, 0.0])  # 0.2 m/s straight at the coil
    clearance = np.inf
    for k in range(int(2.0 / DT)):
        center = start + velocity * min(k * DT, 1.5)
        moving = velocity if k * DT < 1.5 else np.zeros(3)
        kin.update(q)
        result = planner.step(target, [box_input(center, half, moving)], qd, DT)
        clearance = min(clearance, result.min_distance)
        qd = result.qd
        q = q + qd * DT
    assert clearance >= R1 - 0.002, f"clearance {clearance * 1e3:.1f} mm"


def test_without_obstacles_the_step_is_the_free_space_step() -> None:
    planner = make_planner()
    planner.kin.update(Q0)
    T = planner.kin.forward(Q0)
    far = sphere_input("FAR", np.array([3.0, 3.0, 3.0]), 0.1)
    result = planner.step(Target(T[:3, 3] + np.array([0.1, 0.0, 0.0]), T[:3, :3]), [far], np.zeros(6), DT)
    assert result.rows == 0 and result.qp_status == "free space" and np.linalg.norm(result.v_r) == 0.0
    assert np.all(np.abs(result.qd) <= LIMITS.acceleration * DT + 1e-12)


def test_the_inactive_rows_fast_path_is_the_qp_optimum() -> None:
    """When no row binds, the step skips OSQP; its answer must be what OSQP would have said."""
    from planner.qp import CollisionQP
    from planner.step import damped_least_squares

    planner = make_planner()
    kin = planner.kin
    kin.update(Q0)
    T = kin.forward(Q0)
    target = Target(T[:3, 3] + np.array([0.0, 0.003, 0.0]), T[:3, :3])
    far_side = make_box("OBS", T[:3, 3] + np.array([0.0, -0.12, 0.0]), np.eye(3), np.array([0.03, 0.03, 0.03]))
    # steady motion: the previous command is already the task's solution, so the box does not bind
    first = planner.step(target, [far_side], np.zeros(6), DT)
    qd_prev, _, _ = damped_least_squares(kin.tcp_jacobian(), np.concatenate([first.v_e, first.omega]), 0.04, 0.04)
    result = planner.step(target, [far_side], qd_prev, DT)
    assert result.rows > 0 and result.qp_status == "rows inactive"
    # the same problem through OSQP
    from planner.limits import velocity_bounds
    from planner.potential import smoothing
    from planner.qp import damper_row

    pairs = [p for p in planner.pairs([far_side]) if p.distance < planner.avoid.rows_within]
    rows, bounds = zip(*[damper_row(kin.point_jacobian(p.link, p.p_r), p.normal, p.distance, np.zeros(3),
                                    smoothing(p.distance, 0.03, 0.05), 0.1, 0.02, 0.03) for p in pairs], strict=True)
    lower, upper = velocity_bounds(kin.q, qd_prev, DT, LIMITS)
    twist = np.concatenate([result.v_e, result.omega])
    reference = CollisionQP(weights=np.array([1, 1, 1, 0.1, 0.1, 0.1])).solve(
        kin.tcp_jacobian(), twist, np.array(rows), np.array(bounds), lower, upper)
    assert reference.ok and reference.active_rows == 0
    # equal up to the QP's ε‖q̇‖² regularisation, which the exact solution does not have
    np.testing.assert_allclose(result.qd, reference.qd, atol=1e-4)
    J = kin.tcp_jacobian()
    assert np.linalg.norm(J @ result.qd - twist) <= np.linalg.norm(J @ reference.qd - twist) + 1e-12


def test_feed_forward_and_latency_compensation_hold_the_margin() -> None:
    """Without the obstacle-velocity feed-forward a 0.25 m/s box breaks through; with it and
    the rows judging the box where it will be after 50 ms of latency, r1 holds."""
    from bench.latency import run

    assert run(0.25, 0.0, feed_forward=False, compensate=False) < 0.0
    assert run(0.25, 0.05, feed_forward=True, compensate=True) >= R1 - 0.002


def test_reciprocal_rows_share_the_approach_and_others_feed_the_velocity_forward() -> None:
    """Against a part of the other arm that keeps its own rows, each arm takes half of the approach
    allowance and ignores the part's velocity; against anything else the velocity is fed forward."""
    from planner.distance import Proximity

    planner = make_planner()
    kin = planner.kin
    kin.update(Q0)
    a = planner.avoid
    normal = np.array([0.0, 1.0, 0.0])
    pair = Proximity("tool", 6, "ur5:tool", 0.07, kin.tcp_position(), kin.tcp_position() - 0.07 * normal, normal)
    approaching = np.array([0.0, 0.2, 0.0])  # 0.2 m/s along n̂, towards the arm
    other = ObstacleInput("ur5:tool", make_box("X", np.zeros(3), np.eye(3), np.full(3, 0.01)).geometry,
                          np.zeros(3), 0.0, approaching, 0.05, group="ur5")
    rows, bounds = planner._damper_rows([pair], [other])
    assert bounds[0] == pytest.approx(a.v_approach_max - 0.2)  # s(70 mm) = 1, less the closing speed
    np.testing.assert_allclose(rows[0], -normal @ kin.point_jacobian(6, pair.p_r), atol=1e-12)
    other.reciprocal = True
    _, bounds = planner._damper_rows([pair], [other])
    assert bounds[0] == pytest.approx(0.5 * a.v_approach_max)
    inside = Proximity("tool", 6, "ur5:tool", 0.02, pair.p_r, pair.p_r - 0.02 * normal, normal)
    _, bounds = planner._damper_rows([inside], [other])
    assert bounds[0] == pytest.approx(-0.5 * a.v_recover)  # half the separation each



@pytest.mark.parametrize("start_offset_mm", [(31, 23, 34), (10, 40, 20), (50, 10, 45), (-20, 30, 30)])
def test_a_goal_just_behind_a_box_and_below_its_top_is_reached_from_beyond_it(start_offset_mm) -> None:
    """The stall the daemon met under a breathing box (the e2e scene): the goal 11 cm behind a box's
    face (within r_c) and below its top, the TCP overshot past the goal. The attraction then points
    at the box, and the paper's repulsion with its "go up" tangent balanced it short of the goal for
    good; the straight way to the goal clears the box by more than r2, so the box must not repel."""
    from planner.ik import inverse_kinematics

    planner = make_planner()
    kin = planner.kin
    kin.update(Q0)
    R = kin.forward(Q0)[:3, :3]
    goal = np.array([0.038, 0.450, 0.467])
    start = goal + np.array(start_offset_mm) * 1e-3
    q = inverse_kinematics(kin, start, R, Q0)
    assert q is not None
    qd = np.zeros(6)
    obstacle = box_input(np.array([0.048, 0.307, 0.400]), np.array([0.080, 0.030, 0.150]))  # top at z = 550 mm
    target = Target(goal, R)
    clearance, reached = np.inf, False
    for _ in range(int(5.0 / DT)):
        kin.update(q)
        result = planner.step(target, [obstacle], qd, DT)
        clearance = min(clearance, result.min_distance)
        if result.reached:
            reached = True
            break
        qd = result.qd
        q = q + qd * DT
    assert clearance >= R1 - 0.002
    assert reached, f"stuck {result.position_error * 1e3:.1f} mm short, v_r = {result.v_r}"


def test_the_detour_weight_of_a_group_is_its_most_cautious_pair_and_counts_a_closing_obstacle() -> None:
    """The other arm repels as one obstacle through its nearest part; whether the straight way is
    clear is judged over all of its parts (its nearest may be clear while another is in the way)."""
    from planner.distance import Proximity

    planner = make_planner()
    kin = planner.kin
    kin.update(Q0)
    p = kin.tcp_position()
    to_goal = np.array([0.0, -0.3, 0.0])
    shape = make_box("X", np.zeros(3), np.eye(3), np.full(3, 0.01)).geometry
    wrist = ObstacleInput("ur5:wrist", shape, np.zeros(3), 0.0, np.zeros(3), 0.05, group="ur5")
    upper = ObstacleInput("ur5:upper_arm", shape, np.zeros(3), 0.0, np.zeros(3), 0.05, group="ur5")
    inputs = {o.name: o for o in (wrist, upper)}
    beside = Proximity("tool", 6, "ur5:wrist", 0.08, p, p - 0.08 * np.array([1.0, 0, 0]), np.array([1.0, 0, 0]))
    ahead = Proximity("tool", 6, "ur5:upper_arm", 0.12, p, p - 0.12 * np.array([0, 1.0, 0]), np.array([0, 1.0, 0]))
    assert planner._detour_weights([beside], inputs, to_goal, 0.25).get("ur5", 0.0) == 0.0  # the nearest part is clear
    assert planner._detour_weights([beside, ahead], inputs, to_goal, 0.25) == {"ur5": 1.0}  # another is in the way
    wrist.velocity = np.array([0.25, 0.0, 0.0])  # the clear part coming at the arm: there before the arm is past
    assert planner._detour_weights([beside], inputs, to_goal, 0.25)["ur5"] == 1.0
