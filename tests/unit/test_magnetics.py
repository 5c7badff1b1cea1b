"""The coil model, the field fit, the wrench, the coil pose and the deflection model against
independent truths: magpylib's current loops and cylinder magnet, the thick-solenoid formula,
finite differences, scipy's rotations."""

from __future__ import annotations

import itertools
import math

import magpylib as magpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from planner.magnetics import (
    CoilModel,
    DeflectionModel,
    FieldFit,
    OutsideFieldMap,
    coil_pose,
    read_field_map,
    rotation_between,
    synthetic_field_map,
    thick_solenoid_on_axis,
    wrench,
)

MODEL = CoilModel()
AIR = CoilModel(core_radius=0.0)
MAP = "armm_server/data/coil_field_map_1A.csv"


@pytest.fixture(scope="module")
def fit() -> FieldFit:
    return FieldFit.fit(*read_field_map(MAP), "multipole", 7)


def off_axis_points(n: int = 40, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    phi = rng.uniform(0, 2 * np.pi, n)
    rho = rng.uniform(0, 0.09, n)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), rng.uniform(0.015, 0.2, n)], axis=1)


def test_the_winding_matches_the_thick_solenoid_formula_on_axis() -> None:
    z = np.array([0.0, 0.01, 0.03, 0.05, 0.1, 0.2])
    ours = AIR.field(np.stack([0 * z, 0 * z, z], axis=1))[:, 2]
    formula = thick_solenoid_on_axis(z, AIR.turns, AIR.inner_radius, AIR.outer_radius, AIR.length)
    np.testing.assert_allclose(ours, formula, rtol=2e-3)


def test_the_cored_coil_matches_magpylib_loops_and_a_magnetised_cylinder_off_axis() -> None:
    radii, heights, currents = MODEL.winding()
    coil = magpy.Collection(*(magpy.current.Circle(current=float(i), diameter=2 * float(r), position=(0, 0, float(z)))
                              for r, z, i in zip(radii, heights, currents, strict=True)))
    M = MODEL.magnetisation
    core = magpy.magnet.Cylinder(polarization=(0, 0, 4e-7 * math.pi * M),
                                 dimension=(2 * MODEL.core_radius, MODEL.core_length),
                                 position=(0, 0, -0.5 * MODEL.core_length))
    points = off_axis_points()
    expected = coil.getB(points) + core.getB(points)
    np.testing.assert_allclose(MODEL.field(points), expected, rtol=5e-3, atol=2e-6)


def test_the_core_multiplies_the_near_field_as_the_reference_notes_say() -> None:
    z = np.array([[0, 0, 0.05], [0, 0, 0.2]])
    gain = MODEL.field(z)[:, 2] / AIR.field(z)[:, 2]
    assert gain[0] == pytest.approx(2.8, rel=0.05) and gain[1] == pytest.approx(2.2, rel=0.05)
    assert MODEL.demagnetising_factor == pytest.approx(0.116, rel=0.05)  # numeric cylinder, L/D = 3.3


def test_the_shipped_map_is_the_model_surveyed_with_noise() -> None:
    x, z, _, bz = read_field_map(MAP)
    truth = MODEL.field(np.stack([x, 0 * x, z], axis=1))
    sigma = 0.02e-3 + 0.002 * np.hypot(truth[:, 0], truth[:, 2])
    assert np.sqrt(np.mean(((bz - truth[:, 2]) / sigma) ** 2)) == pytest.approx(1.0, rel=0.15)
    assert z.min() == pytest.approx(0.010) and z.max() == pytest.approx(0.200)


def test_the_multipole_fit_recovers_the_model_and_is_divergence_and_curl_free(fit: FieldFit) -> None:
    assert fit.stats["rmse_mT"] < 0.1
    points = off_axis_points(seed=1)
    points = points[fit.contains(points)]
    truth = MODEL.field(points)
    error = np.linalg.norm(fit.field_at(points) - truth, axis=1)
    assert np.all(error < 0.02 * np.linalg.norm(truth, axis=1) + 0.05e-3)
    for p in points:
        _, G = fit.field_and_gradient(p)
        scale = np.abs(G).max()
        assert abs(np.trace(G)) < 1e-6 * scale  # ∇·B = 0
        np.testing.assert_allclose(G, G.T, atol=1e-6 * scale)  # ∇×B = 0 (current-free region)


def test_a_raw_polynomial_in_distance_does_not_fit_the_near_field() -> None:
    data = read_field_map(MAP)
    multipole = FieldFit.fit(*data, "multipole", 7)
    raw = FieldFit.fit(*data, "poly", 5)
    assert raw.stats["rmse_mT"] > 10 * multipole.stats["rmse_mT"]


def test_the_fit_refuses_points_outside_its_map(fit: FieldFit) -> None:
    for p in ([0, 0, 0.005], [0, 0, 0.25], [0.15, 0, 0.05]):
        with pytest.raises(OutsideFieldMap, match="outside the field map"):
            fit.field_and_gradient(np.array(p, dtype=float))


def test_the_fit_is_linear_in_the_gain_of_the_map() -> None:
    x, z, bx, bz = read_field_map(MAP)
    one = FieldFit.fit(x, z, bx, bz)
    two = FieldFit.fit(x, z, 2 * bx, 2 * bz)
    p = np.array([[0.01, 0.02, 0.05]])
    np.testing.assert_allclose(two.field_at(p), 2 * one.field_at(p), rtol=1e-9)


def test_the_wrench_is_the_gradient_of_the_energy_and_the_cross_product(fit: FieldFit) -> None:
    p = np.array([0.012, -0.006, 0.045])
    m = np.array([0.05, -0.1, 0.08])
    B, G = fit.field_and_gradient(p)
    force, torque = wrench(B, G, m)
    h = 1e-6
    energy = [(m @ fit.field_at((p + h * e)[None])[0] - m @ fit.field_at((p - h * e)[None])[0]) / (2 * h)
              for e in np.eye(3)]
    np.testing.assert_allclose(force, energy, rtol=1e-5)
    np.testing.assert_allclose(torque, np.cross(m, B))
    _, parallel = wrench(B, G, 0.135 * B / np.linalg.norm(B))
    np.testing.assert_allclose(parallel, 0.0, atol=1e-15)


def test_the_on_axis_pull_matches_the_reference_figure() -> None:
    """N45 m = 0.135 A·m² aligned on the axis at 50 mm, 6 A: F ≈ 118 mN towards the coil (notes a4)."""
    p = np.array([0.0, 0.0, 0.05])
    h = 1e-5
    B = MODEL.field(p[None])[0] * 6
    up, down = p + np.array([0, 0, h]), p - np.array([0, 0, h])
    dBz = (MODEL.field(up[None])[0, 2] - MODEL.field(down[None])[0, 2]) / (2 * h) * 6
    assert B[2] * 1e3 == pytest.approx(24.8, rel=0.03)
    assert 0.135 * dBz * 1e3 == pytest.approx(-118.5, rel=0.05)


@pytest.mark.parametrize("seed", range(20))
def test_rodrigues_matches_scipy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=(2, 3))
    R = rotation_between(a, b)
    np.testing.assert_allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)
    expected, _ = Rotation.align_vectors(b[None], a[None])
    np.testing.assert_allclose(R, expected.as_matrix(), atol=1e-9)


def test_rodrigues_parallel_and_antiparallel() -> None:
    a = np.array([0.3, -0.2, 0.9])
    np.testing.assert_allclose(rotation_between(a, 2 * a), np.eye(3), atol=1e-12)
    R = rotation_between(a, -a)
    np.testing.assert_allclose(R @ (a / np.linalg.norm(a)), -a / np.linalg.norm(a), atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    z = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(rotation_between(z, -z) @ z, -z, atol=1e-12)


def test_the_coil_pose_puts_the_tip_on_the_axis_at_the_standoff() -> None:
    tip = np.array([-0.1, 0.05, 0.15])
    d = np.array([0.0, 0.6, 0.8])
    for roll in (0.0, 0.7, -2.0):
        T = coil_pose(tip, d, 0.03, roll)
        np.testing.assert_allclose(T[:3, 3], tip + 0.03 * d, atol=1e-12)
        np.testing.assert_allclose(T[:3, 2], -d, atol=1e-12)  # z along r_μ, from the coil to the tip
        tip_in_coil = T[:3, :3].T @ (tip - T[:3, 3])
        np.testing.assert_allclose(tip_in_coil, [0, 0, 0.03], atol=1e-12)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_the_pseudo_rigid_body_matches_constant_curvature_for_a_pure_moment() -> None:
    """A uniform perpendicular field and no gradient: the PRBM end-moment constants reproduce the
    exact Euler solution EI θ / L = m B sin(β − θ) (40.4° at 20 mT for nylon)."""
    model = DeflectionModel(bending_stiffness=1.5e-4, free_length=0.05, magnet_length=1e-9)
    B1 = np.array([0.0, 0.0, -0.020])  # 20 mT at 1 A, pointing along +β in the plane (see loads())
    G1 = np.zeros((3, 3))
    theta = model.tip_angle(1.0, math.radians(90), B1, G1)
    residual = 1.5e-4 * theta / 0.05 - 0.135 * 0.020 * math.sin(math.radians(90) - theta)
    assert abs(residual) < 0.02 * 0.135 * 0.020  # within the PRBM's error
    assert math.degrees(theta) == pytest.approx(40.4, abs=1.0)


@pytest.fixture(scope="module")
def axis(fit: FieldFit):
    return fit.field_and_gradient(np.array([0.0, 0.0, 0.03]))


@pytest.mark.parametrize("angle_deg", [5.0, 20.0, 45.0, 60.0])
@pytest.mark.parametrize("lead_deg", [10.0, 20.0])
def test_inverse_after_forward_is_the_identity(axis, angle_deg: float, lead_deg: float) -> None:
    model = DeflectionModel()
    B1, G1 = axis
    beta = math.radians(angle_deg + lead_deg)
    current = model.current_for(math.radians(angle_deg), beta, B1, G1, 6.0)
    assert current is not None and abs(current) <= 6.0
    assert math.degrees(model.tip_angle(current, beta, B1, G1)) == pytest.approx(angle_deg, abs=1e-4)


def test_the_tip_angle_rises_monotonically_with_the_current(axis) -> None:
    model = DeflectionModel()
    B1, G1 = axis
    beta = math.radians(50.0)
    currents = np.linspace(0, 6, 25)
    angles = [model.tip_angle(-i, beta, B1, G1) for i in currents]
    assert all(b > a for a, b in itertools.pairwise(angles))
    assert model.tip_angle(+1.0, beta, B1, G1) < 0 < model.tip_angle(-1.0, beta, B1, G1)  # the sign bends


def test_an_angle_beyond_the_current_limit_has_no_current(axis) -> None:
    model = DeflectionModel()
    B1, G1 = axis
    assert model.current_for(math.radians(85.0), math.radians(95.0), B1, G1, 0.5) is None


def test_synthetic_map_rows_are_what_the_model_gives_without_noise() -> None:
    rows = synthetic_field_map(MODEL, np.array([-20.0, 30.0]), np.array([40.0]), 0.0, 0.0)
    truth = MODEL.field(np.array([[-0.02, 0, 0.04], [0.03, 0, 0.04]])) * 1e3
    np.testing.assert_allclose(rows[:, 2:], truth, rtol=1e-12)


def test_a_held_coil_brings_the_tip_to_the_planned_angle_only_when_the_plan_is_stable(fit: FieldFit) -> None:
    """Planning puts the coil relative to the deflected tip; with the coil then held there and the
    current ramped from 0, the tip must follow to that equilibrium. It does for a small field lead;
    for 60° with a 45° lead at 30 mm it settles near straight instead (the plan would lie)."""
    model = DeflectionModel(bending_stiffness=6e-4)
    standoff = 0.03
    B1, G1 = fit.field_and_gradient(np.array([0.0, 0.0, standoff]))
    outcomes = {}
    for lead_deg in (20.0, 45.0):
        angle, beta = math.radians(60.0), math.radians(60.0 + lead_deg)
        current = model.current_for(angle, beta, B1, G1, 6.0)
        assert current is not None
        coil = model.magnet_position(angle) + standoff * np.array([math.cos(beta), math.sin(beta)])
        path = model.fixed_coil_path(np.linspace(0.0, current, 41), coil, beta, fit)
        outcomes[lead_deg] = math.degrees(path[-1])
        assert np.all(np.diff(path[np.isfinite(path)]) >= -1e-9)  # the tip bends further as the current rises
    assert outcomes[20.0] == pytest.approx(60.0, abs=0.05)
    assert outcomes[45.0] < 20.0


@pytest.mark.parametrize("angle_deg", [0.0, 15.0, -40.0, 75.0])
def test_the_drawn_bend_is_an_arc_of_the_free_length_ending_at_the_tip_angle(angle_deg: float) -> None:
    """The shape drawn for a deflection: its length is the free length plus the magnet, it leaves
    the base along x and ends along θ, and its arc ends where the pseudo-rigid-body link does
    (Howell's end-moment constants: within 1 % of L up to 75°) — the magnet's centre then within that of
    magnet_position()."""
    model = DeflectionModel()
    theta = math.radians(angle_deg)
    points = model.shape(theta, samples=400)
    arc, end = points[:-1], points[-1]
    steps = np.diff(arc, axis=0)
    assert np.linalg.norm(steps, axis=1).sum() == pytest.approx(model.free_length, rel=1e-5)
    first, last = steps[0] / np.linalg.norm(steps[0]), steps[-1] / np.linalg.norm(steps[-1])
    assert first == pytest.approx([1.0, 0.0], abs=1e-2)
    assert math.atan2(last[1], last[0]) == pytest.approx(theta, abs=math.radians(0.3))
    assert np.linalg.norm(end - arc[-1]) == pytest.approx(model.magnet_length)
    Theta, L, gamma = theta / model.c_theta, model.free_length, model.gamma
    link_end = np.array([(1 - gamma) * L + gamma * L * math.cos(Theta), gamma * L * math.sin(Theta)])
    assert np.linalg.norm(arc[-1] - link_end) < 0.01 * L
    centre = arc[-1] + 0.5 * model.magnet_length * np.array([math.cos(theta), math.sin(theta)])
    assert np.linalg.norm(centre - model.magnet_position(theta)) < 0.01 * L
