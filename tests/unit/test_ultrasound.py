"""The B-mode simulator against what speckle physics says (independent truths), and the tip
detection against the tip's true crossing of the image plane, computed apart."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.ultrasound import detect_tip, global_to_pixel, pixel_to_global, tip_template
from simulators.ultrasound import BModeSimulator, Phantom, Tip

PHANTOM = np.eye(4)  # the phantom's frame is {G}: its top surface at z = 60 mm, the tube along x at z = 40 mm


def probe_above(x_m: float = 0.0, y_m: float = 0.0, tilt_rad: float = 0.0) -> np.ndarray:
    """The probe on the phantom's surface, beam down, image plane across the tube (probe x = G y,
    probe y = G x, probe z = −G z), turned by ``tilt_rad`` about the beam."""
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    x_axis = np.array([s, c, 0.0])
    z_axis = np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x_axis, np.cross(z_axis, x_axis), z_axis])
    T[:3, 3] = [x_m, y_m, 0.060]
    return T


@pytest.fixture(scope="module")
def sim() -> BModeSimulator:
    return BModeSimulator()


def template_for(sim: BModeSimulator, tip: Tip) -> tuple[np.ndarray, np.ndarray]:
    im = sim.imaging
    sx, sz = im.pixel_mm
    fwhm = 2.0 * math.sqrt(2.0 * math.log(2.0))
    return tip_template((im.axial_fwhm_mm / fwhm / sz, im.lateral_fwhm_mm / fwhm / sx),
                        (tip.radius_mm / sz, tip.radius_mm / sx))


def plane_crossing(probe: np.ndarray, tip: Tip) -> np.ndarray:
    """Where the tip's axis meets the image plane (the probe's x–z plane), by line–plane intersection."""
    normal, origin = probe[:3, 1], probe[:3, 3]
    d = tip.direction / np.linalg.norm(tip.direction)
    t = float(normal @ (origin - tip.position)) / float(normal @ d)
    return tip.position + t * d


def test_speckle_of_a_uniform_region_is_fully_developed(sim: BModeSimulator) -> None:
    """Rayleigh statistics: mean/std of the envelope = √(π/(4−π)) ≈ 1.91, whatever the seed."""
    for seed in (1, 2, 3):
        s = BModeSimulator(phantom=Phantom(seed=seed))
        env = s.envelope(probe_above(y_m=0.02 * seed - 0.04), PHANTOM)
        region = env[20:100, 20:230]  # gel, 3–16 mm deep, away from the tube
        assert region.mean() / region.std() == pytest.approx(math.sqrt(math.pi / (4 - math.pi)), rel=0.06)


def test_the_lumen_is_anechoic_its_wall_bright_and_above_the_surface_is_nothing(sim: BModeSimulator) -> None:
    env = sim.envelope(probe_above(), PHANTOM)
    _, sz = sim.imaging.pixel_mm
    centre_row = round((60.0 - 40.0) / sz)
    lumen = env[centre_row - 5:centre_row + 6, 123:133]
    gel = env[centre_row - 5:centre_row + 6, 20:60]
    wall_row = round((60.0 - 40.0 - 3.0) / sz)  # the top wall: 2.5 mm lumen + 1 mm wall, its middle
    wall = env[wall_row - 1:wall_row + 2, 125:131]
    assert 20 * np.log10(lumen.mean() / gel.mean()) < -20.0
    assert 20 * np.log10(wall.mean() / gel.mean()) > 6.0
    above = BModeSimulator().envelope(probe_above() @ _lift(0.005), PHANTOM)  # 5 mm of coupling gel first
    assert above[:20].mean() < 0.05 * gel.mean()


def _lift(dz_m: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = -dz_m  # along the probe's z (the beam): back, away from the surface
    return T


def test_the_speckle_belongs_to_the_phantom(sim: BModeSimulator) -> None:
    """The same relative pose gives the same image wherever both are; 2 mm across the slice
    decorrelates it (the slice is 1.2 mm thick)."""
    move = np.eye(4)
    move[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    move[:3, 3] = [0.3, -0.2, 0.1]
    a = sim.envelope(probe_above(), PHANTOM)
    b = BModeSimulator().envelope(move @ probe_above(), move @ PHANTOM)
    assert np.allclose(a, b, atol=1e-4 * a.max())
    c = BModeSimulator().envelope(probe_above(x_m=0.002), PHANTOM)
    region = (slice(20, 100), slice(20, 230))
    assert np.corrcoef(a[region].ravel(), c[region].ravel())[0, 1] < 0.3
    # 10 columns along the array: the same speckle, 10 columns over
    lateral = BModeSimulator().envelope(probe_above(y_m=10 * sim.imaging.pixel_mm[0] * 1e-3), PHANTOM)
    assert np.corrcoef(a[region[0], 45:225].ravel(), lateral[region[0], 35:215].ravel())[0, 1] > 0.9


@pytest.mark.parametrize(("y_mm", "z_mm", "tilt_deg", "dx_mm"),
                         [(0.0, 40.0, 0.0, 0.0), (0.8, 39.4, 0.0, 1.5), (-1.0, 40.6, 10.0, -1.0),
                          (0.4, 40.9, 25.0, 2.0)])
def test_the_tip_is_found_where_its_axis_crosses_the_image_plane(sim: BModeSimulator, y_mm: float, z_mm: float,
                                                                 tilt_deg: float, dx_mm: float) -> None:
    """A tip along the tube, in its lumen, its centre ``dx_mm`` off the plane: found within
    0.5 mm of the crossing; the prediction it is searched around is 3 mm off."""
    direction = np.array([1.0, 0.05, -0.03])
    tip = Tip(np.array([dx_mm, y_mm, z_mm]) * 1e-3, direction / np.linalg.norm(direction))
    probe = probe_above(tilt_rad=math.radians(tilt_deg))
    image = sim.image(probe, PHANTOM, tip)
    truth = plane_crossing(probe, tip)
    u, v, _ = global_to_pixel(sim.image_to_probe, probe, truth + np.array([0.0, 0.002, 0.002]))
    found = detect_tip(image, template_for(sim, tip), (u, v))
    assert found.found, found
    error = pixel_to_global(sim.image_to_probe, probe, found.u, found.v) - truth
    assert np.linalg.norm(error) < 0.5e-3, error * 1e3


def test_no_tip_in_the_slice_is_not_found(sim: BModeSimulator) -> None:
    probe = probe_above()
    tip = Tip(np.array([0.008, 0.0, 0.040]), np.array([1.0, 0.0, 0.0]))  # 8 mm in front of the plane
    for image in (sim.image(probe, PHANTOM, tip), sim.image(probe, PHANTOM, None)):
        found = detect_tip(image, template_for(sim, tip), (127.5, 127.5))
        assert not found.found and math.isnan(found.u), found


def test_detection_is_sub_pixel(sim: BModeSimulator) -> None:
    probe = probe_above()
    sx, _ = sim.imaging.pixel_mm
    found = []
    for shift_px in (0.0, 0.5):
        tip = Tip(np.array([0.0, shift_px * sx * 1e-3, 0.040]), np.array([1.0, 0.0, 0.0]))
        image = sim.image(probe, PHANTOM, tip)
        found.append(detect_tip(image, template_for(sim, tip), (127.5, 127.5)))
    assert all(f.found for f in found)
    assert found[1].u - found[0].u == pytest.approx(0.5, abs=0.2)


def test_the_tip_casts_a_shadow(sim: BModeSimulator) -> None:
    probe = probe_above()
    tip = Tip(np.array([0.0, 0.0, 0.040]), np.array([1.0, 0.0, 0.0]))
    env = sim.envelope(probe, PHANTOM, tip)
    without = BModeSimulator().envelope(probe, PHANTOM)
    _, sz = sim.imaging.pixel_mm
    below = slice(round(25.0 / sz), round(40.0 / sz))  # 5–20 mm under the tube's centre
    assert 20 * np.log10(env[below, 124:132].mean() / without[below, 124:132].mean()) < -6.0
    assert env[below, 40:80].mean() == pytest.approx(without[below, 40:80].mean(), rel=1e-6)


def test_pixels_and_points_round_trip(sim: BModeSimulator) -> None:
    probe = probe_above(0.01, -0.02, 0.3)
    for u, v in ((0.0, 0.0), (100.25, 17.5), (255.0, 319.0)):
        point = pixel_to_global(sim.image_to_probe, probe, u, v)
        back = global_to_pixel(sim.image_to_probe, probe, point)
        assert back == pytest.approx((u, v, 0.0), abs=1e-9)
    # pixel (0, 0) is at the array's first element, on the probe's face
    first = pixel_to_global(sim.image_to_probe, probe, 0.0, 0.0)
    in_probe = probe[:3, :3].T @ (first - probe[:3, 3]) * 1e3
    sx, sz = sim.imaging.pixel_mm
    assert in_probe == pytest.approx([-19.0 + 0.5 * sx, 0.0, 0.5 * sz], abs=1e-9)
