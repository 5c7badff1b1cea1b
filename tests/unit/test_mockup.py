"""The simulated catheter in experiment 1's mockup (simulators/mockup.py), against independent
truths: the daemon's in-plane deflection planner (planner.magnetics, another formulation and the
noisy map's fit), the straight tip without current or out of the field, and the mockup riding on
the arm that carries it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.kinematics import ArmKinematics
from planner.magnetics import DeflectionModel, FieldFit, coil_pose, plan_current, read_field_map
from simulators.mockup import MockupCatheter, MockupGeometry, true_field
from simulators.ur_controller import URControllerModel
from simulators.world import SimArm, SimBody, SimWorld

MAP = "armm_server/data/coil_field_map_1A.csv"
MODEL = DeflectionModel(6e-4, 0.05, 0.135, 0.01)  # the daemon's default catheter
TRUE_FIELD = true_field(MAP)


class Room:
    def __init__(self) -> None:
        self.world = SimWorld()
        self.world.add_body(SimBody("MOCKUP", np.array([0.26, 0.1, 0.37]), np.eye(3), np.zeros((0, 3))))
        self.coil: np.ndarray | None = None
        self.current = 0.0
        self.inserted_mm = 0.0
        self.catheter = MockupCatheter(self.world, MockupGeometry(), MODEL, TRUE_FIELD, lambda: self.coil,
                                       lambda: self.current, self.ticks, lambda: 0.0)

    def ticks(self) -> float:
        return self.inserted_mm / (2 * math.pi * 10.0) * 4096


@pytest.mark.parametrize("angle_deg", [15.0, 31.0, 47.0, 63.0])
def test_with_the_coil_where_the_daemon_plans_it_the_tip_bends_to_the_planned_angle(angle_deg: float) -> None:
    """The daemon plans in the bending plane with the map's fit; the simulation solves the
    equilibrium in 3D with the noise-free coil: the two agree to a fraction of a degree."""
    fit = FieldFit.fit(*read_field_map(MAP), "multipole", 7)
    angle = math.radians(angle_deg)
    best, _ = plan_current(MODEL, fit, angle, [angle + math.radians(lead) for lead in (0, 10, 20, 30, 45)],
                           0.03, 6.0)
    assert best is not None
    room = Room()
    room.inserted_mm = 120.0
    base, e1, e2, _ = room.catheter.frame()
    np.testing.assert_allclose(base, [0.18, -0.06, 0.31], atol=1e-9)  # 120 − 20 − 60 mm along the aorta
    plane = MODEL.magnet_position(angle)
    tip = base + plane[0] * e1 + plane[1] * e2
    beta = best.field_direction
    room.coil = coil_pose(tip, math.cos(beta) * e1 + math.sin(beta) * e2, 0.03, reference_x=np.cross(e1, e2))
    room.current = best.current
    truth = room.catheter.truth()
    assert truth["followed"] is True
    assert truth["angle_deg"] == pytest.approx(angle_deg, abs=0.3)
    np.testing.assert_allclose(np.array(truth["tip_mm"]) * 1e-3, tip, atol=0.5e-3)
    assert truth["field_mt"] == pytest.approx(abs(best.current) * float(np.linalg.norm(
        TRUE_FIELD.field_and_gradient(np.array([0.0, 0.0, 0.03]))[0])) * 1e3, rel=0.05)
    again = room.catheter.truth()  # held: followed from where it was, the same equilibrium
    assert again["angle_deg"] == pytest.approx(truth["angle_deg"], abs=1e-6)


def test_the_tip_is_straight_without_current_and_with_the_coil_out_of_reach() -> None:
    room = Room()
    room.inserted_mm = 100.0
    room.coil = coil_pose(np.array([0.18, 0.0, 0.31]), np.array([-1.0, 0.0, 0.0]), 0.03)
    straight = room.catheter.truth()
    assert straight["angle_deg"] == 0.0 and straight["in_mockup"] is True
    np.testing.assert_allclose(straight["tip_direction"], [0.0, 1.0, 0.0], atol=1e-9)
    room.current = -5.0
    room.coil = coil_pose(np.array([0.18, 0.0, 0.31]), np.array([-1.0, 0.0, 0.0]), 0.5)  # beyond the map
    far = room.catheter.truth()
    assert abs(far["angle_deg"]) < 1e-6 and far["field_mt"] == 0.0


def test_before_the_mouth_the_tip_is_not_in_the_mockup_and_without_one_there_is_no_tip() -> None:
    room = Room()
    room.inserted_mm = 10.0
    assert room.catheter.truth()["in_mockup"] is False
    room.world.remove_body("MOCKUP")
    assert room.catheter.truth()["tip_mm"] is None


def test_a_carried_body_rides_on_the_arm_tcp_and_breathes_in_the_room() -> None:
    world = SimWorld()
    base, tool = np.eye(4), np.eye(4)
    base[0, 3], tool[2, 3] = 0.65, 0.12
    kin = ArmKinematics("ur5", base, tool)
    q = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
    controller = URControllerModel("ur5", q, 500, kin.q_lower, kin.q_upper)
    world.arms["ur5"] = SimArm("ur5", controller, kin, tool_body="UR5")
    offset = np.array([0.01, 0.02, 0.08])
    from simulators.world import Motion

    world.add_body(SimBody("MOCKUP", offset, np.eye(3), np.zeros((0, 3)), carried_by="ur5",
                           motion=Motion("sine", (1.0, 0.0, 0.0), 0.005, 4.0)))
    tcp = kin.forward(q)
    p, R = world.pose_of(world.bodies["MOCKUP"], 1.0)  # a quarter breath: +5 mm along x in {G}
    np.testing.assert_allclose(p, tcp[:3, :3] @ offset + tcp[:3, 3] + [0.005, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(R, tcp[:3, :3], atol=1e-12)
    controller.q = q + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])  # the arm turns: the body goes with it
    moved = kin.forward(controller.q)
    p2, _ = world.pose_of(world.bodies["MOCKUP"], 2.0)
    np.testing.assert_allclose(p2, moved[:3, :3] @ offset + moved[:3, 3], atol=1e-9)
    names = [name for name, _, _ in world.ground_truth(0.0)]
    assert "MOCKUP" in names and "UR5" in names
