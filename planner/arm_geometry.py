"""Collision geometry of the UR5 and UR10: one capsule per link housing, plus the tool.

Every capsule is a segment fixed in a pinocchio joint frame (``oMi[link]``, which for link i is
DH frame {i−1} rotated by θ_i) and a radius. The segments follow the arms' real layout, not the
DH skeleton: the upper arm and forearm run offset along the parallel joint axes 2–4 by the
shoulder and elbow offsets of Universal Robots' published URDF models (UR5: 135.85 mm and
−119.7 mm; UR10: 220.941 mm and −171.9 mm; with d4 they give the wrist-1 lengths 93 mm and
114.9 mm). The radii envelop the housings of the UR5/UR10 datasheet outline drawings, rounded up
(UR5: base Ø149 mm, upper-arm tube ≈ Ø85 mm, wrists ≈ Ø90 mm; UR10: base Ø190 mm, upper-arm tube
≈ Ø120 mm): an envelope, not a mesh, so clearances reported are conservative by a few mm.

Tools, from the configuration: the coil is a cylinder along the flange z axis, the ultrasound
transducer a box hanging from the flange.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.kinematics import UR_MODELS


@dataclass(frozen=True)
class LinkCapsule:
    name: str
    link: int  # pinocchio joint index (1..6) whose frame carries the segment
    start: np.ndarray  # segment end points in that frame, m
    end: np.ndarray
    radius: float  # m


@dataclass(frozen=True)
class ToolShape:
    """The tool on the flange: a cylinder (coil) or a box (transducer), in the flange frame."""

    kind: str  # "cylinder" | "box"
    center: np.ndarray  # in the flange frame, m
    size: np.ndarray  # cylinder: (radius, length, 0); box: (x, y, z)


# (shoulder_offset, elbow_offset) of the URDF models, and the capsule radii per housing.
_LAYOUT = {
    "ur5": {"shoulder": 0.13585, "elbow": -0.1197,
            "radius": {"base": 0.080, "shoulder": 0.065, "upper_arm": 0.055, "elbow": 0.060, "forearm": 0.045,
                       "wrist_1": 0.048, "wrist_2": 0.048, "wrist_3": 0.045}},
    "ur10": {"shoulder": 0.220941, "elbow": -0.1719,
             "radius": {"base": 0.100, "shoulder": 0.085, "upper_arm": 0.070, "elbow": 0.070, "forearm": 0.055,
                        "wrist_1": 0.050, "wrist_2": 0.050, "wrist_3": 0.048}},
}


def ur_capsules(model: str) -> list[LinkCapsule]:
    """The link capsules of a UR model, in the joint frames of planner.kinematics."""
    p = UR_MODELS[model]
    lay = _LAYOUT[model]
    r = lay["radius"]
    s, e = lay["shoulder"], lay["elbow"]
    d1, a2, a3, d4, d5, d6 = p.d[0], p.a[1], p.a[2], p.d[3], p.d[4], p.d[5]

    def v(x: float, y: float, z: float) -> np.ndarray:
        return np.array([x, y, z])

    return [
        LinkCapsule("base", 1, v(0, 0, 0), v(0, 0, d1), r["base"]),
        LinkCapsule("shoulder", 2, v(0, 0, 0), v(0, 0, s), r["shoulder"]),
        LinkCapsule("upper_arm", 2, v(0, 0, s), v(a2, 0, s), r["upper_arm"]),
        LinkCapsule("elbow", 3, v(0, 0, s + e), v(0, 0, s), r["elbow"]),
        LinkCapsule("forearm", 3, v(0, 0, s + e), v(a3, 0, s + e), r["forearm"]),
        LinkCapsule("wrist_1", 4, v(0, 0, s + e), v(0, 0, d4), r["wrist_1"]),
        LinkCapsule("wrist_2", 5, v(0, 0, 0), v(0, 0, d5), r["wrist_2"]),
        LinkCapsule("wrist_3", 6, v(0, 0, 0), v(0, 0, d6), r["wrist_3"]),
    ]


def coil_tool(radius: float, length: float, standoff: float = 0.0) -> ToolShape:
    """The electromagnet: a cylinder on the flange axis, from ``standoff`` to ``standoff + length``."""
    return ToolShape("cylinder", np.array([0.0, 0.0, standoff + 0.5 * length]), np.array([radius, length, 0.0]))


def probe_tool(size: np.ndarray) -> ToolShape:
    """The ultrasound transducer: a box of ``size`` (x, y, z) hanging from the flange along its z."""
    size = np.asarray(size, dtype=float)
    return ToolShape("box", np.array([0.0, 0.0, 0.5 * size[2]]), size)
