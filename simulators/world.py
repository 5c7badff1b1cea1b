"""Ground truth of the simulated room, shared by every simulator: bodies, their motions, the arms.

Positions in {G}, SI units. A body's pose at time t is its registered pose plus its motion:
``static``; ``sine`` (displacement ``amplitude · sin(2πt/period) · axis``, e.g. the 5 mm
breathing of the paper's experiments); ``path`` (back and forth along waypoints at a constant speed). A body
carried by an arm (a mockup on the UR5's flange) rides on that arm's TCP.
Not modelled: body rotation over time, contacts, anything the arms do to the bodies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from planner.kinematics import ArmKinematics
from simulators.ur_controller import URControllerModel


@dataclass(frozen=True)
class Motion:
    kind: str = "static"  # "static" | "sine" | "path"
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    amplitude: float = 0.0  # m
    period: float = 1.0  # s
    waypoints: tuple[tuple[float, float, float], ...] = ()  # m, in {G}
    speed: float = 0.0  # m/s along the path
    start_after: float = 0.0  # s the body holds still after it is placed

    def displacement(self, t: float, origin: np.ndarray) -> np.ndarray:
        """Offset of the body from ``origin`` at time ``t`` (s since the body was placed)."""
        t = max(0.0, t - self.start_after)
        if self.kind == "sine":
            axis = np.asarray(self.axis, dtype=float)
            axis = axis / np.linalg.norm(axis)
            return self.amplitude * math.sin(2 * math.pi * t / self.period) * axis
        if self.kind == "path" and len(self.waypoints) >= 1:
            return _along_path(np.vstack([origin, np.asarray(self.waypoints, dtype=float)]), self.speed * t) - origin
        return np.zeros(3)

    def velocity(self, t: float, origin: np.ndarray, h: float = 1e-4) -> np.ndarray:
        return (self.displacement(t + h, origin) - self.displacement(t - h, origin)) / (2 * h)


def _along_path(points: np.ndarray, s: float) -> np.ndarray:
    """Point at arc length ``s`` on the polyline traversed forth and back (ping-pong)."""
    segments = np.diff(points, axis=0)
    lengths = np.linalg.norm(segments, axis=1)
    total = float(lengths.sum())
    if total <= 0.0:
        return points[0].copy()
    s = s % (2 * total)
    if s > total:
        s = 2 * total - s
    for start, seg, length in zip(points[:-1], segments, lengths, strict=True):
        if s <= length:
            return start + seg * (s / length if length > 0 else 0.0)
        s -= length
    return points[-1].copy()


@dataclass
class SimBody:
    name: str
    position: np.ndarray  # m, in {G}, at t = t0
    rotation: np.ndarray  # 3×3
    markers: np.ndarray  # N×3 in the body frame, m
    motion: Motion = field(default_factory=Motion)
    t0: float = 0.0
    box: tuple[np.ndarray, np.ndarray] | None = None  # (centre, size) in the body frame, m: hides markers
    carried_by: str | None = None  # an arm: position and rotation are then in its TCP's frame

    def position_at(self, t: float) -> np.ndarray:
        return self.position + self.motion.displacement(t - self.t0, self.position)


@dataclass
class SimArm:
    name: str
    controller: URControllerModel
    kinematics: ArmKinematics
    tool_body: str | None


class SimWorld:
    """The bodies and arms of the simulated room; simulators read it, the API edits its bodies."""

    def __init__(self) -> None:
        self.bodies: dict[str, SimBody] = {}
        self.arms: dict[str, SimArm] = {}

    def reserved_names(self) -> set[str]:
        return {arm.tool_body for arm in self.arms.values() if arm.tool_body}

    def add_body(self, body: SimBody) -> None:
        self.bodies[body.name] = body

    def remove_body(self, name: str) -> SimBody:
        return self.bodies.pop(name)

    def pose_of(self, body: SimBody, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(position, rotation) in {G} of ``body`` at time t: where its motion has it, or, carried by
        an arm, where that arm's TCP holds it now (its motion then added in {G}, as a breathing
        patient on a held mockup)."""
        arm = None if body.carried_by is None else self.arms.get(body.carried_by)
        if arm is None:
            return body.position_at(t), body.rotation
        tcp = arm.kinematics.forward(arm.controller.q)
        held = tcp[:3, :3] @ body.position + tcp[:3, 3]
        return held + body.motion.displacement(t - body.t0, held), tcp[:3, :3] @ body.rotation

    def ground_truth(self, t: float) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(name, position, rotation) in {G} of every tracked body at time t, arm tools included."""
        truth = [(b.name, *self.pose_of(b, t)) for b in self.bodies.values()]
        for arm in self.arms.values():
            if arm.tool_body:
                pose = arm.kinematics.forward(arm.controller.q)
                truth.append((arm.tool_body, pose[:3, 3].copy(), pose[:3, :3].copy()))
        return truth
