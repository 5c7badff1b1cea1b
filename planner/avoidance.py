"""The obstacle-aware step of one arm (docs/algorithms.md: distances; the potential field; joint velocities, Algorithms
2a and 2b).

Each cycle: place the arm's collision parts, take the nearest pair of every (part, obstacle),
build the TCP twist from the potential field — attraction (eq. 5b) plus, for each obstacle within
``r_c`` that the straight way to the goal would come close to, the repulsion of its closest pair
with the tangent of Algorithm 2b (an obstacle passed, or one the straight way clears by r2 — every
pair of it, with what a moving one closes in meanwhile — no longer repels: with a goal inside r_c
of an obstacle the paper's field has its equilibrium short of the goal, see
:func:`planner.potential.detour_weight`) — clip it to the TCP
speed limit, then turn it into joint velocities: by damped least squares when every pair is
farther than ``rows_within`` (free space), otherwise by the collision QP with one damper row per
close pair (eqs. 6–10, with the moving-obstacle feed-forward). A failed QP yields zero velocity
and says so in the result; the caller reports the event.

The obstacles of one arm include the other arm's parts, given as obstacles with their velocity.

This runs for both arms every control cycle (bench/planner_step.py times it), and on 3-vectors
and 6-vectors a numpy call costs about as much as the whole expression in floats: the twist, the
detour weights, the repulsion and the damper bounds are float arithmetic (elementwise the same
operations, so the same values), the damper rows are one product with the world Jacobian for all
of them (:meth:`ArmKinematics.normal_rows`), and whether the DLS is undamped is decided without
an SVD (:func:`planner.step.undamped_solution`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from planner.distance import ArmCollisionModel, Part, Proximity, Shape, box_shape, proximities, sphere_shape
from planner.kinematics import ArmKinematics
from planner.limits import Cycle, JointLimits, velocity_bound_lists, velocity_bounds
from planner.potential import clip_norm, smoothing, tangent, turn_side
from planner.qp import QP_SOLVERS, QPResult, damper_bound
from planner.step import FreeSpaceGains, Target, bounded, damped_least_squares, tcp_twist, undamped_solution


@dataclass(frozen=True)
class AvoidanceGains:
    r_c: float = 0.30  # critical radius of the repulsion (eq. 5c), m
    K_n: float = 0.10  # normal repulsion gain, m/s
    K_t: float = 0.20  # tangential repulsion gain, m/s: must beat the attraction's pull back to the straight path
    r1: float = 0.03  # inner margin: no approach at all inside it, m
    r2: float = 0.05  # outer margin: full approach speed beyond it, m
    rows_within: float = 0.10  # pairs closer than this get a damper row, m
    v_approach_max: float = 0.10  # approach speed allowed at s(d) = 1, m/s
    v_recover: float = 0.02  # separation speed demanded inside r1, m/s
    max_rows: int = 16
    orientation_weight: float = 0.1  # W of the QP for the angular rows (the linear rows weigh 1)
    qp_solver: str = "daqp"  # a key of planner.qp.QP_SOLVERS


@dataclass(eq=False, slots=True)
class ObstacleInput:
    """One obstacle as the step sees it: geometry in {G} now, centroid, top height, velocity,
    and the radius of a sphere about the centroid that holds it (for culling far pairs).
    Treated as immutable once built (a new frame builds new inputs)."""

    name: str
    geometry: Shape | Part  # a part of the other arm is its own, always freshly placed, shape
    centroid: np.ndarray
    z_max: float
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bound_radius: float = np.inf
    is_hand: bool = False
    # Inputs of one group (the parts of the other arm) repel as one obstacle, through their nearest
    # pair, with one turn side: the arm is one body to go around, not nine pushes added up.
    group: str = ""
    # A part of the other arm whose own planner keeps its damper rows against this arm this cycle:
    # the two arms then share the approach allowance (each takes half, as in reciprocal collision
    # avoidance) instead of each feeding the other's velocity forward — which would ask both to
    # evade the whole approach and make both QPs infeasible. An arm that is stopping or stopped by
    # a fault is not reciprocal: its part velocities are fed forward as for any moving obstacle.
    reciprocal: bool = False

    @property
    def key(self) -> str:
        return self.group or self.name


_JOINS: dict[tuple[int, ...], tuple[tuple[ObstacleSet, ...], ObstacleSet]] = {}


class ObstacleSet(Sequence[ObstacleInput]):
    """The obstacles of one step, with their bounding spheres as arrays for the broadphase (built
    once per tracker frame or robot state by whoever builds the inputs, not once per arm cycle)."""

    __slots__ = ("_named", "by_name", "centers", "inputs", "keys", "radii")

    def __init__(self, inputs: list[ObstacleInput], centers: np.ndarray | None = None,
                 radii: np.ndarray | None = None, by_name: dict[str, ObstacleInput] | None = None,
                 keys: list[str] | None = None, named: list[tuple[str, Shape | Part]] | None = None) -> None:
        self.inputs = inputs
        self.centers = (np.array([o.centroid for o in inputs], dtype=float).reshape(-1, 3)
                        if centers is None else centers)
        self.radii = np.array([o.bound_radius for o in inputs], dtype=float) if radii is None else radii
        self.by_name = {o.name: o for o in inputs} if by_name is None else by_name
        self.keys = [o.key for o in inputs] if keys is None else keys
        self._named = named

    @property
    def named(self) -> list[tuple[str, Shape | Part]]:
        """(name, geometry) of every input, as the distance queries take them (built once per set)."""
        if self._named is None:
            self._named = [(o.name, o.geometry) for o in self.inputs]
        return self._named

    @staticmethod
    def join(*sets: ObstacleSet) -> ObstacleSet:
        sets = tuple(s for s in sets if s.inputs)
        if len(sets) == 1:
            return sets[0]
        if not sets:
            return ObstacleSet([])
        # The names, keys and inputs of a join only change when one of the sets is replaced (a new
        # tracker frame); the centres of a set refreshed in place (the other arm) change every cycle.
        signature = tuple(map(id, sets))
        cached = _JOINS.get(signature)
        if cached is None or any(a is not b for a, b in zip(cached[0], sets, strict=True)):
            by_name: dict[str, ObstacleInput] = {}
            for s in sets:
                by_name.update(s.by_name)
            joined = ObstacleSet([o for s in sets for o in s.inputs], np.concatenate([s.centers for s in sets]),
                                 np.concatenate([s.radii for s in sets]), by_name, [k for s in sets for k in s.keys])
            if len(_JOINS) > 64:
                _JOINS.clear()
            _JOINS[signature] = (sets, joined)
            return joined
        joined = cached[1]
        return ObstacleSet(joined.inputs, np.concatenate([s.centers for s in sets]), joined.radii, joined.by_name,
                           joined.keys, joined.named)

    def __len__(self) -> int:
        return len(self.inputs)

    def __iter__(self) -> Iterator[ObstacleInput]:
        return iter(self.inputs)

    def __getitem__(self, index):  # type: ignore[override]
        return self.inputs[index]


@dataclass(eq=False, slots=True)
class AvoidanceResult:
    qd: np.ndarray
    v_a: np.ndarray
    v_r: np.ndarray
    v_e: np.ndarray
    omega: np.ndarray
    position_error: float
    angle_error: float
    reached: bool
    min_distance: float  # over every pair, m (inf without obstacles)
    closest: Proximity | None
    rows: int  # damper rows in the QP (0: free space, DLS)
    active_rows: int
    qp_ok: bool
    qp_status: str
    qp_time_s: float
    turns: dict[str, str]


class AvoidancePlanner:
    def __init__(self, kin: ArmKinematics, model: ArmCollisionModel, limits: JointLimits,
                 gains: FreeSpaceGains, avoid: AvoidanceGains | None = None) -> None:
        self.kin = kin
        self.model = model
        self.limits = limits
        self.gains = gains
        self.avoid = avoid or AvoidanceGains()
        w = self.avoid.orientation_weight
        self.qp = QP_SOLVERS[self.avoid.qp_solver](self.avoid.max_rows, weights=np.array([1.0, 1.0, 1.0, w, w, w]))
        self.turns: dict[str, str] = {}
        # Age of the obstacle data when the command takes effect (tracker frame → command), s. The
        # damper rows judge each moving obstacle where it will be by then, not where it was seen.
        self.latency_s = 0.0
        # the last call's problem (damper rows, their bounds, the joint box) and QP iterations
        self.last_problem: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] = (
            np.zeros((0, 6)), np.zeros(0), np.zeros(6), np.zeros(6))
        self.last_qp_iterations = 0

    def pairs(self, obstacles: Sequence[ObstacleInput], stamp_ns: int | None = None) -> list[Proximity]:
        """The pairs that matter: end-effector parts out to r_c (the repulsion of eq. 5c acts on
        the end effector), every part within the damper range (its QP rows)."""
        self.model.place(self.kin, stamp_ns)
        if not obstacles:
            return []
        obstacles = as_set(obstacles)
        return proximities(self.model, obstacles.named, self.avoid.rows_within, (obstacles.centers, obstacles.radii),
                           end_effector_cutoff=max(self.avoid.r_c, self.avoid.rows_within), groups=obstacles.keys)

    def step(self, target: Target, obstacles: Sequence[ObstacleInput], qd_prev: np.ndarray, dt: float,
             pairs: list[Proximity] | None = None, cycle: Cycle | None = None) -> AvoidanceResult:
        """One step at the configuration last passed to ``kin.update`` (``pairs`` if already computed;
        ``cycle``: see :mod:`planner.limits`)."""
        a = self.avoid
        if pairs is None:
            pairs = self.pairs(obstacles)
        obstacles = as_set(obstacles)
        v_a, omega, position_error, angle_error, p_e = tcp_twist(self.kin, target, self.gains)
        v_max = self.gains.v_tcp_max if target.max_speed is None else min(self.gains.v_tcp_max, target.max_speed)
        rx = ry = rz = 0.0  # v_r, summed in floats (elementwise: the same arithmetic as on arrays)
        repelling = set()
        r_c, K_n, K_t = a.r_c, a.K_n, a.K_t
        near = [p for p in pairs if p.distance <= r_c]  # what the repulsion and its weights look at
        weights = self._detour_weights(near, obstacles.by_name, target.p_g - p_e, v_max) if near else {}
        for key, p in closest_by_obstacle(near, obstacles.by_name).items():
            repelling.add(key)
            o = obstacles.by_name[p.other]  # for a group: the part nearest to the arm
            turn = self.turns.get(key)
            if turn is None:
                turn = self.turns[key] = turn_side(p_e, target.p_g, o.centroid)
            weight = weights.get(key, 0.0)  # none when the straight way to the goal stays clear of it
            if weight == 0.0:
                continue
            tx, ty, tz = tangent(p.normal, turn, above_top=p_e[2] >= o.z_max).tolist()
            # planner.potential.repulsion (d ≤ r_c here), weighted
            fade = math.exp(-max(p.distance, 0.0) / r_c)
            n0, n1, n2 = p.normal.tolist()
            rx += weight * ((K_n * n0 + K_t * tx) * fade)
            ry += weight * ((K_n * n1 + K_t * ty) * fade)
            rz += weight * ((K_n * n2 + K_t * tz) * fade)
        for key in [k for k in self.turns if k not in repelling]:
            del self.turns[key]
        v_r = np.array([rx, ry, rz])
        ax, ay, az = v_a.tolist()  # v_e = clip_norm(v_a + v_r, v_max), in floats
        ex, ey, ez = ax + rx, ay + ry, az + rz
        speed = math.sqrt(ex * ex + ey * ey + ez * ez)
        if speed > v_max > 0.0:
            clip = v_max / speed
            ex, ey, ez = ex * clip, ey * clip, ez * clip
        v_e = np.array([ex, ey, ez])
        qd, rows, active, ok, status, solve_time = self._joint_velocities(v_e, omega, pairs, obstacles, qd_prev, dt,
                                                                          cycle)
        reached = position_error <= self.gains.reached_position and angle_error <= self.gains.reached_angle
        closest = min(pairs, key=lambda p: p.distance) if pairs else None
        return AvoidanceResult(qd, v_a, v_r, v_e, omega, position_error, angle_error, reached,
                               closest.distance if closest is not None else float("inf"), closest, rows, active,
                               ok, status, solve_time, dict(self.turns))

    def _detour_weights(self, pairs: list[Proximity], inputs: dict[str, ObstacleInput], to_goal: np.ndarray,
                        v_max: float) -> dict[str, float]:
        """Per obstacle (per group), :func:`detour_weight` at its most cautious over every pair it
        has within r_c — every part of the arm near it, every part of the other arm — with what a
        moving obstacle closes in along n̂ while the arm takes at least ‖to_goal‖ / v_max to arrive."""
        a = self.avoid
        r_c, r1, r2 = a.r_c, a.r1, a.r2
        tx, ty, tz = to_goal.tolist()
        horizon = math.sqrt(tx * tx + ty * ty + tz * tz) / v_max if v_max > 0 else 0.0
        weights: dict[str, float] = {}
        for p in pairs:
            if p.distance > r_c:
                continue
            o = inputs.get(p.other)
            n0, n1, n2 = p.normal.tolist()
            if o is None:
                key, closing = p.other, 0.0
            else:
                u0, u1, u2 = o.velocity.tolist()
                key, closing = o.key, max(0.0, n0 * u0 + n1 * u1 + n2 * u2) * horizon
            # planner.potential.detour_weight, in floats
            approach = closing - (n0 * tx + n1 * ty + n2 * tz)
            if approach <= 0.0:
                continue
            w = (1.0 - smoothing(p.distance - approach, r1, r2)) * min(1.0, approach / r1)
            if w > weights.get(key, 0.0):
                weights[key] = w
        return weights

    def retreat(self, away_from: set[str], obstacles: Sequence[ObstacleInput], qd_prev: np.ndarray, dt: float,
                pairs: list[Proximity], cycle: Cycle | None = None) -> AvoidanceResult:
        """Emergency standby (docs/algorithms.md: standby and the clinician's hand): no target, only the normal
        repulsion ``K_n n̂ exp(−d/r_c)``
        from the obstacles in ``away_from`` (the hand), still honouring every damper row."""
        a = self.avoid
        v_r = np.zeros(3)
        for name, p in closest_by_obstacle(pairs).items():  # in the order the pairs have them
            if name in away_from:
                v_r = v_r + a.K_n * p.normal * float(np.exp(-max(p.distance, 0.0) / a.r_c))
        v_e = clip_norm(v_r, self.gains.v_tcp_max)
        # No damper rows for the hand itself: the retreat twist already moves away from it, and a
        # hand faster than the arm would only make the rows infeasible (and the arm stop dead).
        others = [p for p in pairs if p.other not in away_from]
        qd, rows, active, ok, status, solve_time = self._joint_velocities(v_e, np.zeros(3), others, obstacles,
                                                                          qd_prev, dt, cycle)
        closest = min(pairs, key=lambda p: p.distance) if pairs else None
        zero = np.zeros(3)
        return AvoidanceResult(qd, zero, v_r, v_e, zero, 0.0, 0.0, False,
                               closest.distance if closest is not None else float("inf"), closest, rows, active,
                               ok, status, solve_time, dict(self.turns))

    def _joint_velocities(self, v_e: np.ndarray, omega: np.ndarray, pairs: list[Proximity],
                          obstacles: Sequence[ObstacleInput], qd_prev: np.ndarray, dt: float,
                          cycle: Cycle | None = None) -> tuple[np.ndarray, int, int, bool, str, float]:
        """DLS in free space, the collision QP when any pair is within ``rows_within``."""
        a = self.avoid
        twist = np.concatenate([v_e, omega])
        lower, upper = velocity_bound_lists(self.kin.q, qd_prev, dt, self.limits, cycle=cycle)
        J = self.kin.tcp_jacobian()
        unconstrained = undamped_solution(J, twist, self.gains.sigma_0)
        undamped = unconstrained is not None
        if unconstrained is None:
            unconstrained, _, _ = damped_least_squares(J, twist, self.gains.sigma_0, self.gains.lambda_max)
        rows_within = a.rows_within
        close = [p for p in pairs if p.distance < rows_within]
        self.last_qp_iterations = 0
        if not close:
            self.last_problem = (np.zeros((0, 6)), np.zeros(0), np.array(lower), np.array(upper))
            return bounded(unconstrained, qd_prev, lower, upper, self.limits), 0, 0, True, "free space", 0.0
        if len(close) > a.max_rows:
            close = sorted(close, key=lambda p: p.distance)[: a.max_rows]
        rows, bounds = self._damper_rows(close, obstacles)
        self.last_problem = (rows, bounds, np.array(lower), np.array(upper))
        # Fast path: when the exact task solution already satisfies every row and the box, it is
        # the QP's optimum (the task term is zero there; only ε would move it), so no QP is solved.
        if undamped:
            wanted = unconstrained.tolist()
            if (all(map(float.__ge__, wanted, lower)) and all(map(float.__le__, wanted, upper))
                    and all(map(float.__le__, (rows @ unconstrained).tolist(), bounds.tolist()))):
                return unconstrained, len(close), 0, True, "rows inactive", 0.0
        result = self.qp.solve(J, twist, rows, bounds, np.array(lower), np.array(upper))
        relaxed_lower = relaxed_upper = None
        if not result.ok:
            # Clearance before smoothness: when the damper rows cannot be met within one cycle's
            # acceleration, retry with the velocity and position limits only (the robot's own
            # speedj ramp still bounds the acceleration it actually applies).
            relaxed_lower, relaxed_upper = velocity_bounds(self.kin.q, qd_prev, dt, self.limits,
                                                           acceleration_limited=False, cycle=cycle)
            retry = self.qp.solve(J, twist, rows, bounds, relaxed_lower, relaxed_upper)
            if not retry.ok:
                relaxed_lower = relaxed_upper = None
            else:
                result = QPResult(retry.qd, True, "solved, acceleration limit relaxed",
                                  retry.iterations + result.iterations, retry.solve_time_s + result.solve_time_s,
                                  retry.violation, retry.active_rows)
                self.last_problem = (rows, bounds, relaxed_lower, relaxed_upper)
        self.last_qp_iterations = result.iterations
        # The box is the robot's own limits: a solver's tolerance (≈ 1e-3 rad/s) must not carry a
        # joint that the box holds at zero into its limit, so the box is enforced exactly.
        qd = np.minimum(np.maximum(result.qd, lower if relaxed_lower is None else relaxed_lower),
                        upper if relaxed_upper is None else relaxed_upper) if result.ok else result.qd
        return qd, len(close), result.active_rows, result.ok, result.status, result.solve_time_s

    def _damper_rows(self, close: list[Proximity], obstacles: Sequence[ObstacleInput]
                     ) -> tuple[np.ndarray, np.ndarray]:
        """One row of A q̇ ≤ b per close pair (docs/algorithms.md: joint velocities), with the moving-obstacle
        feed-forward."""
        a = self.avoid
        r1, r2, v_approach_max, v_recover = a.r1, a.r2, a.v_approach_max, a.v_recover
        by_name = as_set(obstacles).by_name
        links, points, escapes, bounds = [], [], [], []
        for p in close:
            n0, n1, n2 = p.normal.tolist()
            links.append(p.link)
            points.append(p.p_r.tolist())
            escapes.append([-n0, -n1, -n2])  # the row is −n̂ᵀ J_c,v, as damper_row
            o = by_name.get(p.other)
            d = p.distance
            if o is not None and o.reciprocal:
                bounds.append(0.5 * damper_bound(d, 0.0, smoothing(d, r1, r2), v_approach_max, v_recover, r1))
                continue
            if o is None:
                closing = 0.0
            else:
                u0, u1, u2 = o.velocity.tolist()
                closing = n0 * u0 + n1 * u1 + n2 * u2
            if closing > 0.0:  # an obstacle closing in along n̂ is nearer by now than when it was seen
                d -= closing * self.latency_s
            bounds.append(damper_bound(d, closing, smoothing(d, r1, r2), v_approach_max, v_recover, r1))
        return self.kin.normal_rows(links, points, escapes), np.array(bounds)


def closest_by_obstacle(pairs: list[Proximity], inputs: dict[str, ObstacleInput] | None = None
                        ) -> dict[str, Proximity]:
    """The nearest pair per obstacle — per group of obstacles (:attr:`ObstacleInput.key`) when
    the inputs are given."""
    out: dict[str, Proximity] = {}
    for p in pairs:
        key = p.other
        if inputs is not None:
            o = inputs.get(key)
            if o is not None and o.group:
                key = o.group
        best = out.get(key)
        if best is None or p.distance < best.distance:
            out[key] = p
    return out


def as_set(obstacles: Sequence[ObstacleInput]) -> ObstacleSet:
    return obstacles if isinstance(obstacles, ObstacleSet) else ObstacleSet(list(obstacles))


def sphere_input(name: str, center: np.ndarray, radius: float, velocity: np.ndarray | None = None,
                 is_hand: bool = False) -> ObstacleInput:
    """A spherical obstacle (the hand, a safety sphere) as a step input."""
    return ObstacleInput(name, sphere_shape(center, radius), np.asarray(center, dtype=float), float(center[2] + radius),
                         np.zeros(3) if velocity is None else np.asarray(velocity, dtype=float), float(radius),
                         is_hand)


def box_input(name: str, center: np.ndarray, rotation: np.ndarray, half_extents: np.ndarray,
              velocity: np.ndarray | None = None) -> ObstacleInput:
    """A box obstacle (an OBB of Algorithm 1) as a step input."""
    center = np.asarray(center, dtype=float)
    half = np.asarray(half_extents, dtype=float)
    z_max = float(center[2] + np.abs(np.asarray(rotation)[2]) @ half)
    return ObstacleInput(name, box_shape(center, rotation, half), center, z_max,
                         np.zeros(3) if velocity is None else np.asarray(velocity, dtype=float),
                         float(np.linalg.norm(half)))
