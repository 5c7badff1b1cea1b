"""The registered obstacles (API: /api/v1/objects; docs/algorithms.md: registration and objects, Algorithm 1).

An object is a tracked rigid body turned into an OBB (built from its corner marker towards the
origin of {G}) and a safety sphere. Static objects are fixed where their body was at registration;
dynamic ones follow their body every tracker frame. The label ``HAND`` (configurable) is the
clinician's hand: a sphere about its centre, whose proximity triggers emergency standby.

For the planner, :meth:`ObjectRegistry.rows` turns the latest WorldModel into the step's obstacle
rows once per tracker frame (cached by frame), shared by the arms' control tasks on the daemon's
loop; :meth:`ObjectRegistry.records` into the records of the arm processes' shared world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.obstacles import Obstacle, PlacedObstacle

from .arms.shm import ObstacleRecord, rows_from_records
from .tracking import WorldModel


class ObjectError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


@dataclass
class RegisteredObject:
    obstacle: Obstacle
    fixed: PlacedObstacle | None  # static objects: placed once, at registration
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
        # per arm: (the WorldModel held, so its id cannot be reused by a newer frame; the rows; names)
        self._rows: dict[str | None, tuple[WorldModel, np.ndarray, tuple[str, ...]]] = {}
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
        self._rows.clear()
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
        """The set of objects changed: the per-frame rows are rebuilt."""
        self._rows.clear()
        self.version += 1

    def rows(self, world: WorldModel, arm: str | None = None) -> tuple[np.ndarray, tuple[str, ...]]:
        """The step's obstacle rows for every object at this world frame, and their names; for
        ``arm``, without what it carries. Built once per frame and arm."""
        cached = self._rows.get(arm)
        if cached is not None and cached[0] is world:
            return cached[1], cached[2]
        rows, names = rows_from_records(self.records(world), arm)
        self._rows[arm] = (world, rows, names)
        return rows, names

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
