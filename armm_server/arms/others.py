"""The other arm's parts as obstacles of this arm's step — one construction for both shapes of the
daemon: in process (the other arm's own collision model) and across processes (its replica, placed
from the shared-memory block the other arm's process writes).

The inputs are built once and refreshed in place when that arm has placed its parts from a newer
robot state (its ``centers`` array is replaced, never written, by every placement); their geometry
is the part itself, so its pose is always the latest placement.
"""

from __future__ import annotations

from planner.avoidance import ObstacleInput, ObstacleSet
from planner.distance import ArmCollisionModel


class OtherArmParts:
    def __init__(self, name: str, model: ArmCollisionModel) -> None:
        self.name = name
        self.model = model
        inputs = [ObstacleInput(f"{name}:{part.name}", part, model.centers[i], 0.0, model.velocities[i],
                                part.bound_radius, group=name) for i, part in enumerate(model.parts)]
        self.obstacles = ObstacleSet(inputs, model.centers, model.bound_radii)
        self._centers = None

    def current(self, honours_rows: bool) -> ObstacleSet:
        model = self.model
        parts = self.obstacles
        if self._centers is not model.centers:
            centers, velocities = model.centers, model.velocities
            tops = (centers[:, 2] + model.bound_radii).tolist()
            for i, o in enumerate(parts.inputs):
                o.centroid = centers[i]
                o.velocity = velocities[i]
                o.z_max = tops[i]
            parts.centers = centers
            self._centers = centers
        for o in parts.inputs:
            o.reciprocal = honours_rows
        return parts
