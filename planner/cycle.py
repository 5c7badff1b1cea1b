"""One control cycle of one arm as one pure step: ``step(CycleInput) → CycleOutput``.

Everything an arm's cycle computes from numbers lives here: its kinematics at the measured
joints, where its collision parts are, the nearest pair of every (part, obstacle) that matters,
the potential field with its repulsion and detour weights, the damped least squares or the
collision QP with its damper rows, the joint box of this cycle, the retreat from the hand, the
hand's distance and how near a lost obstacle is. What it does not do is what needs a clock, a
device or a memory of the past beyond its input: the state machine, events, drivers and the
statistics stay around it (armm_server/arm.py). Two implementations answer the same call:

- :class:`PythonCycle` — the reference, built from the planner's modules (every one of them
  tested against an independent truth: finite differences, brute force, the KKT conditions).
- ``planner._cycle`` — the same step compiled (C++17 against the libraries the ``pin`` and
  ``coal`` wheels ship, DAQP compiled from its C sources): what the daemon runs by default
  (``planner.backend: compiled``). tests/unit/test_cycle_backends.py drives both with the same
  random inputs and holds them to 1e-9 rad/s.

The input is values only: the robot's joints and their stamp, the cycle's times by the robot's
clock (see :mod:`planner.limits`), the target, the previous command, the latency the damper rows
judge moving obstacles by, the obstacles as rows of numbers (:data:`ROW`), the side the TCP turns
around each obstacle it is passing (the one memory a cycle hands to the next), and the phase the
state machine is in. A recording keeps the inputs and outputs; ``armm-replay`` calls the same
step over them.

Obstacles are rows of ``ROW`` float64 (one layout for the daemon's shared world, the other
arm's parts and the step): kind (:data:`BOX`, :data:`SPHERE`, :data:`CAPSULE`,
:data:`CYLINDER`), hand, lost, rotation (9, row-major), centre (3, {G}), size (3: a box's half
extents; a sphere's radius; a capsule's or cylinder's radius and half length), top height z_max
(for the tangent of Algorithm 2b), velocity (3), the radius of a sphere about the centre that
holds it (the broadphase), reciprocal (a part of the other arm whose planner keeps its rows
against this one: the approach allowance is shared), and key: the index of the turn memory the
row belongs to (every part of the other arm shares one: it is one body to go around).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import coal
import numpy as np
import pinocchio as pin

from planner.arm_geometry import LinkCapsule, ToolShape
from planner.avoidance import AvoidanceGains, AvoidancePlanner, AvoidanceResult, ObstacleInput, ObstacleSet
from planner.distance import ArmCollisionModel, Proximity, Shape
from planner.kinematics import ArmKinematics
from planner.limits import Cycle, JointLimits
from planner.qp import QP_EPSILON
from planner.step import FreeSpaceGains, Target

# ---- phases: what the state machine asks of this cycle --------------------------------------

PLACE = 0  # estop or fault: the parts are placed (the other arm still avoids them), nothing more
HOLD = 1  # standing still: the pairs, the hand and lost obstacles are watched, no command computed
TRACK = 2  # towards the target
RETREAT = 3  # emergency standby: away from the hand (the normal repulsion only, no detour)
PHASES = ("place", "hold", "track", "retreat")

# ---- the obstacle row ------------------------------------------------------------------------

BOX, SPHERE, CAPSULE, CYLINDER = 0.0, 1.0, 2.0, 3.0
KIND, HAND, LOST = 0, 1, 2
ROTATION = slice(3, 12)  # (rotation then centre: the order of a part's placement, planner.cycle's parts)
CENTER = slice(12, 15)
SIZE = slice(15, 18)
Z_MAX = 18
VELOCITY = slice(19, 22)
BOUND = 22
RECIPROCAL = 23
KEY = 24
ROW = 25

LEFT, RIGHT = 1, -1  # a turn memory's values (0: none)

NO_ROWS = np.zeros((0, ROW))
NO_PARTS = np.zeros((0, 12))


def obstacle_row(kind: float, center: np.ndarray, rotation: np.ndarray, size: tuple[float, float, float] | np.ndarray,
                 velocity: np.ndarray | None = None, is_hand: bool = False, lost: bool = False, key: int = 0,
                 reciprocal: bool = False) -> np.ndarray:
    """One obstacle as a row; its top and bounding radius follow from its kind, pose and size."""
    out = np.zeros(ROW)
    out[KIND] = kind
    out[HAND] = float(is_hand)
    out[LOST] = float(lost)
    out[CENTER] = center
    out[ROTATION] = np.ravel(rotation)
    out[SIZE] = size
    if velocity is not None:
        out[VELOCITY] = velocity
    out[RECIPROCAL] = float(reciprocal)
    out[KEY] = key
    out[Z_MAX], out[BOUND] = top_and_bound(kind, out[CENTER], out[ROTATION].reshape(3, 3), out[SIZE])
    return out


def top_and_bound(kind: float, center: np.ndarray, R: np.ndarray, size: np.ndarray) -> tuple[float, float]:
    """(z_max, bounding radius) of a shape: a box's top from its axes, a sphere's and a part's
    from its bounding sphere (what the potential field's tangent takes as "above it")."""
    a, b, c = size.tolist()
    z = float(center[2])
    if kind == BOX:
        r0, r1, r2 = R[2].tolist()
        return z + (abs(r0) * a + abs(r1) * b + abs(r2) * c), math.sqrt(a * a + b * b + c * c)
    if kind == SPHERE:
        return z + a, a
    bound = a + b if kind == CAPSULE else math.hypot(a, b)
    return z + bound, bound


def box_row(center: np.ndarray, rotation: np.ndarray, half_extents: np.ndarray, velocity: np.ndarray | None = None,
            key: int = 0, lost: bool = False) -> np.ndarray:
    return obstacle_row(BOX, center, rotation, half_extents, velocity, key=key, lost=lost)


def sphere_row(center: np.ndarray, radius: float, velocity: np.ndarray | None = None, is_hand: bool = False,
               key: int = 0, lost: bool = False) -> np.ndarray:
    return obstacle_row(SPHERE, center, np.eye(3), (radius, 0.0, 0.0), velocity, is_hand=is_hand, key=key, lost=lost)


def rows_of(*rows: np.ndarray) -> np.ndarray:
    """Rows stacked into one obstacle array, keyed one by one (each its own turn memory)."""
    if not rows:
        return NO_ROWS.copy()
    out = np.array(rows, dtype=float).reshape(-1, ROW)
    out[:, KEY] = np.arange(len(out))
    return out


# ---- what the step is given and what it answers ----------------------------------------------

@dataclass(frozen=True)
class ArmDescription:
    """What never changes for an arm: its model and mounting, its parts, its limits and gains (SI)."""

    model: str  # a key of planner.kinematics.UR_MODELS
    base: np.ndarray  # 4×4, the arm's base in {G}
    tool: np.ndarray  # 4×4, the TCP in the flange frame
    q_lower: np.ndarray  # the robot's joint limits (the model's)
    q_upper: np.ndarray
    capsules: tuple[LinkCapsule, ...]
    tool_shape: ToolShape | None
    limits: JointLimits  # the planner's (inside the robot's by a margin)
    gains: FreeSpaceGains
    avoid: AvoidanceGains


@dataclass(slots=True)
class CycleInput:
    """One cycle's inputs (module docstring). ``turns[k]`` is the side remembered for key k
    (:data:`LEFT`, :data:`RIGHT`, 0); ``obstacles`` are the world's rows, ``others`` the other
    arm's parts; a row's key indexes ``turns``."""

    phase: int
    q: np.ndarray  # rad, measured
    qd: np.ndarray  # rad/s, measured
    stamp_ns: int  # arrival of the robot's state (monotonic)
    dt: float  # s: the period this step's acceleration bound covers
    hold: float  # s: how long the robot may run on this command (planner.limits.Cycle)
    slowing: float  # s: how long it ran on the last one
    qd_prev: np.ndarray  # rad/s, the previous command
    latency_s: float  # tracker frame → command: moving obstacles are judged where they will be
    p_g: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the target (TRACK), {G}
    R_g: np.ndarray = field(default_factory=lambda: np.eye(3))
    max_speed: float = math.nan  # m/s, the target's own TCP speed limit (NaN: none)
    obstacles: np.ndarray = field(default_factory=lambda: NO_ROWS)
    others: np.ndarray = field(default_factory=lambda: NO_ROWS)
    turns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int8))
    # where the last step placed the parts (its output's ``parts``), from the robot state of
    # ``parts_before_ns``: the parts' velocities are the finite differences (none: zero)
    parts_before: np.ndarray = field(default_factory=lambda: NO_PARTS)
    parts_before_ns: int = 0


QP_STATUSES = ("free space", "rows inactive", "solved", "solved, acceleration limit relaxed")


@dataclass(slots=True)
class CycleOutput:
    """One cycle's answer. Pairs: ``pair_part`` (index into the arm's parts), ``pair_obstacle``
    (row index into obstacles, then others), ``pair_values`` (distance, p_r (3), p_n (3), n̂ (3))."""

    phase: int
    qd: np.ndarray  # the joint-velocity command (TRACK, RETREAT; zeros otherwise)
    v_a: np.ndarray
    v_r: np.ndarray
    v_e: np.ndarray
    omega: np.ndarray
    position_error: float
    angle_error: float
    reached: bool
    min_distance: float  # over every pair (inf without any)
    closest: int  # index of the nearest pair (−1)
    pair_part: np.ndarray
    pair_obstacle: np.ndarray
    pair_values: np.ndarray
    rows: int  # damper rows (0: free space, DLS)
    active_rows: int
    qp_ok: bool
    qp_status: str
    qp_iterations: int
    A: np.ndarray  # the damper rows (rows × 6) and their bounds: A q̇ ≤ b
    b: np.ndarray
    lower: np.ndarray  # the joint box this cycle
    upper: np.ndarray
    hand_distance: float  # the nearest any part comes to a hand (inf: none)
    lost_obstacle: int  # the first lost world row within r_c of the arm (−1: none) ...
    lost_gap: float  # ... and a lower bound of its distance
    turns: np.ndarray  # the turn memory after this cycle
    parts: np.ndarray  # (parts × 12): each part's rotation (row-major) and centre, {G}
    part_velocities: np.ndarray  # (parts × 3): of their centres, from the placement before (m/s)
    tcp: np.ndarray  # 4×4
    joints: np.ndarray  # (8 × 3): joints 1–6, the flange, the TCP — a polyline of the arm

    @property
    def pair_count(self) -> int:
        return len(self.pair_part)


class Step(Protocol):
    """What both implementations offer: one cycle's answer to one cycle's input."""

    backend: str

    def step(self, inp: CycleInput) -> CycleOutput: ...


# ---- the reference ----------------------------------------------------------------------------

class PythonCycle:
    """The reference step, from the planner's modules. Its attributes are scratch (kinematics
    data, the parts' placements, coal's solvers, the shapes built from rows): every call sets
    them from its input, so the answer is a function of the input alone."""

    backend = "python"

    def __init__(self, description: ArmDescription, distance_backend: str = "coal", qp_solver: str | None = None
                 ) -> None:
        self.description = description
        d = description
        self.kin = ArmKinematics(d.model, d.base, d.tool, d.q_lower, d.q_upper)
        flange = self.kin.model.frames[self.kin.model.getFrameId("flange")].placement.homogeneous
        self.collision = ArmCollisionModel(list(d.capsules), d.tool_shape, flange, distance_backend)
        avoid = d.avoid if qp_solver is None else AvoidanceGains(**{**d.avoid.__dict__, "qp_solver": qp_solver})
        self.planner = AvoidancePlanner(self.kin, self.collision, d.limits, d.gains, avoid)
        self._flange_frame = self.kin.model.getFrameId("flange")
        self._geometries: dict[tuple[float, ...], coal.ShapeBase] = {}

    def step(self, inp: CycleInput) -> CycleOutput:
        kin, planner = self.kin, self.planner
        kin.update(inp.q)
        rows = _joined(inp.obstacles, inp.others)
        obstacles = self._inputs(rows)
        pairs: list[Proximity] = []
        if inp.phase == PLACE:
            self.collision.place(kin)
        else:
            pairs = planner.pairs(obstacles)  # places the parts first
        planner.turns = {_key(k): ("left" if side == LEFT else "right")
                         for k, side in enumerate(inp.turns.tolist()) if side}
        planner.latency_s = inp.latency_s
        cycle = Cycle(inp.hold, inp.slowing, np.asarray(inp.qd, dtype=float))
        result: AvoidanceResult | None = None
        if inp.phase == TRACK:
            target = Target(inp.p_g, inp.R_g, None if math.isnan(inp.max_speed) else inp.max_speed)
            result = planner.step(target, obstacles, inp.qd_prev, inp.dt, pairs, cycle)
        elif inp.phase == RETREAT:
            hands = {o.name for o in obstacles if o.is_hand}
            result = planner.retreat(hands, obstacles, inp.qd_prev, inp.dt, pairs, cycle)
        turns = np.zeros(len(inp.turns), dtype=np.int8)
        for key, side in planner.turns.items():
            k = int(key[1:])
            if k < len(turns):  # (a key without a memory: its side is used this cycle, not kept)
                turns[k] = LEFT if side == "left" else RIGHT
        return self._output(inp, rows, obstacles, pairs, result, turns)

    # ---- the obstacles as the planner's modules take them --------------------------------------

    def _geometry(self, kind: float, size: np.ndarray) -> coal.ShapeBase:
        key = (kind, *size.tolist())
        shape = self._geometries.get(key)
        if shape is None:
            if len(self._geometries) > 512:  # the hand's sphere may change size; a few hundred shapes at most
                self._geometries.clear()
            a, b, c = size.tolist()
            if kind == BOX:
                shape = coal.Box(2.0 * a, 2.0 * b, 2.0 * c)
            elif kind == SPHERE:
                shape = coal.Sphere(a)
            elif kind == CAPSULE:
                shape = coal.Capsule(a, 2.0 * b)
            elif kind == CYLINDER:
                shape = coal.Cylinder(a, 2.0 * b)
            else:
                raise ValueError(f"unknown obstacle kind {kind}")
            self._geometries[key] = shape
        return shape

    def _inputs(self, rows: np.ndarray) -> ObstacleSet:
        inputs = []
        for i, row in enumerate(rows):
            center = row[CENTER].copy()
            pose = pin.SE3(row[ROTATION].reshape(3, 3).copy(), center)
            inputs.append(ObstacleInput(f"r{i}", Shape(self._geometry(row[KIND], row[SIZE]), pose), center,
                                        float(row[Z_MAX]), row[VELOCITY].copy(), float(row[BOUND]),
                                        bool(row[HAND]), group=_key(int(row[KEY])),
                                        reciprocal=bool(row[RECIPROCAL])))
        return ObstacleSet(inputs, rows[:, CENTER].copy(), rows[:, BOUND].copy())

    # ---- the answer ----------------------------------------------------------------------------

    def _output(self, inp: CycleInput, rows: np.ndarray, obstacles: ObstacleSet, pairs: list[Proximity],
                result: AvoidanceResult | None, turns: np.ndarray) -> CycleOutput:
        kin, collision, d = self.kin, self.collision, self.description
        index = {part.name: i for i, part in enumerate(collision.parts)}
        pair_part = np.array([index[p.part] for p in pairs], dtype=np.int64)
        pair_obstacle = np.array([int(p.other[1:]) for p in pairs], dtype=np.int64)
        pair_values = np.array([[p.distance, *p.p_r, *p.p_n, *p.normal] for p in pairs]).reshape(-1, 10)
        closest = int(np.argmin(pair_values[:, 0])) if len(pairs) else -1
        min_distance = float(pair_values[closest, 0]) if len(pairs) else math.inf
        hand_distance, lost_obstacle, lost_gap = math.inf, -1, math.inf
        if inp.phase != PLACE:
            for o in obstacles:
                if o.is_hand:
                    hand_distance = min(hand_distance, collision.min_distance(o.geometry))
            for i in np.flatnonzero(rows[:len(inp.obstacles), LOST]).tolist():
                gap = float(collision.lower_bounds(rows[i:i + 1, CENTER], rows[i:i + 1, BOUND]).min())
                if gap <= d.avoid.r_c:
                    lost_obstacle, lost_gap = i, gap
                    break
        placements = collision.placements
        parts = np.concatenate([placements[:, :3, :3].reshape(-1, 9), placements[:, :3, 3]], axis=1)
        velocities = np.zeros((len(parts), 3))
        if len(inp.parts_before) and inp.parts_before_ns > 0 and inp.stamp_ns > inp.parts_before_ns:
            velocities = (parts[:, 9:12] - inp.parts_before[:, 9:12]) * (1e9 / (inp.stamp_ns - inp.parts_before_ns))
        zero3 = np.zeros(3)
        if result is None:
            qd, v_a, v_r, v_e, omega = np.zeros(6), zero3, zero3, zero3, zero3
            position_error = angle_error = 0.0
            reached, rows_used, active, ok, status, iterations = False, 0, 0, True, "", 0
            A, b = np.zeros((0, 6)), np.zeros(0)
            lower, upper = np.zeros(6), np.zeros(6)
        else:
            qd, v_a, v_r, v_e, omega = result.qd, result.v_a, result.v_r, result.v_e, result.omega
            position_error, angle_error, reached = result.position_error, result.angle_error, result.reached
            rows_used, active, ok, status = result.rows, result.active_rows, result.qp_ok, result.qp_status
            iterations = self.planner.last_qp_iterations
            A, b, lower, upper = self.planner.last_problem
        joints = kin.chain_points()
        return CycleOutput(inp.phase, np.asarray(qd, dtype=float), np.asarray(v_a, dtype=float),
                           np.asarray(v_r, dtype=float), np.asarray(v_e, dtype=float), np.asarray(omega, dtype=float),
                           float(position_error), float(angle_error), bool(reached), min_distance, closest, pair_part,
                           pair_obstacle, pair_values, int(rows_used), int(active), bool(ok), status, int(iterations),
                           A, b, lower, upper, float(hand_distance), lost_obstacle, lost_gap, turns, parts,
                           velocities, kin.tcp_pose().copy(), joints)


def _key(k: int) -> str:
    return f"k{k}"


def _joined(obstacles: np.ndarray, others: np.ndarray) -> np.ndarray:
    if not len(others):
        return obstacles
    if not len(obstacles):
        return others
    return np.concatenate([obstacles, others])


BACKENDS = ("compiled", "python")


def compiled_available() -> str | None:
    """None when the compiled step can be loaded, else why not (one line)."""
    try:
        import planner._cycle  # noqa: F401
    except ImportError as exc:
        return f"{exc}"
    return None


def make_cycle(description: ArmDescription, backend: str = "compiled", distance_backend: str = "coal") -> Step:
    """An arm's step: ``compiled`` (planner._cycle, coal and DAQP) or ``python`` (the reference,
    with either distance backend and either QP solver of the description)."""
    if backend == "python":
        return PythonCycle(description, distance_backend)
    if backend != "compiled":
        raise ValueError(f"unknown planner backend {backend!r}: one of {', '.join(BACKENDS)}")
    if distance_backend != "coal" or description.avoid.qp_solver != "daqp":
        raise ValueError("planner.backend compiled answers distances with coal and the QP with DAQP; "
                         f"distance_backend {distance_backend!r} and qp_solver {description.avoid.qp_solver!r} "
                         "need planner.backend: python")
    return CompiledCycle(description)


class CompiledCycle:
    """The compiled step (planner._cycle): the same call as :class:`PythonCycle`'s."""

    backend = "compiled"

    def __init__(self, description: ArmDescription) -> None:
        try:
            from planner import _cycle
        except ImportError as exc:
            raise RuntimeError(f"the compiled step (planner._cycle) is not built: {exc}; install the package "
                               "(./scripts/run, or pip install .) or set planner.backend: python") from exc
        self.description = description
        self._impl = _cycle.Cycle(compiled_spec(description))
        self.step = self._impl.step  # the extension's own method: no Python frame between the loop and it


def compiled_spec(description: ArmDescription) -> dict:
    """The description in the compiled step's terms: the DH chain, the limits and gains, and each
    part as planner.distance builds it (its joint, placement in that joint's frame, shape)."""
    from planner.kinematics import UR_MODELS

    d = description
    params = UR_MODELS[d.model]
    kin = ArmKinematics(d.model, d.base, d.tool, d.q_lower, d.q_upper)
    flange = kin.model.frames[kin.model.getFrameId("flange")].placement.homogeneous
    collision = ArmCollisionModel(list(d.capsules), d.tool_shape, flange)
    parts = []
    for part in collision.parts:
        geometry = part.geometry
        if part.radius > 0.0:
            kind, size = CAPSULE, (part.radius, part.half_length, 0.0)
        elif isinstance(geometry, coal.Box):
            kind, size = BOX, tuple(float(v) for v in geometry.halfSide)
        else:
            kind, size = CYLINDER, (float(geometry.radius), float(geometry.halfLength), 0.0)
        parts.append({"name": part.name, "link": part.link, "local": part.local.homogeneous, "kind": int(kind),
                      "size": np.array(size), "radius": part.radius, "half_length": part.half_length,
                      "bound_radius": part.bound_radius,
                      "end_effector": part.name in ArmCollisionModel.END_EFFECTOR})
    g, a, limits = d.gains, d.avoid, d.limits
    return {"d": np.array(params.d), "a": np.array(params.a), "alpha": np.array(params.alpha),
            "base": np.asarray(d.base, dtype=float), "tool": np.asarray(d.tool, dtype=float),
            "q_lower": np.asarray(d.q_lower, dtype=float), "q_upper": np.asarray(d.q_upper, dtype=float),
            "velocity": limits.velocity, "acceleration": limits.acceleration, "lower": limits.lower,
            "upper": limits.upper, "parts": parts,
            "K_a": g.K_a, "r_g": g.r_g, "K_omega": g.K_omega, "omega_max": g.omega_max, "v_tcp_max": g.v_tcp_max,
            "sigma_0": g.sigma_0, "lambda_max": g.lambda_max, "reached_position": g.reached_position,
            "reached_angle": float(g.reached_angle), "r_c": a.r_c, "K_n": a.K_n, "K_t": a.K_t, "r1": a.r1,
            "r2": a.r2, "rows_within": a.rows_within, "v_approach_max": a.v_approach_max, "v_recover": a.v_recover,
            "max_rows": a.max_rows, "orientation_weight": a.orientation_weight, "epsilon": QP_EPSILON}
