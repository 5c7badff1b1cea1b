"""The registered obstacles (API: /api/v1/objects; SPEC §3, Algorithm 1).

An object is a tracked rigid body turned into an OBB (built from its corner marker towards the
origin of {G}) and a safety sphere. Static objects are fixed where their body was at registration;
dynamic ones follow their body every tracker frame. The label ``HAND`` (configurable) is the
clinician's hand: a sphere about its centre, whose proximity triggers emergency standby.

For the planner, :meth:`ObjectRegistry.inputs` turns the latest WorldModel into step inputs once
per tracker frame (cached by frame), shared by both arms' control tasks.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from planner.avoidance import ObstacleInput, ObstacleSet, box_input, sphere_input
from planner.distance import Shape
from planner.obstacles import Obstacle, PlacedObstacle

from .arms.shm import ObstacleRecord
from .tracking import WorldModel


class ObjectError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


@dataclass
class RegisteredObject:
    obstacle: Obstacle
    fixed: PlacedObstacle | None  # static objects: placed once, at registration
    fixed_input: ObstacleInput | None = None  # ... and turned into planner input once
    box: coal.Box | None = None  # dynamic boxes: one geometry, placed anew every frame
    carried_by: str | None = None  # the arm that holds it: not an obstacle to that arm

    def placed(self, world: WorldModel) -> tuple[PlacedObstacle, bool, np.ndarray]:
        """(geometry now, lost?, velocity) — a lost body keeps its last known place."""
        if self.fixed is not None:
            return self.fixed, False, np.zeros(3)
        body = world.bodies.get(self.obstacle.body)
        if body is None:
            raise KeyError(self.obstacle.body)
        return self.obstacle.place(body.position, body.rotation), body.lost, body.velocity


class ObjectRegistry:
    def __init__(self, hand_label: str, margin_m: float = 0.02, hand_radius_m: float = 0.10) -> None:
        self.hand_label = hand_label
        self.margin = margin_m
        self.hand_radius = hand_radius_m
        self.objects: dict[str, RegisteredObject] = {}
        # keyed by the WorldModel object itself (held, so its id cannot be reused by a newer frame)
        self._cache: tuple[WorldModel, ObstacleSet, dict[str, bool]] | None = None
        self._without: dict[str, tuple[ObstacleSet, ObstacleSet, dict[str, bool]]] = {}  # per carrying arm
        self._carried: dict[str, frozenset[str]] = {}  # arm → the labels it carries (kept on each change)
        self.version = 0  # counts changes of the set of objects (the shared world republishes on them)

    def register(self, label: str, body: str, dims_m: np.ndarray, dynamic: bool, world: WorldModel,
                 safety_radius_m: float | None = None, carried_by: str | None = None) -> RegisteredObject:
        """``carried_by``: the arm holding the body (a mockup on the UR5's flange): every other arm
        avoids it, that arm does not (its own payload would stand in its way from the start)."""
        if label in self.objects:
            raise ObjectError(409, f"object {label!r} is already registered; DELETE it first")
        state = world.bodies.get(body)
        if state is None:
            raise ObjectError(404, f"no tracked body {body!r} (tracked: {', '.join(sorted(world.bodies)) or 'none'})")
        if not state.valid:
            raise ObjectError(409, f"body {body!r} is not tracked right now (lost or invalid): register it when seen")
        is_hand = label == self.hand_label
        radius = safety_radius_m if safety_radius_m is not None else (self.hand_radius if is_hand else None)
        obstacle = Obstacle.register(label, body, state.position, state.rotation, dims_m, dynamic or is_hand,
                                     is_hand, radius, self.margin)
        fixed = None if obstacle.dynamic else obstacle.place(state.position, state.rotation)
        registered = RegisteredObject(obstacle, fixed, carried_by=carried_by)
        if fixed is not None:
            registered.fixed_input = box_input(label, fixed.center, fixed.rotation, fixed.half_extents)
        elif not is_hand:
            registered.box = coal.Box(*(2.0 * obstacle.half_extents).tolist())
        self.objects[label] = registered
        self._changed()
        return registered

    def replace_static(self, world: WorldModel) -> list[str]:
        """Place the static objects again where their bodies are in ``world`` (after a new
        ``T_O^G``: they were fixed in the old {G}). Returns the labels whose body was not seen and
        which therefore keep their old placement."""
        stale = []
        for label, obj in self.objects.items():
            if obj.fixed is None:
                continue
            state = world.bodies.get(obj.obstacle.body)
            if state is None or not state.valid:
                stale.append(label)
                continue
            obj.fixed = obj.obstacle.place(state.position, state.rotation)
            obj.fixed_input = box_input(label, obj.fixed.center, obj.fixed.rotation, obj.fixed.half_extents)
        self._cache = None
        self.version += 1
        return stale

    def remove(self, label: str) -> RegisteredObject:
        try:
            removed = self.objects.pop(label)
        except KeyError:
            raise ObjectError(404, f"unknown object {label!r}") from None
        self._changed()
        return removed

    def _changed(self) -> None:
        """The set of objects changed: the per-frame inputs are rebuilt, the carried ones re-listed."""
        self._cache = None
        self.version += 1
        carried: dict[str, set[str]] = {}
        for label, o in self.objects.items():
            if o.carried_by is not None:
                carried.setdefault(o.carried_by, set()).add(label)
        self._carried = {arm: frozenset(labels) for arm, labels in carried.items()}

    def inputs(self, world: WorldModel, arm: str | None = None) -> tuple[ObstacleSet, dict[str, bool]]:
        """Planner inputs for every object at this world frame, and which of them are lost; for
        ``arm``, without what it carries."""
        obstacles, lost = self._all_inputs(world)
        carried = self._carried.get(arm) if arm is not None else None
        if not carried:
            return obstacles, lost
        cached = self._without.get(arm)  # type: ignore[arg-type]
        if cached is None or cached[0] is not obstacles:
            kept = ObstacleSet([o for o in obstacles.inputs if o.name not in carried])
            cached = self._without[arm] = (obstacles, kept, {k: v for k, v in lost.items() if k not in carried})  # type: ignore[index]
        return cached[1], cached[2]

    def _all_inputs(self, world: WorldModel) -> tuple[ObstacleSet, dict[str, bool]]:
        if self._cache is not None and self._cache[0] is world:
            return self._cache[1], self._cache[2]
        inputs: list[ObstacleInput] = []
        lost: dict[str, bool] = {}
        for label, obj in self.objects.items():
            if obj.fixed_input is not None:
                inputs.append(obj.fixed_input)
                lost[label] = False
                continue
            try:
                placed, is_lost, velocity = obj.placed(world)
            except KeyError:
                continue
            lost[label] = is_lost
            if placed.is_hand:
                inputs.append(sphere_input(label, placed.sphere_center, placed.sphere_radius, velocity, is_hand=True))
            else:
                assert obj.box is not None
                shape = Shape(obj.box, pin.SE3(placed.rotation, placed.center))
                inputs.append(ObstacleInput(label, shape, placed.center, placed.z_max, velocity,
                                            float(np.linalg.norm(placed.half_extents))))
        obstacles = ObstacleSet(inputs)
        self._cache = (world, obstacles, lost)
        return obstacles, lost

    def records(self, world: WorldModel) -> list[ObstacleRecord]:
        """Every object at this world frame in numbers, for the arm processes' shared world
        (armm_server/arms/shm.py turns each back into the same input as :meth:`inputs`)."""
        out: list[ObstacleRecord] = []
        for label, obj in self.objects.items():
            try:
                placed, is_lost, velocity = obj.placed(world)
            except KeyError:
                continue
            if placed.is_hand:
                out.append(ObstacleRecord(label, True, True, is_lost, placed.sphere_center, np.eye(3),
                                          np.array([placed.sphere_radius, 0.0, 0.0]), velocity, obj.carried_by))
            else:
                out.append(ObstacleRecord(label, False, False, is_lost, placed.center, placed.rotation,
                                          placed.half_extents, velocity, obj.carried_by))
        return out

    def describe(self, label: str, world: WorldModel) -> dict:
        obj = self.objects[label]
        try:
            placed, lost, velocity = obj.placed(world)
        except KeyError:
            placed, lost, velocity = None, True, np.zeros(3)
        o = obj.obstacle
        out = {"label": label, "body": o.body, "kind": "dynamic" if o.dynamic else "static", "is_hand": o.is_hand,
               "dims_mm": (2e3 * o.half_extents).round(3).tolist(), "lost": lost,
               "velocity_mm_s": (velocity * 1e3).round(2).tolist(), "carried_by": obj.carried_by}
        if placed is not None:
            out["obb_vertices_mm"] = (placed.vertices() * 1e3).round(3).tolist()
            out["sphere"] = {"center_mm": (placed.sphere_center * 1e3).round(3).tolist(),
                             "radius_mm": round(placed.sphere_radius * 1e3, 3)}
        return out
