"""The other arm's parts as obstacle rows of this arm's step — one construction for both shapes of
the daemon: in process (from the other arm's own last step) and across processes (from the
shared-memory block the other arm's process writes).

The rows are built once from the other arm's part shapes (a capsule per link housing, its tool)
and refreshed in place from each new placement: rotation, centre, velocity, top, and whether that
arm keeps its damper rows against this one (then the two share the approach allowance).
"""

from __future__ import annotations

import numpy as np

from planner.cycle import BOUND, BOX, CAPSULE, CENTER, CYLINDER, KIND, RECIPROCAL, ROTATION, ROW, SIZE, VELOCITY, Z_MAX
from planner.distance import ArmCollisionModel

from ..arm import Surroundings
from .shm import ArmGeometryReader

# the columns of a row that take a placement's 12 values (rotation row-major, then the centre)
_PLACEMENT = slice(ROTATION.start, CENTER.stop)
assert CENTER.start == ROTATION.stop


class OtherArmParts:
    def __init__(self, name: str, model: ArmCollisionModel) -> None:
        self.name = name
        self.names = tuple(f"{name}:{part.name}" for part in model.parts)
        rows = np.zeros((len(model.parts), ROW))
        for i, part in enumerate(model.parts):
            geometry = part.geometry
            if part.radius > 0.0:
                rows[i, KIND], rows[i, SIZE] = CAPSULE, (part.radius, part.half_length, 0.0)
            elif hasattr(geometry, "halfSide"):
                rows[i, KIND], rows[i, SIZE] = BOX, np.asarray(geometry.halfSide, dtype=float)
            else:
                rows[i, KIND], rows[i, SIZE] = CYLINDER, (float(geometry.radius), float(geometry.halfLength), 0.0)
            rows[i, BOUND] = part.bound_radius
        self.rows = rows
        self._bounds = rows[:, BOUND].copy()
        self._reciprocal = False

    def seen_by(self, around: Surroundings, placements: np.ndarray, velocities: np.ndarray, honours_rows: bool,
                stamp_ns: int) -> None:
        """This arm's parts in another arm's surroundings, placed from its robot state of ``stamp_ns``."""
        around.others = self.update(placements, velocities, honours_rows)
        around.other_names, around.other = self.names, self.name
        around.other_stamp_ns, around.other_honours_rows = stamp_ns, honours_rows

    def read_by(self, around: Surroundings, reader: ArmGeometryReader) -> bool:
        """... as its process last published them; False (``around`` unchanged) when it has not
        placed them (yet, or since its process ended)."""
        if not reader.read():
            return False
        values = reader.values
        self.seen_by(around, values[:, 0:12], values[:, 12:15], reader.honours_rows, reader.stamp_ns)
        return True

    def update(self, placements: np.ndarray, velocities: np.ndarray, honours_rows: bool) -> np.ndarray:
        """The rows at a new placement (``placements``: parts × 12, rotation row-major and centre)."""
        rows = self.rows
        rows[:, _PLACEMENT] = placements  # (a row's centre and rotation sit side by side, as in a placement)
        rows[:, VELOCITY] = velocities
        np.add(placements[:, 11], self._bounds, out=rows[:, Z_MAX])
        if honours_rows != self._reciprocal:
            rows[:, RECIPROCAL] = 1.0 if honours_rows else 0.0
            self._reciprocal = honours_rows
        return rows
