"""The simulated catheter's tip: where the CID's feed has pushed it along the phantom's vessel.

The catheter runs from the CID through an introducer into the phantom's silicone tube (the
vessel of simulators/ultrasound.py's :class:`~simulators.ultrasound.Phantom`, along its x from the
block's −x face). The CID's servo (simulators/cid.py) turns its wheel: the inserted length is the
servo's travel since the simulation began times the wheel's radius, as the driver counts it. Once
the length passes ``entry_mm`` the tip is in the tube, ``length − entry_mm`` along it; the tip is
the magnet, ``tip_length_mm`` long, its centre half that behind the end. Inside the tube the
catheter follows it: the coil's field does not bend it there (the magnetic steering of the
arterial mockup is experiment 1's model, not this one). Out past the tube's far end it stops at
the end (the block's +x face is closed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .ultrasound import Phantom, Tip
from .world import SimWorld

TICKS_PER_REV = 4096


@dataclass(frozen=True)
class VesselCatheter:
    phantom_body: str = "PHANTOM"
    gear_radius_mm: float = 10.0
    entry_mm: float = 20.0  # inserted length at which the tip reaches the tube's mouth
    tip_length_mm: float = 5.0
    tip_radius_mm: float = 1.0

    def length_mm(self, ticks: float) -> float:
        return ticks / TICKS_PER_REV * 2.0 * math.pi * self.gear_radius_mm

    def tip(self, world: SimWorld, phantom: Phantom, ticks: float, t: float) -> Tip | None:
        """The tip in {G} at simulation time ``t`` with the servo at ``ticks``; None before it
        reaches the tube or without the phantom in the room."""
        body = world.bodies.get(self.phantom_body)
        along = self.length_mm(ticks) - self.entry_mm - 0.5 * self.tip_length_mm
        if body is None or along < 0.0:
            return None
        sx = phantom.size_mm[0]
        along = min(along, sx - 0.5 * self.tip_length_mm)
        y, z = phantom.tube_center_mm
        centre = np.array([-0.5 * sx + along, y, z]) * 1e-3
        position, R = world.pose_of(body, t)
        return Tip(position + R @ centre, R[:, 0].copy(), self.tip_length_mm, self.tip_radius_mm)
