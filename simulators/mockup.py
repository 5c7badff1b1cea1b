"""The simulated catheter in the arterial mockup of experiment 1: where its magnetic tip truly is.

The mockup is a body of the simulated room (``body``, often carried by the UR5). Its main vessel
(the aorta) starts at ``entry_mm`` in the body's frame and runs along ``direction``; the catheter
bends in the plane whose normal is ``normal`` (its +angle side ``normal × direction``). The CID's
servo (simulators/cid.py) feeds it: once the inserted length passes ``entry_length_mm`` the
tip's far end is ``length − entry_length_mm`` along the vessel. Behind the tip magnet the distal
segment (free length L) bends; its base is L + the magnet's length behind the far end.

The tip's angle is the quasi-static equilibrium of the segment — the pseudo-rigid-body cantilever
of planner.magnetics.DeflectionModel, with the catheter's true stiffness — under the coil's
*true* field, from the coil where the UR10's joints truly hold it and at the drive's true current,
taken at the magnet wherever the bend puts it, in 3D: the torque ``μ × B`` and the gradient force
``∇(μ·B)`` about the segment's pivot, projected on the bending plane (the vessel keeps the
catheter in its plane). The equilibrium is followed from the straight tip as the current rises
from 0 to its present value, the coil held where it is now — as a deflection ramps it — so it
is the branch of solutions a real tip reaches, not any root. Where the tip would lose its
equilibrium on the way (it would snap), the last stable angle is reported, flagged.

The coil's true field is the physical coil model (planner.magnetics.CoilModel) without the
measurement noise of the shipped map, fitted at a higher order (9, 0.01 mT RMS from the model)
than the daemon's (7, from the noisy map): the daemon plans with a model that is close to the
truth, not the truth itself. Outside the map (beyond 200 mm on the axis or 100 mm off it, under
1.5 mT at 6 A) the field is taken as 0. Not modelled: contact with the vessel's wall, friction of
the insertion, gravity on the magnet, the branches' own walls steering the tip.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from planner.magnetics import CoilModel, DeflectionModel, FieldFit, OutsideFieldMap, read_field_map

from .world import SimWorld

TICKS_PER_REV = 4096
RAMP_STEP_A = 0.25  # the quasi-static path's current step
TICK_HZ = 20.0  # the equilibrium followed this often while the mockup is in the room and the coil live


@dataclass(frozen=True)
class MockupGeometry:
    body: str = "MOCKUP"
    entry_mm: tuple[float, float, float] = (-80.0, -200.0, -60.0)  # the aorta's mouth, body frame
    direction: tuple[float, float, float] = (0.0, 1.0, 0.0)  # the aorta, body frame
    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)  # the bending plane's normal, body frame
    entry_length_mm: float = 20.0  # inserted length at which the tip's far end is at the mouth
    gear_radius_mm: float = 10.0

    def as_dict(self) -> dict:
        return {"body": self.body, "entry_mm": list(self.entry_mm), "direction": list(self.direction),
                "normal": list(self.normal), "entry_length_mm": self.entry_length_mm}


def true_field(field_map: str) -> FieldFit:
    """The coil's noise-free field on the map's grid, fitted at order 9 (see the module's docstring)."""
    x, z, _, _ = read_field_map(field_map)
    B = CoilModel().field(np.column_stack([x, np.zeros_like(x), z]))
    return FieldFit.fit(x, z, B[:, 0], B[:, 2], "multipole", 9)


class MockupCatheter:
    """The tip's truth, computed when asked. ``coil_pose()`` the coil face's 4×4 pose in {G} (m),
    ``current()`` the drive's current (A), ``ticks()`` the CID servo's position, ``now()`` the
    simulation's time."""

    def __init__(self, world: SimWorld, geometry: MockupGeometry, model: DeflectionModel, field: FieldFit,
                 coil_pose: Callable[[], np.ndarray | None], current: Callable[[], float],
                 ticks: Callable[[], float], now: Callable[[], float]) -> None:
        self.world = world
        self.g = geometry
        self.model = model
        self.field = field
        self.coil_pose = coil_pose
        self.current = current
        self.ticks = ticks
        self.now = now
        self._last: tuple[float, float] = (0.0, 0.0)  # (current, Θ) of the last equilibrium followed

    async def tick_forever(self) -> None:
        """Follow the equilibrium as the current ramps and the coil moves, a small step at a time
        (a whole ramp from 0 at once is ≈ 10 ms of this process's loop, which also paces the
        tracker), and only while there is a mockup and a current."""
        while True:
            await asyncio.sleep(1.0 / TICK_HZ)
            if self.g.body in self.world.bodies and abs(self.current()) >= 1e-4:
                self.truth()

    def inserted_mm(self) -> float:
        return self.ticks() / TICKS_PER_REV * 2.0 * math.pi * self.g.gear_radius_mm

    def frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
        """(segment base, e1, e2) in {G} (m) and the inserted length (mm); None without the mockup."""
        body = self.world.bodies.get(self.g.body)
        if body is None:
            return None
        p, R = self.world.pose_of(body, self.now())
        e1 = R @ np.asarray(self.g.direction, dtype=float)
        n = R @ np.asarray(self.g.normal, dtype=float)
        length = self.inserted_mm()
        far_end = (length - self.g.entry_length_mm) * 1e-3
        back = self.model.free_length + self.model.magnet_length
        base = p + R @ (np.asarray(self.g.entry_mm) * 1e-3) + (far_end - back) * e1
        return base, e1, np.cross(n, e1), length

    def _moment(self, Theta: float, current: float, base: np.ndarray, e1: np.ndarray, e2: np.ndarray,
                coil: np.ndarray) -> float:
        """Moment (N·m) about the pivot, about the plane's normal, minus the spring's. Scalar
        arithmetic (the field's fit aside): the path's solver calls it a few hundred times."""
        m = self.model
        theta = m.c_theta * Theta
        gl, half = m.gamma * m.free_length, 0.5 * m.magnet_length
        ct, st = math.cos(theta), math.sin(theta)
        px = (1.0 - m.gamma) * m.free_length + gl * math.cos(Theta) + half * ct
        py = gl * math.sin(Theta) + half * st
        (b0, b1, b2), (a0, a1, a2), (c0, c1, c2) = base.tolist(), e1.tolist(), e2.tolist()
        x = [b0 + px * a0 + py * c0, b1 + px * a1 + py * c1, b2 + px * a2 + py * c2]  # the magnet's centre
        mu = [m.magnet_moment * (ct * a0 + st * c0), m.magnet_moment * (ct * a1 + st * c1),
              m.magnet_moment * (ct * a2 + st * c2)]
        R = coil[:3, :3].tolist()
        o = coil[:3, 3].tolist()
        d = [x[0] - o[0], x[1] - o[1], x[2] - o[2]]
        local = np.array([R[0][j] * d[0] + R[1][j] * d[1] + R[2][j] * d[2] for j in range(3)])
        try:
            B1, G1 = self.field.field_and_gradient(local)
        except OutsideFieldMap:
            return -m.spring * Theta
        Bc, Gc = B1.tolist(), G1.tolist()
        mu_c = [R[0][j] * mu[0] + R[1][j] * mu[1] + R[2][j] * mu[2] for j in range(3)]
        f_c = [Gc[0][j] * mu_c[0] + Gc[1][j] * mu_c[1] + Gc[2][j] * mu_c[2] for j in range(3)]  # ∇(μ·B) in {C}
        B = [current * (R[i][0] * Bc[0] + R[i][1] * Bc[1] + R[i][2] * Bc[2]) for i in range(3)]
        F = [current * (R[i][0] * f_c[0] + R[i][1] * f_c[1] + R[i][2] * f_c[2]) for i in range(3)]
        n = [a1 * c2 - a2 * c1, a2 * c0 - a0 * c2, a0 * c1 - a1 * c0]
        lever = [x[0] - b0 - (1.0 - m.gamma) * m.free_length * a0, x[1] - b1 - (1.0 - m.gamma) * m.free_length * a1,
                 x[2] - b2 - (1.0 - m.gamma) * m.free_length * a2]

        def cross_n(u: list[float], v: list[float]) -> float:
            return ((u[1] * v[2] - u[2] * v[1]) * n[0] + (u[2] * v[0] - u[0] * v[2]) * n[1]
                    + (u[0] * v[1] - u[1] * v[0]) * n[2])

        return cross_n(mu, B) + cross_n(lever, F) - m.spring * Theta

    def tip_angle(self, current: float, base: np.ndarray, e1: np.ndarray, e2: np.ndarray, coil: np.ndarray
                  ) -> tuple[float, bool]:
        """The equilibrium angle (rad) reached as the current rises to ``current`` with the coil held
        at ``coil``; and whether it was followed to the end (False: it snapped). Followed from the
        last equilibrium while the current keeps its sign and has not fallen by half since (a
        held deflection: a step or two), else from the straight tip at 0 A."""
        last_current, Theta = self._last
        if last_current * current <= 0 or abs(current) < 0.5 * abs(last_current):
            last_current, Theta = 0.0, 0.0
        step = math.radians(0.5) / self.model.c_theta
        steps = max(1, math.ceil(abs(current - last_current) / RAMP_STEP_A))
        for k in range(1, steps + 1):
            i = last_current + (current - last_current) * k / steps

            def residual(x: float, i: float = i) -> float:
                return self._moment(x, i, base, e1, e2, coil)

            f = residual(Theta)
            if abs(f) > 1e-15:
                direction = math.copysign(step, f)
                a, fa = Theta, f
                for _ in range(240):
                    b = a + direction
                    fb = residual(b)
                    if fa * fb <= 0:
                        Theta = brentq(residual, min(a, b), max(a, b), xtol=1e-10)
                        break
                    a, fa = b, fb
                else:
                    self._last = (0.0, 0.0)
                    return self.model.c_theta * Theta, False
            if residual(Theta + 1e-4) - residual(Theta - 1e-4) > 0:
                self._last = (0.0, 0.0)
                return self.model.c_theta * Theta, False  # unstable: it would not stay there
        self._last = (current, Theta)
        return self.model.c_theta * Theta, True

    def truth(self) -> dict:
        """Where the tip is now ({G}, mm), its direction and angle, the field at it; null fields
        before the tip is in the mockup or without one."""
        out: dict = {"mockup": self.g.as_dict(), "inserted_mm": round(self.inserted_mm(), 3), "in_mockup": False,
                     "tip_mm": None, "tip_direction": None, "angle_deg": None, "followed": None, "field_mt": None,
                     "current_a": None, "coil_mm": None, "base_mm": None}
        frame = self.frame()
        if frame is None:
            return out
        base, e1, e2, length = frame
        current = float(self.current())
        coil = self.coil_pose()
        out["current_a"] = round(current, 4)
        out["base_mm"] = (base * 1e3).round(3).tolist()
        out["in_mockup"] = length >= self.g.entry_length_mm
        if coil is None or abs(current) < 1e-4:
            theta, followed = 0.0, True
            self._last = (0.0, 0.0)
        else:
            theta, followed = self.tip_angle(current, base, e1, e2, coil)
        plane = self.model.magnet_position(theta)
        centre = base + plane[0] * e1 + plane[1] * e2
        out["tip_mm"] = (centre * 1e3).round(3).tolist()
        out["tip_direction"] = (math.cos(theta) * e1 + math.sin(theta) * e2).round(6).tolist()
        out["angle_deg"] = round(math.degrees(theta), 3)
        out["followed"] = followed
        if coil is not None:
            out["coil_mm"] = (coil[:3, 3] * 1e3).round(3).tolist()
            try:
                B1, _ = self.field.field_and_gradient(coil[:3, :3].T @ (centre - coil[:3, 3]))
                out["field_mt"] = round(float(np.linalg.norm(current * B1)) * 1e3, 3)
            except OutsideFieldMap:
                out["field_mt"] = 0.0
        return out
