"""What each recorded topic holds, and how a payload becomes a message.

Our own topics are JSON with a JSON schema (Foxglove and Lichtblick read them as they are; any
MCAP reader decodes them). Poses are also written as Foxglove's well-known messages —
``foxglove.FrameTransforms`` on ``/tf`` (every tracked body, each arm's TCP and the catheter
tip, in the frame ``world`` = {G}) and ``foxglove.SceneUpdate`` on ``/scene`` (the arms as the
planner's capsules and tools, the registered obstacles' boxes and safety spheres, the hand, the
coil) — in protobuf from the ``foxglove-sdk`` package, so a file opens in Foxglove with a 3D
view and no setup. Units: our topics as their field names say; Foxglove's in metres.

The encoders run on the recording's writer thread, never on the event loop or an arm's loop.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import numpy as np

from planner.magnetics import rotation_between
from planner.se3 import matrix_to_quat_wxyz

from ..arms.cycles import FLOAT_SLICES, INT_FIELDS, state_name
from .mcap_file import Topic, json_topic

ROOM = "world"  # Foxglove's frame for {G}

GROUPS = ("tracker", "arms", "scene", "catheter", "events", "commands")


def _quat_xyzw(R: np.ndarray) -> list[float]:
    w, x, y, z = matrix_to_quat_wxyz(R)
    return [float(x), float(y), float(z), float(w)]


# ---- the tracker ------------------------------------------------------------------------------------

def tracker_frame_payload(frame: Any) -> dict:
    """A tracker frame as the tracker sent it, in {O}: what the ``replay`` driver plays back."""
    return {"frame_number": frame.frame_number, "device_time_s": frame.device_time_s, "arrival_ns": frame.arrival_ns,
            "bodies": [{"name": b.name, "valid": bool(b.valid), "position_m": np.asarray(b.position).tolist(),
                        "rotation": np.asarray(b.rotation).reshape(9).tolist(), "mean_error_m": float(b.mean_error)}
                       for b in frame.bodies]}


def world_payload(world: Any) -> dict:
    return {"stamp_ns": world.stamp_ns, "frame_number": world.frame_number, "device_time_s": world.device_time_s,
            "bodies": [{"name": b.name, "valid": b.valid, "lost": b.lost, "position_m": b.position.tolist(),
                        "quat_xyzw": _quat_xyzw(b.rotation), "velocity_m_s": b.velocity.tolist(),
                        "mean_error_m": b.mean_error} for b in world.bodies.values()]}


TRACKER_SCHEMA = {"type": "object", "title": "armm.TrackerFrame", "description": "A tracker frame in {O} (m)",
                  "properties": {"frame_number": {"type": "integer"}, "device_time_s": {"type": "number"},
                                 "arrival_ns": {"type": "integer"},
                                 "bodies": {"type": "array", "items": {"type": "object", "properties": {
                                     "name": {"type": "string"}, "valid": {"type": "boolean"},
                                     "position_m": {"type": "array", "items": {"type": "number"}},
                                     "rotation": {"type": "array", "items": {"type": "number"},
                                                  "description": "3×3, row-major"},
                                     "mean_error_m": {"type": "number"}}}}}}
WORLD_SCHEMA = {"type": "object", "title": "armm.World", "description": "The tracked bodies in {G} (m)"}

TRACKER = json_topic("/tracker/frames", "armm.TrackerFrame", TRACKER_SCHEMA, tracker_frame_payload)
WORLD = json_topic("/world", "armm.World", WORLD_SCHEMA, world_payload)


# ---- each arm's cycles -------------------------------------------------------------------------------

def cycle_payload(row: tuple[list[int], list[float]]) -> dict:
    """One control cycle from the ring (armm_server/arms/cycles.py), by field name."""
    ints, floats = row
    out: dict[str, Any] = dict(zip(INT_FIELDS, ints, strict=True))
    out["state"] = state_name(out["state"])
    out["tracking"] = bool(out["tracking"])
    out["qp_ok"] = bool(out["qp_ok"])
    out["reached"] = bool(out["reached"])
    for name, sl in FLOAT_SLICES.items():
        values = floats[sl]
        values = [None if v != v else v for v in values]  # NaN (no planner step this cycle) → null
        out[name] = values[0] if sl.stop - sl.start == 1 else values
    return out


@functools.cache
def cycles_topic(arm: str) -> Topic:
    return json_topic(f"/arms/{arm}/cycles", "armm.ArmCycle",
                      {"type": "object", "title": "armm.ArmCycle",
                       "description": "One robot state, the command answered to it and the planner's terms"},
                      cycle_payload)


def planner_world_payload(payload: tuple[int, list]) -> dict:
    """The objects as each arm's step saw them (arms/shm.py's records): what an offline re-run of
    the planner rebuilds its obstacles from (services/rerun.py), exactly (JSON keeps every float)."""
    stamp_ns, records = payload
    return {"stamp_ns": stamp_ns, "objects": [
        {"name": r.name, "is_sphere": r.is_sphere, "is_hand": r.is_hand, "lost": r.lost,
         "center_m": np.asarray(r.center, dtype=float).tolist(),
         "rotation": np.asarray(r.rotation, dtype=float).reshape(9).tolist(),
         "half_extents_m": np.asarray(r.half_extents, dtype=float).tolist(),
         "velocity_m_s": np.asarray(r.velocity, dtype=float).tolist(), "carried_by": r.carried_by}
        for r in records]}


PLANNER_WORLD = json_topic("/planner/world", "armm.PlannerWorld",
                           {"type": "object", "title": "armm.PlannerWorld",
                            "description": "The objects as every arm's step sees them, at each change ({G}, m); "
                                           "a sphere's half_extents_m is (radius, 0, 0)"},
                           planner_world_payload)


# ---- the catheter, events, commands -------------------------------------------------------------------

CATHETER = json_topic("/catheter", "armm.Catheter", {"type": "object", "title": "armm.Catheter",
                                                      "description": "GET /api/v1/catheter, sampled"})
EVENTS = json_topic("/events", "armm.Event", {"type": "object", "title": "armm.Event"})
COMMANDS = json_topic("/commands", "armm.Command", {"type": "object", "title": "armm.Command",
                                                    "description": "An API request and its answer (the audit row)"})


# ---- Foxglove's well-known messages -------------------------------------------------------------------

@functools.cache
def _foxglove() -> Any:
    import foxglove.messages as fm  # 50 MB of native code: loaded when a recording first needs it

    return fm


def _protobuf_topic(name: str, message: str, build: Any) -> Topic:
    schema = getattr(_foxglove(), message).get_schema()
    return Topic(name, schema.name, schema.encoding, bytes(schema.data), "protobuf",
                 lambda payload: build(*payload).encode())


@functools.cache
def tf_topic() -> Topic:
    """Payload: (wall time ns, {child frame: 4×4 in {G}, m})."""
    return _protobuf_topic("/tf", "FrameTransforms", frame_transforms)


@functools.cache
def scene_topic() -> Topic:
    """Payload: (wall time ns, a telemetry frame)."""
    return _protobuf_topic("/scene", "SceneUpdate", scene_update)


def _timestamp(wall_ns: int) -> Any:
    return _foxglove().Timestamp(sec=wall_ns // 1_000_000_000, nsec=wall_ns % 1_000_000_000)


def _pose(position_m, quat_xyzw) -> Any:
    fm = _foxglove()
    return fm.Pose(position=fm.Vector3(x=float(position_m[0]), y=float(position_m[1]), z=float(position_m[2])),
                   orientation=fm.Quaternion(x=quat_xyzw[0], y=quat_xyzw[1], z=quat_xyzw[2], w=quat_xyzw[3]))


def frame_transforms(wall_ns: int, poses: Mapping[str, np.ndarray]) -> Any:
    """``poses``: child frame → 4×4 in {G} (m)."""
    fm = _foxglove()
    stamp = _timestamp(wall_ns)
    return fm.FrameTransforms(transforms=[
        fm.FrameTransform(timestamp=stamp, parent_frame_id=ROOM, child_frame_id=child,
                          translation=fm.Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                          rotation=fm.Quaternion(**dict(zip("xyzw", _quat_xyzw(T[:3, :3]), strict=True))))
        for child, T in poses.items()])


_COLOURS = {"ur10": (1.0, 0.62, 0.26), "ur5": (0.33, 0.63, 1.0)}


def _colour(rgb: tuple[float, float, float], a: float) -> Any:
    return _foxglove().Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def _cylinder(centre: Any, quat: list[float], radius: float, length: float, colour: Any) -> Any:
    fm = _foxglove()
    return fm.CylinderPrimitive(pose=_pose(centre, quat), size=fm.Vector3(x=2 * radius, y=2 * radius, z=length),
                                bottom_scale=1.0, top_scale=1.0, color=colour)


def _sphere(centre: Any, radius: float, colour: Any) -> Any:
    fm = _foxglove()
    size = fm.Vector3(x=2 * radius, y=2 * radius, z=2 * radius)
    return fm.SpherePrimitive(pose=_pose(centre, [0, 0, 0, 1]), size=size, color=colour)


def _segment_pose(a: np.ndarray, b: np.ndarray, along: tuple[float, float, float] = (0.0, 0.0, 1.0)
                  ) -> tuple[list[float], list[float], float]:
    """Centre, the rotation taking ``along`` (a cylinder's z; an arrow's x) to a→b (xyzw), the length."""
    d = b - a
    length = float(np.linalg.norm(d))
    centre = ((a + b) / 2).tolist()
    if length < 1e-9:
        return centre, [0.0, 0.0, 0.0, 1.0], 0.0
    return centre, _quat_xyzw(rotation_between(np.array(along), d)), length


def scene_update(wall_ns: int, frame: Mapping[str, Any]) -> Any:
    """A telemetry frame's geometry (mm there) as Foxglove entities (m): per arm its capsules
    (a cylinder and two spheres each) and its tool; per object its box and safety sphere (the
    hand's red); the coil from the deflection plan."""
    fm = _foxglove()
    stamp = _timestamp(wall_ns)
    entities = []
    for arm in frame.get("arms", []):
        rgb = _COLOURS.get(arm["name"], (0.8, 0.84, 0.9))
        cylinders, spheres, cubes = [], [], []
        for part in arm.get("parts") or []:
            if part["kind"] == "capsule":
                a, b = np.array(part["a_mm"]) / 1e3, np.array(part["b_mm"]) / 1e3
                r = part["radius_mm"] / 1e3
                centre, quat, length = _segment_pose(a, b)
                cylinders.append(_cylinder(centre, quat, r, length, _colour(rgb, 0.85)))
                for end in (a, b):
                    spheres.append(_sphere(end, r, _colour(rgb, 0.85)))
            else:
                R = np.array(part["rotation"])
                quat = _quat_xyzw(R)
                centre = np.array(part["center_mm"]) / 1e3
                if part["kind"] == "cylinder":
                    r, length = part["size_mm"][0] / 1e3, part["size_mm"][1] / 1e3
                    cylinders.append(_cylinder(centre, quat, r, length, _colour(rgb, 0.9)))
                else:
                    sx, sy, sz = (v / 1e3 for v in part["size_mm"])
                    cubes.append(fm.CubePrimitive(pose=_pose(centre, quat), size=fm.Vector3(x=sx, y=sy, z=sz),
                                                  color=_colour(rgb, 0.9)))
        entities.append(fm.SceneEntity(timestamp=stamp, frame_id=ROOM, id=f"arm/{arm['name']}",
                                       cylinders=cylinders, spheres=spheres, cubes=cubes))
    for obj in (frame.get("world") or {}).get("objects", []):
        if not obj.get("obb_vertices_mm"):
            continue
        rgb = (1.0, 0.42, 0.42) if obj.get("is_hand") else (1.0, 0.79, 0.34)
        vertices = np.array(obj["obb_vertices_mm"]) / 1e3
        centre = vertices.mean(axis=0)
        lines = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=2.0, scale_invariant=True,
                                 points=[fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                                         for p in _box_edges(vertices, np.array(obj["dims_mm"]) / 1e3)],
                                 color=_colour(rgb, 1.0))
        sphere = obj["sphere"]
        r = sphere["radius_mm"] / 1e3
        entities.append(fm.SceneEntity(
            timestamp=stamp, frame_id=ROOM, id=f"object/{obj['label']}", lines=[lines],
            spheres=[_sphere(np.array(sphere["center_mm"]) / 1e3, r, _colour(rgb, 0.15))],
            texts=[fm.TextPrimitive(pose=_pose(centre + np.array([0, 0, r + 0.03]), [0, 0, 0, 1]), billboard=True,
                                    font_size=14.0, scale_invariant=True, color=_colour(rgb, 1.0), text=obj["label"])]))
    plan = (frame.get("catheter") or {}).get("plan")
    if plan:
        coil = np.array(plan["coil"]["position_mm"]) / 1e3
        axis = np.array(plan["coil"]["axis"])
        centre, quat, _ = _segment_pose(coil - 0.12 * axis, coil)
        tip = np.array(plan["tip_mm"]) / 1e3
        entities.append(fm.SceneEntity(
            timestamp=stamp, frame_id=ROOM, id="coil",
            cylinders=[_cylinder(centre, quat, 0.045, 0.12, _colour((0.88, 0.66, 0.37), 0.6))],
            arrows=[fm.ArrowPrimitive(pose=_pose(tip, _segment_pose(tip, tip + np.array(plan["tip_direction"]),
                                                                    along=(1.0, 0.0, 0.0))[1]),
                                      shaft_length=0.04, shaft_diameter=0.003, head_length=0.012, head_diameter=0.008,
                                      color=_colour((0.48, 0.93, 0.62), 1.0))]))
    return fm.SceneUpdate(entities=entities)


def _box_edges(vertices: np.ndarray, dims: np.ndarray) -> list[np.ndarray]:
    sides = np.maximum(dims, 1e-9)
    out = []
    for i in range(8):
        for j in range(i + 1, 8):
            d = float(np.linalg.norm(vertices[i] - vertices[j]))
            if np.any(np.abs(d - sides) <= 1e-3 * sides + 1e-6):
                out += [vertices[i], vertices[j]]
    return out


def group_topics(group: str, arms: list[str]) -> list[Topic]:
    """The topics of one of :data:`GROUPS` (what a recording or the live server is asked for)."""
    if group == "tracker":
        return [TRACKER, WORLD, tf_topic()]
    if group == "arms":
        return [*(cycles_topic(arm) for arm in arms), PLANNER_WORLD]
    return {"scene": [scene_topic()], "catheter": [CATHETER], "events": [EVENTS], "commands": [COMMANDS]}[group]
