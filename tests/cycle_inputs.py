"""Random inputs of an arm's step (planner/cycle.py), of every kind the daemon meets: each obstacle
kind near the arm's parts (boxes, spheres, the hand, the other arm's capsules and tools, some
reciprocal), moving or not, lost or not, with turn memories; the robot near a singularity or at
a joint limit; phases place, hold, track and retreat. Used to hold the compiled step to the
Python reference (tests/unit/test_cycle_backends.py)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from armm_server.arm import arm_description
from armm_server.config import load_config
from planner.cycle import (
    BOX,
    CAPSULE,
    CENTER,
    CYLINDER,
    HAND,
    HOLD,
    KEY,
    KIND,
    PLACE,
    RETREAT,
    SIZE,
    SPHERE,
    TRACK,
    ArmDescription,
    CycleInput,
    obstacle_row,
)
from planner.se3 import rotvec_to_matrix
from tests.conftest import CONFIG

PHASES = (PLACE, HOLD, TRACK, RETREAT)


def descriptions() -> dict[str, ArmDescription]:
    config = load_config(CONFIG)
    return {name: arm_description(arm, config.planner) for name, arm in config.arms.items()}


def random_rotation(rng: np.random.Generator, scale: float = math.pi) -> np.ndarray:
    return rotvec_to_matrix(rng.normal(size=3) / math.sqrt(3) * rng.uniform(0, scale))


def random_q(rng: np.random.Generator, d: ArmDescription, case: str) -> np.ndarray:
    q = np.array([3.1416, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]) + rng.normal(scale=0.6, size=6)
    if case == "wrist singular":  # joint 5 at zero: joints 4 and 6 line up
        q[4] = rng.normal(scale=1e-4)
    elif case == "elbow singular":  # the arm stretched out
        q[2] = rng.normal(scale=1e-4)
    elif case == "at a limit":
        j = int(rng.integers(6))
        q[j] = (d.limits.upper[j] if rng.random() < 0.5 else d.limits.lower[j]) + rng.normal(scale=0.01)
    return q


def near_point(rng: np.random.Generator, placed_parts: np.ndarray, tcp: np.ndarray, spread: float) -> np.ndarray:
    """A point near one of the arm's parts (or its TCP), within about `spread`."""
    anchors = np.vstack([placed_parts[:, 9:12], tcp[None, :3, 3], tcp[None, :3, 3]])
    return anchors[int(rng.integers(len(anchors)))] + rng.normal(scale=spread, size=3)


def random_rows(rng: np.random.Generator, count: int, parts: np.ndarray, tcp: np.ndarray, hands: bool) -> np.ndarray:
    rows = []
    for _ in range(count):
        kind = rng.choice([BOX, BOX, SPHERE])
        center = near_point(rng, parts, tcp, rng.uniform(0.05, 0.35))
        velocity = rng.normal(scale=0.2, size=3) if rng.random() < 0.4 else np.zeros(3)
        lost = rng.random() < 0.15
        if kind == BOX:
            size = rng.uniform(0.01, 0.1, size=3)
            rows.append(obstacle_row(BOX, center, random_rotation(rng), size, velocity, lost=lost))
        else:
            is_hand = hands and rng.random() < 0.4
            rows.append(obstacle_row(SPHERE, center, np.eye(3), (rng.uniform(0.01, 0.12), 0.0, 0.0), velocity,
                                     is_hand=is_hand, lost=lost))
    out = np.array(rows).reshape(-1, 25)
    out[:, KEY] = np.arange(len(out))
    return out


def random_others(rng: np.random.Generator, parts: np.ndarray, tcp: np.ndarray, key: int) -> np.ndarray:
    """Parts of another arm (capsules, a tool) near this one, as one body to go around."""
    rows = []
    reciprocal = rng.random() < 0.5
    for i in range(int(rng.integers(1, 9))):
        center = near_point(rng, parts, tcp, rng.uniform(0.1, 0.4))
        velocity = rng.normal(scale=0.1, size=3)
        R = random_rotation(rng)
        if i == 0 and rng.random() < 0.5:
            rows.append(obstacle_row(CYLINDER, center, R, (0.06, rng.uniform(0.02, 0.1), 0.0), velocity,
                                     reciprocal=reciprocal, key=key))
        elif i == 0:
            rows.append(obstacle_row(BOX, center, R, rng.uniform(0.02, 0.06, size=3), velocity,
                                     reciprocal=reciprocal, key=key))
        else:
            rows.append(obstacle_row(CAPSULE, center, R, (rng.uniform(0.04, 0.1), rng.uniform(0.02, 0.3), 0.0),
                                     velocity, reciprocal=reciprocal, key=key))
    return np.array(rows)


CASES = ("free", "near", "crowded", "wrist singular", "elbow singular", "at a limit", "penetrating", "hand")


Placer = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def random_input(rng: np.random.Generator, d: ArmDescription, place: Placer, case: str | None = None) -> CycleInput:
    """One random input; ``place(q)`` gives (parts, tcp) of the arm at q (the obstacles are put
    near them)."""
    case = case or str(rng.choice(CASES))
    q = random_q(rng, d, case)
    parts, tcp = place(q)
    n = {"free": 0, "near": 3, "crowded": 12, "penetrating": 4, "hand": 3}.get(case, int(rng.integers(0, 6)))
    obstacles = random_rows(rng, n, parts, tcp, hands=case == "hand" or rng.random() < 0.2)
    if case == "penetrating" and len(obstacles):  # an obstacle right on a part
        obstacles[0, CENTER] = parts[int(rng.integers(len(parts))), 9:12]
    if case == "hand" and len(obstacles):
        obstacles[0, HAND] = 1.0
        obstacles[0, KIND], obstacles[0, SIZE] = SPHERE, (0.1, 0.0, 0.0)
    others = random_others(rng, parts, tcp, len(obstacles)) if rng.random() < 0.5 else np.zeros((0, 25))
    keys = len(obstacles) + (1 if len(others) else 0)
    turns = rng.choice(np.array([-1, 0, 0, 1], dtype=np.int8), size=keys)
    phase = int(rng.choice(PHASES, p=[0.1, 0.15, 0.5, 0.25]))
    if case == "hand":
        phase = RETREAT
    dt = float(rng.choice([0.002, 0.008]))
    qd_prev = rng.uniform(-1.0, 1.0, size=6) * d.limits.velocity * rng.choice([0.0, 0.05, 0.5])
    target = tcp[:3, 3] + rng.normal(scale=0.2, size=3)
    R_g = random_rotation(rng, 0.5) @ tcp[:3, :3]
    speed = math.nan if rng.random() < 0.7 else float(rng.uniform(0.01, 0.4))
    stamp = int(rng.integers(10**9, 2**62))
    before, before_ns = np.zeros((0, 12)), 0  # the parts where the step before placed them (or nowhere yet)
    if rng.random() < 0.8:
        before, before_ns = parts + rng.normal(scale=1e-3, size=parts.shape), stamp - int(rng.integers(-10**6, 10**7))
    return CycleInput(phase, q, qd_prev + rng.normal(scale=0.01, size=6), stamp, dt,
                      float(rng.uniform(dt, 0.1)), float(rng.uniform(dt, 0.1)), qd_prev, float(rng.uniform(0, 0.05)),
                      target, R_g, speed, obstacles, others, turns, before, before_ns)
