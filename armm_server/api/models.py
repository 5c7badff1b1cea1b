"""Request bodies of the API, validated before a handler runs: finite numbers, shapes, ranges.

Numbers are strict: a JSON number, never a boolean or a numeric string (``[true, 0, 0]`` would
otherwise be the point x = 1 mm).

A failed check becomes a 422 refusal naming the field path and the constraint (errors.py); the
constraints are written so that pydantic's error carries the bound (``ctx``), which the refusal
reports as its ``limit``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator, model_validator
from pydantic_core import PydanticCustomError

from planner.registration import DegenerateError, check_spread

QUATERNION_NORM_TOLERANCE = 1e-3


def exactly(n: int) -> Callable[[object], object]:
    """A check that a vector has ``n`` numbers, before its items are checked.

    Without it a short vector fails as "item 2: Field required" and a long one as "at most 3
    items": the constraint (``n``) is then neither in one sentence nor in the refusal's ``limit``.
    """

    def check(value: object) -> object:
        if isinstance(value, list | tuple) and len(value) != n:
            raise PydanticCustomError("wrong_length", "should have exactly {limit} numbers, not {actual_length}",
                                      {"limit": n, "actual_length": len(value)})
        return value

    return check


Finite = Annotated[float, Field(allow_inf_nan=False, strict=True)]
#: ±1 km in mm (or 10⁶ rad): beyond any room, and small enough that its squares stay finite (a fit
#: over coordinates of 10¹⁴⁴ mm overflowed and took the planning worker down)
COORDINATE_LIMIT = 1e6
Coordinate = Annotated[float, Field(ge=-COORDINATE_LIMIT, le=COORDINATE_LIMIT, allow_inf_nan=False, strict=True)]
Vec3 = Annotated[tuple[Coordinate, Coordinate, Coordinate], BeforeValidator(exactly(3))]
QuatComponent = Annotated[float, Field(ge=-2.0, le=2.0, allow_inf_nan=False, strict=True)]
Quat = Annotated[tuple[QuatComponent, QuatComponent, QuatComponent, QuatComponent], BeforeValidator(exactly(4))]


class Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _null_or_array(key: str, other: str) -> dict:
    return {"required": [key], "properties": {key: {"type": "array"}, other: {"type": "null"}}}


class TargetBody(Body):
    # what _one_orientation checks, in the schema too: exactly one of the two orientations
    model_config = ConfigDict(extra="forbid", json_schema_extra={"oneOf": [
        _null_or_array("rotvec_rad", "quat_wxyz"), _null_or_array("quat_wxyz", "rotvec_rad")]})

    position_mm: Vec3
    rotvec_rad: Vec3 | None = None
    quat_wxyz: Quat | None = None
    max_speed_mm_s: Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)] | None = None

    @field_validator("quat_wxyz")
    @classmethod
    def _unit(cls, q: tuple[float, float, float, float] | None) -> tuple[float, float, float, float] | None:
        """A field check (not a whole-body one) so that the refusal names ``quat_wxyz`` as its field."""
        if q is not None:
            norm = sum(c * c for c in q) ** 0.5
            if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
                raise PydanticCustomError("unit_quaternion", "must be a unit quaternion (norm {norm}, allowed {limit})",
                                          {"norm": f"{norm:.6f}", "limit": f"1 ± {QUATERNION_NORM_TOLERANCE:g}"})
        return q

    @model_validator(mode="after")
    def _one_orientation(self) -> TargetBody:
        if (self.rotvec_rad is None) == (self.quat_wxyz is None):
            raise ValueError("give exactly one of rotvec_rad or quat_wxyz")
        return self


class MotionBody(Body):
    # what _consistent checks, in the schema too
    model_config = ConfigDict(extra="forbid", json_schema_extra={"allOf": [
        {"if": {"required": ["kind"], "properties": {"kind": {"const": "path"}}},
         "then": {"required": ["waypoints_mm"], "properties": {"waypoints_mm": {"type": "array", "minItems": 1}}}}]})

    kind: Literal["static", "sine", "path"] = "static"
    axis: Vec3 = (0.0, 0.0, 1.0)
    amplitude_mm: Annotated[float, Field(ge=0, le=500, allow_inf_nan=False, strict=True)] = 0.0
    period_s: Annotated[float, Field(gt=0.05, le=3600, allow_inf_nan=False, strict=True)] = 4.0
    waypoints_mm: list[Vec3] | None = Field(None, max_length=100)
    speed_mm_s: Annotated[float, Field(ge=0, le=2000, allow_inf_nan=False, strict=True)] = 0.0
    start_after_s: Annotated[float, Field(ge=0, le=3600, allow_inf_nan=False, strict=True)] = Field(
        0.0, description="the body holds still this long after it is placed, then moves")

    @model_validator(mode="after")
    def _consistent(self) -> MotionBody:
        if self.kind == "sine" and not any(self.axis):
            raise ValueError("axis must be a non-zero vector for a sine motion")
        if self.kind == "path" and not self.waypoints_mm:
            raise ValueError("waypoints_mm needs at least one point for a path motion")
        return self


SizeMm = Annotated[float, Field(ge=1, le=5000, allow_inf_nan=False, strict=True)]  # below 1 mm: not a solid


class BoxBody(Body):
    """A simulated body's solid: what the cameras cannot see through (body frame, mm)."""

    center_mm: Vec3 = (0.0, 0.0, 0.0)
    size_mm: Annotated[tuple[SizeMm, SizeMm, SizeMm], BeforeValidator(exactly(3))]


MARKER_SPREAD_MM = 5.0  # RMS off their best line: less, and no pose can be fitted to them


class SimBodyBody(Body):
    name: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]
    position_mm: Vec3
    rotvec_rad: Vec3 = (0.0, 0.0, 0.0)
    markers_mm: list[Vec3] | None = Field(None, min_length=3, max_length=32)
    motion: MotionBody | None = None
    box_mm: BoxBody | None = None
    carried_by: Annotated[str, Field(min_length=1, max_length=64)] | None = Field(
        None, description="an arm whose TCP holds the body: position_mm and rotvec_rad are then in the TCP's frame")

    @field_validator("markers_mm")
    @classmethod
    def _a_rigid_body(cls, markers: list[tuple[float, float, float]] | None) -> list | None:
        """At least 3 markers, not on a line: a tracker fits no pose to fewer (collinear ones were
        accepted, and the simulated tracker's next frame raised and took the simulation down)."""
        if markers is not None:
            try:
                check_spread(np.asarray(markers, dtype=float) * 1e-3, MARKER_SPREAD_MM * 1e-3)
            except DegenerateError as exc:
                raise PydanticCustomError("degenerate_markers", "{reason}: no rigid body (limit {limit} mm)",
                                          {"reason": str(exc), "limit": MARKER_SPREAD_MM}) from None
        return markers


class PairBody(Body):
    tracker_mm: Vec3
    global_mm: Vec3


class RegistrationBody(Body):
    # what _one_source checks, in the schema too: pairs, or auto: true
    model_config = ConfigDict(extra="forbid", json_schema_extra={"oneOf": [
        {"required": ["auto"], "properties": {"auto": {"const": True}, "pairs": {"type": "null"}}},
        {"required": ["pairs"], "properties": {"pairs": {"type": "array"}, "auto": {"const": False}}}]})

    pairs: list[PairBody] | None = Field(None, min_length=3, max_length=200)
    auto: Annotated[bool, Field(strict=True)] = False

    @model_validator(mode="after")
    def _one_source(self) -> RegistrationBody:
        if self.auto == (self.pairs is not None):
            raise ValueError("give either pairs (at least 3) or auto: true")
        return self


class DeflectBody(Body):
    angle_deg: Finite
    direction: Vec3 | None = None
    standoff_mm: Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)] | None = None


class RouteBody(Body):
    """Where the catheter's bending segment is (API: PUT /api/v1/catheter/route)."""

    anchor_body: Annotated[str, Field(min_length=1, max_length=64)] | None = Field(
        None, description="the tracked body the segment's base rides on (none: fixed in {G})")
    anchor_position_mm: Vec3 = Field(description="the segment's base in that body's frame (or {G}); with "
                                                 "follows_insertion, where it is at 0 mm inserted")
    base_direction: Vec3 = Field(description="the catheter's direction at the base, in the same frame")
    bending_normal: Vec3 = Field(description="the normal of the plane it bends in (+angle: normal × base)")
    follows_insertion: bool = Field(False, description="the base advances along base_direction with the insertion")


class InsertBody(Body):
    length_mm: Annotated[float, Field(ge=-2000, le=2000, allow_inf_nan=False, strict=True)]
    speed_mm_s: Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)]


class AlarmAck(Body):
    through_seq: Annotated[int, Field(ge=0, le=2**62, strict=True)] = Field(
        description="every alarm up to this event's sequence number has been seen")
