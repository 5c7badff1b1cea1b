"""Catheter steering: coil pose, coil current and insertion, coordinated (docs/algorithms.md: magnetic actuation; the
insertion device; API: /api/v1/catheter).

``deflect`` plans (pure: planner.magnetics) the current and the coil pose that bend the tip to the
asked angle — the coil on the line through the predicted tip along the field direction, at the
stand-off, its axis through the tip, rolled about that axis to keep the UR10 clear of its joint
limits — and refuses (422, naming the binding limit) what it cannot do within the current limit,
the stand-offs and the field map. Then, in a task: the current ramps to 0 (never move a live
coil), the UR10 goes to the coil pose through the obstacle-aware planner, and the current ramps to
the planned value through the amplifier driver. ``insert`` drives the CID by a length at a bounded
speed and reports commanded vs actual length and the insertion error. Anything that stops the arm,
an estop, an amplifier or CID fault ends a deflection with the current ramped to 0, reported.

Planning is tens of milliseconds of Python (the current search, then an IK per coil roll): it runs
in the daemon's planning worker process (armm_server/worker.py), so the event loop — the arms'
control tasks — is not held meanwhile; the checks, the frame and the plan's assembly stay here. A
worker that crashes or times out refuses the deflection with 503 (nothing moved).

The UR10 is the catheter's while a deflection moves it or keeps the coil live: it holds the arm
(one owner per arm, armm_server/arm.py). An automatic registration holds it the same way, and the
arm refuses the catheter then (409 naming the holder), so the service need not ask the registration.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from planner.magnetics import CurrentPlan, DeflectionModel, OutsideFieldMap, coil_pose, plan_current
from planner.se3 import matrix_to_rotvec

from ..arm import ArmState
from ..arms.handle import ArmHandle, ArmLeft
from ..config import CatheterConfig, CIDConfig, CoilConfig
from ..tasks import JobStarter, cancel_and_wait
from ..worker import WorkerError, field_map_spec, kinematics_spec

if TYPE_CHECKING:
    from drivers.base import CoilAmplifierDriver, InsertionDeviceDriver
    from drivers.latest import Latest

    from ..events import EventLog
    from ..tracking import WorldModel
    from ..worker import Worker

log = logging.getLogger("armm.catheter")
COMPONENT = "catheter"
OWNER = "catheter"  # the holder's name on the UR10 while a deflection moves it or keeps the coil live
ROLLS_DEG = (0.0, 30.0, -30.0, 60.0, -60.0, 90.0, -90.0, 120.0, -120.0, 150.0, -150.0, 180.0)
ROLLS_RAD = tuple(math.radians(r) for r in ROLLS_DEG)


@dataclass(frozen=True)
class _Ask:
    """A deflection as asked, checked, in SI and in the frame of the moment."""

    angle_deg: float
    standoff_mm: float
    angle: float  # rad
    standoff: float  # m
    anchor: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    B1: np.ndarray  # T/A on the coil axis at the stand-off
    G1: np.ndarray
    betas: list[float]
    limit: float  # A


@dataclass(frozen=True)
class CatheterRoute:
    """Where the bending segment is: its base (on a tracked body, or fixed in {G}), the catheter's
    direction there and the normal of the plane it bends in; with ``follows_insertion`` the base
    advances along that direction by the inserted length (``anchor`` is then the base at 0 mm)."""

    anchor_body: str | None
    anchor: np.ndarray  # m, in the body's frame (or {G})
    base_direction: np.ndarray  # unit
    bending_normal: np.ndarray  # unit, ⊥ base_direction
    follows_insertion: bool = False

    @classmethod
    def from_config(cls, cfg: CatheterConfig) -> CatheterRoute:
        e1, n = np.asarray(cfg.base_direction, dtype=float), np.asarray(cfg.bending_normal, dtype=float)
        return cls(cfg.anchor_body, np.asarray(cfg.anchor_position_mm) * 1e-3, e1 / np.linalg.norm(e1),
                   n / np.linalg.norm(n), cfg.anchor_follows_insertion)

    def as_dict(self) -> dict:
        return {"anchor_body": self.anchor_body, "anchor_position_mm": (self.anchor * 1e3).round(3).tolist(),
                "base_direction": self.base_direction.round(6).tolist(),
                "bending_normal": self.bending_normal.round(6).tolist(), "follows_insertion": self.follows_insertion}


class CatheterRefused(Exception):
    def __init__(self, status: int, field: str, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.field = field


@dataclass(frozen=True)
class DeflectionPlan:
    angle: float  # rad, the tip angle asked for
    current: float  # A, signed
    standoff: float  # m
    field_direction: float  # rad in the bending plane, from the base direction
    tip: np.ndarray  # predicted magnet centre, {G}
    tip_direction: np.ndarray  # predicted tip tangent, {G}
    coil: np.ndarray  # 4×4 coil TCP pose in {G}
    field: float  # T at the tip
    force: np.ndarray  # N on the magnet, {G}
    roll: float = 0.0
    e1: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))  # the bending plane, {G}
    e2: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0, 0.0]))
    ramp: np.ndarray = field(default_factory=lambda: np.zeros(1))  # A: the current ramp, 0 → current
    path: np.ndarray = field(default_factory=lambda: np.zeros(1))  # rad: the tip angle along it, coil held
    coil_plane: np.ndarray = field(default_factory=lambda: np.zeros(2))  # m: the coil face in the plane
    anchor: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the segment's base, {G}
    shape: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # m, in the plane: the bend planned

    def in_room(self, plane_points: np.ndarray) -> np.ndarray:
        """Points of the bending plane (m, base at the origin) in {G}, in mm: for drawing."""
        points = self.anchor + plane_points[:, :1] * self.e1 + plane_points[:, 1:2] * self.e2
        return (points * 1e3).round(2)

    def angle_at(self, current: float) -> float:
        """The tip angle (rad) the held coil gives at a measured current (along the ramp's path)."""
        if current * self.current < 0:
            return 0.0  # the wrong sign: the plan does not know that side; report the tip as straight
        return float(np.interp(abs(current), np.abs(self.ramp), self.path))

    def as_dict(self) -> dict:
        return {"angle_deg": round(math.degrees(self.angle), 4), "current_a": round(self.current, 4),
                "standoff_mm": round(self.standoff * 1e3, 3),
                "field_direction_deg": round(math.degrees(self.field_direction), 3),
                "field_mt": round(self.field * 1e3, 3), "force_mn": (self.force * 1e3).round(3).tolist(),
                "tip_mm": (self.tip * 1e3).round(3).tolist(), "tip_direction": self.tip_direction.round(6).tolist(),
                "base_direction": self.e1.round(6).tolist(), "base_mm": (self.anchor * 1e3).round(3).tolist(),
                "shape_mm": self.in_room(self.shape).tolist(),
                "field_direction": (math.cos(self.field_direction) * self.e1
                                    + math.sin(self.field_direction) * self.e2).round(6).tolist(),
                "coil": {"position_mm": (self.coil[:3, 3] * 1e3).round(3).tolist(),
                         "axis": self.coil[:3, 2].round(6).tolist(), "roll_deg": round(math.degrees(self.roll), 1),
                         "rotvec_rad": matrix_to_rotvec(self.coil[:3, :3]).round(6).tolist()}}


def tip_frame(anchor: np.ndarray, e1: np.ndarray, e2: np.ndarray, theta: float, plane_point: np.ndarray
              ) -> np.ndarray:
    """A pose (4×4, m) at a point of the bending plane, its z along the tip at angle θ, its y the
    plane's normal."""
    z = math.cos(theta) * e1 + math.sin(theta) * e2
    y = np.cross(e1, e2)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = np.cross(y, z), y, z
    T[:3, 3] = anchor + plane_point[0] * e1 + plane_point[1] * e2
    return T


class CatheterService:
    """The coil and the CID, coordinated. Given what it uses: the arms (it steers the one that
    carries the coil), the amplifier and CID drivers, the tracked world (for a tracked catheter
    base), the event log, the System's job starter and estop query, and the planning worker."""

    def __init__(self, config: CatheterConfig, coil: CoilConfig, cid_config: CIDConfig, *,
                 arms: Mapping[str, ArmHandle], amplifier: CoilAmplifierDriver, cid: InsertionDeviceDriver,
                 world: Latest[WorldModel], events: EventLog, start_job: JobStarter,
                 estop_latched: Callable[[], bool], worker: Worker) -> None:
        self.config = config
        self.coil_config = coil
        self.cid_config = cid_config
        self.arms = arms
        self.amplifier = amplifier
        self.cid = cid
        self.world = world
        self.events = events
        self.start_job = start_job
        self.estop_latched = estop_latched
        self.worker = worker
        fm = config.field_map
        self.field_spec = field_map_spec(fm)  # the same fit, built once in the planning worker's process
        self.fit = self.field_spec.build()
        self.model = DeflectionModel(config.bending_stiffness_nm2, config.free_length_mm * 1e-3,
                                     config.magnet_moment_am2, config.magnet_length_mm * 1e-3)
        self.route = CatheterRoute.from_config(config)
        self.state = "idle"  # idle | positioning | energising | holding | fault
        self.reason: str | None = None
        self.plan: DeflectionPlan | None = None
        self._task: asyncio.Task | None = None
        self.insertion_start_m: float | None = None
        self.insertion_error_pct: float | None = None
        self._insertion_started = self._insertion_until = 0.0
        log.info("field map %s fitted (%s, order %d): RMSE %.3f mT, mean relative error %.2f %%", fm.file,
                 fm.representation, fm.order, self.fit.stats["rmse_mT"], self.fit.stats["mean_relative_error_pct"])
        worker.preload(self.field_spec)  # built when the worker starts, not at the first deflection
        with contextlib.suppress(CatheterRefused):
            worker.preload(kinematics_spec(self._arm().config))

    # ---- geometry ------------------------------------------------------------------------------

    def bodies_used(self) -> list[tuple[str, str]]:
        """The tracked body the segment's base rides on, if any (TrackingTask.add_users)."""
        return [] if self.route.anchor_body is None else [(self.route.anchor_body, "catheter base")]

    def frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The segment's base point and its bending plane (e1 along the catheter, e2 the +angle side), {G}."""
        route = self.route
        e1, n = route.base_direction, route.bending_normal
        anchor = route.anchor
        if route.follows_insertion:
            anchor = anchor + self.cid.status().length_m * e1
        if route.anchor_body is not None:
            world = self.world.value
            body = None if world is None else world.bodies.get(route.anchor_body)
            if body is None or not body.valid:
                raise CatheterRefused(409, "anchor_body",
                                      f"the catheter's body {route.anchor_body!r} is not tracked now")
            anchor = body.rotation @ anchor + body.position
            e1, n = body.rotation @ e1, body.rotation @ n
        return anchor, e1, np.cross(n, e1)

    def set_route(self, anchor_body: str | None, anchor_mm: np.ndarray, base_direction: np.ndarray,
                  bending_normal: np.ndarray, follows_insertion: bool) -> CatheterRoute:
        """Say where the catheter runs now (the vessel it is in): refused while a deflection holds
        the coil (its plan was made in the old frame) and for a frame that is no frame."""
        if self.live:
            raise CatheterRefused(409, "state", "a deflection holds the coil: release it first")
        e1, n = np.asarray(base_direction, dtype=float), np.asarray(bending_normal, dtype=float)
        for name, v in (("base_direction", e1), ("bending_normal", n)):
            if np.linalg.norm(v) < 1e-9:
                raise CatheterRefused(422, name, f"{name} must be a non-zero vector")
        e1, n = e1 / np.linalg.norm(e1), n / np.linalg.norm(n)
        if abs(float(e1 @ n)) > 1e-3:
            raise CatheterRefused(422, "bending_normal", f"bending_normal must be perpendicular to base_direction "
                                                          f"(cosine {float(e1 @ n):.4f}, limit 0.001)")
        if anchor_body is not None:
            world = self.world.value
            if world is None or anchor_body not in world.bodies:
                raise CatheterRefused(404, "anchor_body", f"no tracked body {anchor_body!r}")
        self.route = CatheterRoute(anchor_body, np.asarray(anchor_mm, dtype=float) * 1e-3, e1, n, follows_insertion)
        self.events.emit(COMPONENT, "catheter", f"catheter route set: base on {anchor_body or '{G}'}"
                                                f"{', following the insertion' if follows_insertion else ''}",
                         **self.route.as_dict())
        return self.route

    def route_dict(self) -> dict:
        """The route, and the length from the segment's base to the tip's far end (straight)."""
        return {**self.route.as_dict(),
                "segment_length_mm": round((self.model.free_length + self.model.magnet_length) * 1e3, 3)}

    async def release(self, reason: str = "released") -> bool:
        """End the deflection in force: the current ramps to 0 and the UR10 is free again. False
        when there was none."""
        task = self._task
        was_live = task is not None and not task.done()
        self.cancel(reason)
        await cancel_and_wait([task])
        self.amplifier.ramp_to_zero()
        if self.plan is not None and self.state != "fault":
            self.state, self.reason = "idle", reason
        return was_live

    def _on_axis(self, standoff: float) -> tuple[np.ndarray, np.ndarray]:
        return self.fit.field_and_gradient(np.array([0.0, 0.0, standoff]))

    # ---- planning (pure) -----------------------------------------------------------------------

    def plan_deflection(self, angle_deg: float, direction: np.ndarray | None = None,
                        standoff_mm: float | None = None) -> DeflectionPlan:
        """The plan, computed here (≈ 40 ms holding the GIL): for tests and tools, not the event loop."""
        ask = self._request(angle_deg, direction, standoff_mm)
        best, within_limit = plan_current(self.model, self.fit, ask.angle, ask.betas, ask.standoff, ask.limit)
        return self._plan_from(ask, best, within_limit)

    async def plan_deflection_off_loop(self, angle_deg: float, direction: np.ndarray | None = None,
                                       standoff_mm: float | None = None) -> DeflectionPlan:
        """The same plan, its search (plan_current) in the planning worker's process; the checks and
        the frame (the tracked anchor) here, on the loop."""
        ask = self._request(angle_deg, direction, standoff_mm)
        try:
            best, within_limit = await self.worker.plan_deflection(self.field_spec, self.model, ask.angle, ask.betas,
                                                                   ask.standoff, ask.limit)
        except WorkerError as exc:
            raise CatheterRefused(503, "state", f"the deflection could not be planned now: {exc}") from None
        return self._plan_from(ask, best, within_limit)

    def _request(self, angle_deg: float, direction: np.ndarray | None, standoff_mm: float | None) -> _Ask:
        """What a plan is asked (checked against the limits, in SI, in the current frame)."""
        cfg = self.config
        if abs(angle_deg) > cfg.max_angle_deg:
            raise CatheterRefused(422, "angle_deg", f"{angle_deg:g}° exceeds the largest tip angle "
                                                    f"{cfg.max_angle_deg:g}°")
        standoff_mm = cfg.standoff_mm if standoff_mm is None else standoff_mm
        low = max(cfg.min_standoff_mm, self.fit.z_min * 1e3)
        high = min(cfg.max_standoff_mm, self.fit.z_max * 1e3)
        if not low <= standoff_mm <= high:
            raise CatheterRefused(422, "standoff_mm", f"{standoff_mm:g} mm is outside [{low:g}, {high:g}] mm (the "
                                                      f"stand-off limits and the field map)")
        anchor, e1, e2 = self.frame()
        angle = math.radians(angle_deg)
        standoff = standoff_mm * 1e-3
        try:
            B1, G1 = self._on_axis(standoff)
        except OutsideFieldMap as exc:
            raise CatheterRefused(422, "standoff_mm", str(exc)) from None
        if direction is not None:
            d = np.asarray(direction, dtype=float)
            in_plane = np.array([d @ e1, d @ e2])
            if np.linalg.norm(in_plane) < 1e-6 * max(np.linalg.norm(d), 1e-12):
                raise CatheterRefused(422, "direction", "the direction is perpendicular to the bending plane")
            betas = [math.atan2(in_plane[1], in_plane[0])]
        else:
            sign = 1.0 if angle >= 0 else -1.0
            betas = [angle + sign * math.radians(lead) for lead in cfg.field_leads_deg]
        return _Ask(angle_deg, standoff_mm, angle, standoff, anchor, e1, e2, B1, G1, betas,
                    self.coil_config.current_limit_a)

    def _plan_from(self, ask: _Ask, best: CurrentPlan | None, within_limit: list[float]) -> DeflectionPlan:
        """The plan from the current search's answer, or the refusal that names what binds."""
        angle_deg, standoff_mm, limit = ask.angle_deg, ask.standoff_mm, ask.limit
        if best is None:
            if within_limit:
                where = [f"{math.degrees(a):.1f}°" for a in within_limit if np.isfinite(a)]
                raise CatheterRefused(
                    422, "angle_deg", f"no field direction bends the tip stably to {angle_deg:g}° at a stand-off of "
                                      f"{standoff_mm:g} mm within the current limit {limit:g} A (with the coil held, "
                                      f"the tip would settle at {', '.join(where) or 'no equilibrium'}); move the "
                                      f"coil closer (standoff_mm) or give another field direction")
            raise CatheterRefused(
                422, "angle_deg", f"bending the tip to {angle_deg:g}° at a stand-off of {standoff_mm:g} mm needs more "
                                  f"than the current limit {limit:g} A; move the coil closer (standoff_mm) or give "
                                  f"another field direction")
        current, beta, ramp, path = best.current, best.field_direction, best.ramp, best.path
        theta, standoff, e1, e2 = ask.angle, ask.standoff, ask.e1, ask.e2
        tip_plane = self.model.magnet_position(theta)
        tip = ask.anchor + tip_plane[0] * e1 + tip_plane[1] * e2
        tip_direction = math.cos(theta) * e1 + math.sin(theta) * e2
        field_dir = math.cos(beta) * e1 + math.sin(beta) * e2
        coil = coil_pose(tip, field_dir, standoff, reference_x=np.cross(e1, e2))
        force_plane = self.model.force(theta, current, beta, ask.B1, ask.G1)
        force = force_plane[0] * e1 + force_plane[1] * e2
        return DeflectionPlan(theta, current, standoff, beta, tip, tip_direction, coil,
                              abs(current * ask.B1[2]), force, e1=e1, e2=e2, ramp=ramp, path=path,
                              coil_plane=best.coil, anchor=ask.anchor, shape=self.model.shape(theta))

    # ---- doing it ------------------------------------------------------------------------------

    async def preview(self, angle_deg: float, direction: np.ndarray | None, standoff_mm: float | None
                      ) -> DeflectionPlan:
        """The plan :meth:`deflect` would carry out now (the same search, the same roll), and nothing
        else: the console shows it before it is confirmed. Refused as the deflection would be."""
        plan = await self.plan_deflection_off_loop(angle_deg, direction, standoff_mm)
        return await self._choose_roll(self._arm(), plan)

    async def deflect(self, angle_deg: float, direction: np.ndarray | None, standoff_mm: float | None
                      ) -> DeflectionPlan:
        if self.estop_latched():
            raise CatheterRefused(409, "state", "estop is latched: reset it first")
        fault = self.amplifier.status().fault
        if fault:
            raise CatheterRefused(409, "state", f"the coil amplifier is faulted: {fault}")
        arm = self._arm()
        holder = arm.owner
        if holder not in (None, OWNER):  # refused before planning; the arm itself refuses a holder's rival below
            raise CatheterRefused(409, "state", f"{arm.name} is held by {holder}: wait until it is done, or cancel it")
        # the fixed-coil checks take tens of ms, the roll search as long: off the event loop (in the
        # planning worker), so the control loops keep going
        plan = await self.plan_deflection_off_loop(angle_deg, direction, standoff_mm)
        plan = await self._choose_roll(arm, plan)
        try:
            await arm.check_target_allowed(OWNER)
        except Exception as refused:
            raise CatheterRefused(409, "state", str(refused)) from None
        previous = self._task
        self.cancel("a new deflection replaces it")
        await cancel_and_wait([previous])  # its hold of the arm ends before this one's begins
        self.plan = plan
        self.state, self.reason = "positioning", None
        self._task = self.start_job("catheter:deflect", None, lambda: self._carry_out(arm, plan))
        self.events.emit(COMPONENT, "catheter", f"deflect to {angle_deg:g}°: {plan.current:+.3f} A at "
                                                f"{plan.standoff * 1e3:.0f} mm", **plan.as_dict())
        return plan

    @property
    def arm_name(self) -> str | None:
        try:
            return self._arm().name
        except CatheterRefused:
            return None

    def _arm(self) -> ArmHandle:
        arm = self.arms.get("ur10") or next(
            (a for a in self.arms.values() if a.config.tool.kind == "coil"), None)
        if arm is None:
            raise CatheterRefused(409, "state", "no arm carries the coil")
        return arm

    async def _choose_roll(self, arm, plan: DeflectionPlan) -> DeflectionPlan:
        """The roll about the coil axis (worker.choose_roll: of those that keep the joints safely off
        their limits, the one the coil turns least to reach): the whole search in one call of the
        planning worker."""
        q_current = arm.sample.q if arm.sample is not None else arm.kin.q
        try:
            found = await self.worker.roll_search(kinematics_spec(arm.config), q_current, plan.coil, ROLLS_RAD)
        except WorkerError as exc:
            raise CatheterRefused(503, "state", f"the coil pose could not be checked now: {exc}") from None
        best = None if found is None else found[:2]
        if best is None:
            p = plan.coil[:3, 3] * 1e3
            raise CatheterRefused(422, "angle_deg", f"the coil pose at ({p[0]:.0f}, {p[1]:.0f}, {p[2]:.0f}) mm is not "
                                                    f"reachable by {arm.name} at any roll about its axis")
        roll, R = best
        coil = plan.coil.copy()
        coil[:3, :3] = R
        return replace(plan, coil=coil, roll=roll)

    async def _carry_out(self, arm, plan: DeflectionPlan) -> None:
        amplifier = self.amplifier
        try:
            await arm.acquire(OWNER, f"holds the coil for a deflection to {math.degrees(plan.angle):.1f}°")
            amplifier.set_current(0.0)  # never move a live coil over the patient
            await self._until(lambda: abs(amplifier.status().current_a) < 0.05, 10.0, "the current did not fall to 0")
            target = await arm.set_target(plan.coil[:3, 3], plan.coil[:3, :3], self.config.coil_speed_mm_s * 1e-3,
                                          OWNER)
            try:
                await arm.wait_reached(target, self.config.reach_timeout_s, self._check_devices)
            except ArmLeft as left:
                raise RuntimeError(f"{left} on its way to the coil pose") from None
            except TimeoutError:
                raise RuntimeError(f"{arm.name} did not reach the coil pose in {self.config.reach_timeout_s:g} s"
                                   ) from None
            self.state = "energising"
            amplifier.set_current(plan.current)
            # Settled: within 20 mA for 3 readings in a row (40 ms; the ramp crosses 20 mA in ≈ 2 ms,
            # so it is over, and the reading is the drive's final one). The drive's resolution is 1 ‰
            # of its rating (15 mA, ≈ 0.75° of tip angle at 2 A): the setpoint is rounded to it, so a
            # settled current is within 7.5 mA of the plan (≈ 0.4°); a reading during the ramp's
            # last 20 mA was ≈ 1° short.
            settled = [0]

            def steady() -> bool:
                near = abs(amplifier.status().current_a - plan.current) < 0.02
                settled[0] = settled[0] + 1 if near else 0
                return settled[0] >= 3

            await self._until(steady, abs(plan.current) / 0.5 + 10.0, "the current did not reach its target",
                              lambda: self._check_live(arm, target))
            self.state = "holding"
            self.events.emit(COMPONENT, "catheter", f"holding {plan.current:+.3f} A: tip predicted at "
                                                    f"{self.predicted_angle_deg():.2f}°")
            while True:
                await asyncio.sleep(0.01)
                self._check_live(arm, target)
        except asyncio.CancelledError:
            amplifier.ramp_to_zero()
            with contextlib.suppress(Exception):
                await arm.release(OWNER)
            raise
        except Exception as exc:  # whatever stopped it: current to 0, say why
            amplifier.ramp_to_zero()
            self.state, self.reason = "fault", str(exc)
            self.events.emit(COMPONENT, "catheter", f"deflection failed: {exc}; coil current to 0 A",
                             logging.WARNING)
        with contextlib.suppress(Exception):
            await arm.release(OWNER)

    def _check_devices(self) -> None:
        amp = self.amplifier.status()
        if amp.fault:
            raise RuntimeError(f"coil amplifier fault: {amp.fault}")
        if self.estop_latched():
            raise RuntimeError("estop")

    def _check_live(self, arm, target) -> None:
        """While the coil is live, the field at the tip is only what was planned if the coil stays
        where it was put: the moment the UR10 leaves its pose (standby, the hand, a fault, an estop,
        another target) or the amplifier or the CID faults, this raises and the current ramps to 0."""
        amp, cid = self.amplifier.status(), self.cid.status()
        if arm.state != ArmState.REACHED or arm.target_seq != target:
            raise RuntimeError(f"{arm.name} left the coil pose ({arm.state}: {arm.reason})")
        if amp.fault:
            raise RuntimeError(f"coil amplifier fault: {amp.fault}")
        if cid.fault:
            self.cid.stop()
            raise RuntimeError(f"CID fault: {cid.fault}")

    @property
    def live(self) -> bool:
        """The coil is (about to be) energised over the patient: the UR10 is the catheter's."""
        return self.state in ("positioning", "energising", "holding") and self._task is not None \
            and not self._task.done()

    async def _until(self, condition, timeout_s: float, message: str, check=None) -> None:
        deadline = asyncio.get_running_loop().time() + timeout_s
        while not condition():
            if check is not None:
                check()
            fault = self.amplifier.status().fault
            if fault:
                raise RuntimeError(f"coil amplifier fault: {fault}")
            if self.estop_latched():
                raise RuntimeError("estop")
            if asyncio.get_running_loop().time() > deadline:
                raise RuntimeError(message)
            await asyncio.sleep(0.02)

    def cancel(self, reason: str) -> None:
        if self._task is not None and not self._task.done():
            self._task.cancel()
            self.events.emit(COMPONENT, "catheter", f"deflection cancelled: {reason}")
        self._task = None

    def stop(self, reason: str) -> None:
        """Estop or shutdown: current to 0, CID still."""
        self.cancel(reason)
        self.amplifier.ramp_to_zero()
        with contextlib.suppress(Exception):
            self.cid.stop()
        if self.plan is not None:
            self.state, self.reason = "idle", reason

    async def close(self) -> None:
        await cancel_and_wait([self._task])

    # ---- insertion -----------------------------------------------------------------------------

    def insert(self, length_mm: float, speed_mm_s: float) -> dict:
        if self.estop_latched():
            raise CatheterRefused(409, "state", "estop is latched: reset it first")
        limit = self.cid_config.max_speed_mm_s
        floor = self.cid.min_speed_m_s * 1e3
        if not floor <= speed_mm_s <= limit:
            raise CatheterRefused(422, "speed_mm_s", f"{speed_mm_s:g} mm/s is outside [{floor:.4g}, {limit:g}] mm/s "
                                                     "(the CID's slowest and fastest)")
        status = self.cid.status()
        if status.fault:
            raise CatheterRefused(409, "state", f"the CID is faulted: {status.fault}")
        base = status.target_length_m
        if not status.moving and abs(status.length_m - status.target_length_m) > 0.5e-3:
            base = status.length_m  # it stopped short (slip, a stall): go on from where it is
        target = base * 1e3 + length_mm
        if not 0.0 <= target <= self.cid_config.max_length_mm:
            raise CatheterRefused(422, "length_mm", f"the insertion would end at {target:g} mm, outside [0, "
                                                    f"{self.cid_config.max_length_mm:g}] mm")
        self.insertion_start_m = status.length_m
        self.insertion_error_pct = None
        self._insertion_until = time.monotonic() + abs(length_mm) / speed_mm_s + 3.0  # give up waiting then
        self._insertion_started = time.monotonic()
        self.cid.move_to(target * 1e-3, speed_mm_s * 1e-3)
        self.events.emit(COMPONENT, "catheter", f"insert {length_mm:+g} mm at {speed_mm_s:g} mm/s → "
                                                f"{target:g} mm", length_mm=length_mm)
        return {"commanded_length_mm": round(target, 3), "speed_mm_s": speed_mm_s,
                "insertion_length_mm": round(status.length_m * 1e3, 3)}

    # ---- status --------------------------------------------------------------------------------

    def predicted_angle_deg(self) -> float | None:
        """The tip angle the measured coil current gives, with the coil where the plan put it."""
        if self.plan is None:
            return None
        return math.degrees(self.plan.angle_at(self.amplifier.status().current_a))

    def status(self) -> dict:
        amp = self.amplifier.status()
        cid = self.cid.status()
        plan = self.plan
        field = force = None
        if plan is not None:
            B, F = self._at_tip(plan, amp.current_a)
            field = round(float(np.linalg.norm(B)) * 1e3, 3)
            force = ((F[0] * plan.e1 + F[1] * plan.e2) * 1e3).round(3).tolist()
        if self.insertion_start_m is not None and self.insertion_error_pct is None and not cid.moving:
            # done once it stands still at its target, or stands still after it should have arrived
            arrived = abs(cid.length_m - cid.target_length_m) < 0.5e-3
            now = time.monotonic()
            if (arrived and now - self._insertion_started > 0.2) or now > self._insertion_until:
                moved = cid.target_length_m - self.insertion_start_m
                if moved:
                    self.insertion_error_pct = abs(cid.length_m - cid.target_length_m) / abs(moved) * 100.0
        error = self.insertion_error_pct
        state = "fault" if (amp.fault or cid.fault) else self.state
        return {"coil_current_a": round(amp.current_a, 4), "target_current_a": round(amp.target_current_a, 4),
                "field_mt": field,
                "predicted_angle_deg": None if plan is None else round(self.predicted_angle_deg(), 3),
                "predicted_shape_mm": None if plan is None else self._predicted_shape(plan, amp.current_a),
                "force_mn": force,
                "insertion_length_mm": round(cid.length_m * 1e3, 3),
                "commanded_length_mm": round(cid.target_length_m * 1e3, 3),
                "insertion_error_pct": None if error is None else round(error, 3),
                "cid_moving": cid.moving,
                "state": state, "reason": self.reason, "fault": amp.fault or cid.fault,
                "route": self.route_dict(),
                "plan": None if plan is None else plan.as_dict()}

    def tip_pose(self) -> np.ndarray | None:
        """The predicted tip (the magnet's centre) at the measured current with the coil held
        where the plan put it: 4×4 in {G}, m, z along the tip; None without a plan."""
        plan = self.plan
        if plan is None:
            return None
        theta = plan.angle_at(self.amplifier.status().current_a)
        return tip_frame(plan.anchor, plan.e1, plan.e2, theta, self.model.magnet_position(theta))

    def _predicted_shape(self, plan: DeflectionPlan, current: float) -> list:
        """The segment's centreline (mm, {G}) the measured current gives with the coil held where
        the plan put it: the console draws the bend as it happens."""
        return plan.in_room(self.model.shape(plan.angle_at(current), samples=12)).tolist()

    def _at_tip(self, plan: DeflectionPlan, current: float) -> tuple[np.ndarray, np.ndarray]:
        """Field (T, in the coil's frame) and force (N, in the bending plane) at the magnet, where
        the held coil's current puts it."""
        theta = plan.angle_at(current)
        m = self.model.magnet_position(theta)
        beta = plan.field_direction
        z = -np.array([math.cos(beta), math.sin(beta)])
        x = np.array([-z[1], z[0]])
        r = m - plan.coil_plane
        try:
            B1, G1 = self.fit.field_and_gradient(np.array([r @ x, 0.0, r @ z]))
        except OutsideFieldMap:
            return np.full(3, np.nan), np.full(2, np.nan)
        return current * B1, self.model.force(theta, current, beta, B1, G1)
