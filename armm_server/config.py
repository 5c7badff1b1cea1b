"""config.yaml as pydantic models, one discriminated union per device kind (docs/architecture.md).

Values come from, in order of precedence: keyword arguments, ``ARMM_*`` environment variables
(nested keys joined by ``__``, e.g. ``ARMM_TELEMETRY__RATE_HZ=10``), then the YAML file.
A bad file fails at start with :class:`ConfigError`, whose message names every offending key.
Units are in the key names wherever they are not SI.
"""

from __future__ import annotations

import contextvars
import json
import re
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    YamlConfigSettingsSource,
)

from drivers.config import (
    Cia402AmplifierDriverConfig,
    DynamixelCIDDriverConfig,
    MockDriverConfig,
    NatNetTrackerDriverConfig,
    OpenIGTLinkImageDriverConfig,
    ReplayTrackerDriverConfig,
    SimAmplifierDriverConfig,
    SimArmDriverConfig,
    SimCIDDriverConfig,
    SimTrackerDriverConfig,
    URArmDriverConfig,
)
from planner.kinematics import UR_MODELS

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]
Vec6 = tuple[Finite, Finite, Finite, Finite, Finite, Finite]
PositiveVec6 = tuple[Positive, Positive, Positive, Positive, Positive, Positive]

ArmDriverConfig = Annotated[MockDriverConfig | SimArmDriverConfig | URArmDriverConfig, Field(discriminator="kind")]
TrackerDriverConfig = Annotated[MockDriverConfig | SimTrackerDriverConfig | NatNetTrackerDriverConfig
                                | ReplayTrackerDriverConfig,
                                Field(discriminator="kind")]
AmplifierDriverConfig = Annotated[MockDriverConfig | SimAmplifierDriverConfig | Cia402AmplifierDriverConfig,
                                  Field(discriminator="kind")]
CIDDriverConfig = Annotated[MockDriverConfig | SimCIDDriverConfig | DynamixelCIDDriverConfig,
                            Field(discriminator="kind")]
UltrasoundDriverConfig = Annotated[MockDriverConfig | OpenIGTLinkImageDriverConfig, Field(discriminator="kind")]

# The UR joint-velocity bounds (docs/algorithms.md: joint velocities): ±1.05 rad/s on joints 1–3, ±1.57 on 4–6.
UR_JOINT_VELOCITY_LIMITS = (1.05, 1.05, 1.05, 1.57, 1.57, 1.57)


class ConfigError(Exception):
    """A configuration that cannot run; the message names each offending key."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PoseConfig(_Section):
    position_mm: Vec3 = (0.0, 0.0, 0.0)
    rotvec_rad: Vec3 = (0.0, 0.0, 0.0)


class ToolConfig(_Section):
    """The TCP in the flange frame: the coil's face centre, or the transducer's contact point."""

    kind: Literal["coil", "us_probe", "calibration", "none"] = "none"
    offset_mm: Vec3 = (0.0, 0.0, 0.0)
    rotvec_rad: Vec3 = (0.0, 0.0, 0.0)
    body: str | None = Field(None, description="name of the tracked rigid body on the tool")
    radius_mm: Positive = Field(60.0, description="coil: radius of its cylinder (length = offset z)")
    size_mm: tuple[Positive, Positive, Positive] = Field(
        (60.0, 100.0, 120.0), description="US probe: its box (x, y, z); z hangs from the flange")


class ArmConfig(_Section):
    model: Literal["ur5", "ur10"]
    base: PoseConfig = PoseConfig()
    control_rate_hz: Literal[125, 500] = Field(500, description="125 for CB3, 500 for e-Series")
    joint_velocity_limits_rad_s: PositiveVec6 = UR_JOINT_VELOCITY_LIMITS
    joint_acceleration_limits_rad_s2: PositiveVec6 = (3.0,) * 6
    stop_acceleration_rad_s2: Positive = Field(4.0, description="deceleration of standby and estop")
    joint_lower_limits_rad: Vec6 = (-2 * np.pi,) * 6
    joint_upper_limits_rad: Vec6 = (2 * np.pi,) * 6
    initial_q_rad: Vec6 = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
    tool: ToolConfig = ToolConfig()
    driver: ArmDriverConfig

    @model_validator(mode="after")
    def _within_hardware(self) -> ArmConfig:
        hardware = UR_MODELS[self.model].max_joint_speed
        for i, (limit, top) in enumerate(zip(self.joint_velocity_limits_rad_s, hardware, strict=True)):
            if limit > top + 1e-9:
                raise ValueError(f"joint_velocity_limits_rad_s[{i}] = {limit} exceeds the {self.model}'s "
                                 f"hardware limit {top:.3f} rad/s")
        for i, (lo, hi) in enumerate(zip(self.joint_lower_limits_rad, self.joint_upper_limits_rad, strict=True)):
            if not -2 * np.pi - 1e-9 <= lo < hi <= 2 * np.pi + 1e-9:
                raise ValueError(f"joint limits of joint {i + 1} must satisfy −2π ≤ lower < upper ≤ 2π")
            if not lo <= self.initial_q_rad[i] <= hi:
                raise ValueError(f"initial_q_rad[{i}] is outside the joint limits [{lo}, {hi}]")
        return self


class PlannerConfig(_Section):
    """Free-space control (docs/algorithms.md: the potential field; joint velocities). Symbols of eq. 5 in
    parentheses."""

    attraction_speed_mm_s: Positive = Field(250.0, description="K_a of eq. 5b")
    goal_radius_mm: Positive = Field(50.0, description="r_g of eq. 5b")
    orientation_gain_1_s: Positive = Field(2.0, description="K_ω")
    max_tcp_speed_mm_s: Positive = Field(250.0, description="TCP linear speed limit")
    max_angular_speed_rad_s: Positive = 1.0
    reached_tolerance_mm: Positive = 1.0
    reached_tolerance_deg: Positive = 0.5
    leave_reached_mm: Positive = Field(5.0, description="a reached arm pushed this far off its target moves again")
    stall_time_s: Positive = Field(3.0, description="no progress for this long reports 'stalled'")
    stall_progress_mm: Positive = 1.0
    singular_value_threshold: Positive = Field(0.04, description="σ₀: damping starts below it")
    max_damping: Positive = Field(0.04, description="λ_max of the damped least squares")
    critical_radius_mm: Positive = Field(300.0, description="r_c: obstacles nearer repel the TCP (eq. 5c)")
    repulsion_normal_mm_s: Positive = Field(100.0, description="K_n of eq. 5c")
    repulsion_tangent_mm_s: Positive = Field(200.0, description="K_t of eq. 5c / Algorithm 2b")
    inner_margin_mm: Positive = Field(30.0, description="r1: no approach inside it")
    outer_margin_mm: Positive = Field(50.0, description="r2: full approach speed beyond it")
    damper_range_mm: Positive = Field(100.0, description="pairs nearer than this get a QP row")
    max_approach_speed_mm_s: Positive = Field(100.0, description="approach speed allowed at s(d) = 1")
    recovery_speed_mm_s: Positive = Field(20.0, description="separation speed demanded inside r1")
    qp_solver: Literal["daqp", "osqp"] = Field(
        "daqp", description="collision QP solver: daqp (exact active set, the default) or osqp (ADMM)")
    distance_backend: Literal["coal", "fcl"] = Field(
        "coal", description="signed distances: coal (GJK/EPA, the default) or fcl (python-fcl; depths of contacts "
                            "computed, see planner/distance.py)")
    backend: Literal["compiled", "python"] = Field(
        "compiled", description="the arm's step: compiled (C++, coal and DAQP: the default) or python (the reference "
                              "implementation, with either distance backend and either QP solver)")

    @model_validator(mode="after")
    def _margins(self) -> PlannerConfig:
        if not self.inner_margin_mm < self.outer_margin_mm <= self.damper_range_mm:
            raise ValueError("need inner_margin_mm < outer_margin_mm ≤ damper_range_mm")
        if self.backend == "compiled" and (self.qp_solver != "daqp" or self.distance_backend != "coal"):
            raise ValueError(f"backend compiled runs coal and DAQP: qp_solver {self.qp_solver!r} and distance_backend "
                             f"{self.distance_backend!r} need backend: python")
        return self


class HandConfig(_Section):
    """The clinician's hand and the speed-and-separation figure behind emergency standby (docs/algorithms.md: standby
    and the clinician's hand)."""

    label: str = Field("HAND", description="object label whose sphere triggers emergency standby")
    radius_mm: Positive = Field(100.0, description="sphere about the hand's centre marker")
    human_speed_mm_s: Positive = Field(2000.0, description="ISO 13855 K below 0.5 m")
    human_speed_far_mm_s: Positive = Field(1600.0, description="ISO 13855 K beyond 0.5 m")
    stopping_time_s: Positive = Field(0.3, description="T_s: the arm's stopping time")
    intrusion_mm: Finite = Field(100.0, ge=0, description="C: reach past the sensed sphere")
    tracking_uncertainty_mm: Finite = Field(7.0, ge=0, description="Z_d")
    robot_uncertainty_mm: Finite = Field(5.0, ge=0, description="Z_r")
    hysteresis_mm: Finite = Field(50.0, ge=0, description="clear beyond trigger + this to resume")
    clear_time_s: Finite = Field(1.0, ge=0, description="the hand must stay clear this long")
    resume: Literal["auto", "explicit"] = "auto"

class WorkspaceConfig(_Section):
    """The arms' shared workspace: a hemisphere of radius 1300 mm on the floor of {G} (docs/algorithms.md: frames, units
    and conventions)."""

    center_mm: Vec3 = (0.0, 0.0, 0.0)
    radius_mm: Positive = 1300.0
    floor_z_mm: Finite = Field(0.0, description="targets below this height are refused")


def _reference_points() -> list[tuple[float, float, float]]:
    """20 points spread through the UR10's side of the workspace (mm, {G}): a 3 × 3 × 2 grid and
    two between its layers, so the fit is well conditioned in every direction."""
    grid = [(x, y, z) for z in (300.0, 450.0) for x in (-450.0, -350.0, -250.0) for y in (-250.0, 0.0, 250.0)]
    return [*grid, (-350.0, -125.0, 375.0), (-350.0, 125.0, 375.0)]


class RegistrationConfig(_Section):
    """Workspace registration ``T_O^G`` (docs/algorithms.md: registration and objects): acceptance limits, persistence,
    the automatic run."""

    store: str | None = Field(None, description="file the accepted T_O^G is kept in across restarts (none: not kept)")
    max_rms_mm: Positive = Field(1.0, description="refuse a fit whose RMS residual (FRE) exceeds this")
    min_pairs: int = Field(4, ge=3, le=200, description="fewest pairs accepted: one more than a fit needs, so a "
                                                       "bad pair shows in the leave-one-out error")
    max_loo_mm: Positive = Field(2.0, description="refuse a fit whose leave-one-out error exceeds this")
    min_spread_mm: Positive = Field(10.0, description="refuse points closer than this (RMS) to a line")
    arm: str = Field("ur10", description="the arm that carries the calibration tool")
    body: str = Field("UR10", description="the calibration tool's tracked body (origin pivot-calibrated on the TCP)")
    tool_rotvec_rad: Vec3 = Field((np.pi, 0.0, 0.0), description="the tool's orientation at every point")
    reference_points_mm: list[Vec3] = Field(default_factory=_reference_points, min_length=3, max_length=200)
    speed_mm_s: Positive = Field(150.0, description="TCP speed between points")
    settle_s: NonNegative = Field(0.3, description="wait at each point before sampling")
    samples: int = Field(12, ge=1, le=1200, description="tracker frames averaged at each point")
    timeout_per_point_s: Positive = 30.0


class TrackingConfig(_Section):
    driver: TrackerDriverConfig
    registration: RegistrationConfig = RegistrationConfig()
    lost_after_s: Positive = Field(0.05, description="a body unseen this long is 'lost' (6 frames at 120 Hz)")
    velocity_window: int = Field(5, ge=2, le=60, description="frames in the constant-velocity fit")
    tracker_to_global: list[list[Finite]] = Field(
        default_factory=lambda: np.eye(4).tolist(), description="T_O^G, until a registration replaces it"
    )
    camera_rig_file: str | None = Field(
        None, description="the cameras the console draws: a rig file (drivers/natnet/rig.py's format, in {G}); "
                          "unset: the simulated tracker's rig when it is simulated by its cameras, else none")

    @field_validator("tracker_to_global")
    @classmethod
    def _rigid(cls, value: list[list[float]]) -> list[list[float]]:
        return _check_rigid(value)

    @field_validator("camera_rig_file")
    @classmethod
    def _rig_readable(cls, value: str | None) -> str | None:
        if value is not None:
            from drivers.natnet.rig import read_rig

            if not Path(value).is_file():
                raise ValueError(f"camera_rig_file {value!r} does not exist")
            read_rig(value)  # a ValueError naming the camera at fault
        return value


def _check_rigid(value: list[list[float]]) -> list[list[float]]:
    T = np.asarray(value, dtype=float)
    if T.shape != (4, 4):
        raise ValueError("must be a 4×4 matrix")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError("must be a rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)")
    return value


class CoilConfig(_Section):
    driver: AmplifierDriverConfig
    current_limit_a: Positive = Field(6.0, description="software limit (docs/algorithms.md: magnetic actuation)")
    hard_limit_a: Positive = Field(15.0, le=15.0, description="never above 15 A")

    @model_validator(mode="after")
    def _ordered(self) -> CoilConfig:
        if self.current_limit_a > self.hard_limit_a:
            raise ValueError(f"current_limit_a {self.current_limit_a} exceeds hard_limit_a {self.hard_limit_a}")
        return self


class CIDConfig(_Section):
    driver: CIDDriverConfig
    max_speed_mm_s: Positive = 10.0
    max_length_mm: Positive = 500.0


def _resolve(path: str) -> Path:
    """A data file named in the config: as given (absolute, or from the working directory), else
    one shipped with the package (``data/…``: the field map, in the wheel beside this module)."""
    p = Path(path).expanduser()
    if p.is_absolute() or p.exists():
        return p
    return Path(__file__).resolve().parent / p


def resolve_data_file(path: str) -> Path:
    return _resolve(path)


class FieldMapConfig(_Section):
    """The coil's current-to-field map at 1 A on its xz plane (docs/algorithms.md: magnetic actuation) and how it is
    fitted."""

    file: str = Field("data/coil_field_map_1A.csv", description="CSV: x_mm, z_mm, bx_mT, by_mT, bz_mT (z ≥ face)")
    representation: Literal["multipole", "poly_u", "poly"] = Field(
        "multipole", description="multipole: axisymmetric expansion in 1/r (harmonic); poly_u: 5th-order polynomial "
                                 "in (ρ, 1/(z+z0)); poly: raw polynomial in (ρ, z), as the paper")
    order: int = Field(7, ge=1, le=12)
    center_mm: Finite = Field(-60.0, lt=0, description="multipole origin / poly_u offset on the axis, behind the face")
    gain: Positive = Field(1.0, description="calibration: scales the whole map")

    @field_validator("file")
    @classmethod
    def _exists(cls, value: str) -> str:
        if not _resolve(value).is_file():
            raise ValueError(f"field map {value!r} does not exist")
        return value


class CatheterConfig(_Section):
    """The magnetic catheter and where its distal segment starts (docs/algorithms.md: magnetic actuation)."""

    field_map: FieldMapConfig = FieldMapConfig()
    bending_stiffness_nm2: Positive = Field(
        6e-4, description="EI of the distal segment: calibrate per catheter (6 Fr braided; 1–6 A then spans the "
                          "branch angles of experiment 1, as the paper reports)")
    free_length_mm: Positive = Field(50.0, description="length of the segment that bends")
    magnet_moment_am2: Positive = Field(0.135, description="N45 Ø4 × 10 mm")
    magnet_length_mm: Positive = 10.0
    anchor_body: str | None = Field(None, description="tracked body carrying the segment's base (none: fixed in {G})")
    anchor_position_mm: Vec3 = Field((-300.0, -100.0, 150.0), description="the bending segment's base (body, {G})")
    base_direction: Vec3 = Field((0.0, 1.0, 0.0), description="the catheter's direction at that base")
    bending_normal: Vec3 = Field((1.0, 0.0, 0.0), description="normal of the plane it bends in (+angle: normal × base)")
    anchor_follows_insertion: bool = Field(
        False, description="the base advances along base_direction by the inserted length (anchor: at 0 mm)")
    standoff_mm: Positive = Field(30.0, description="default distance from the tip to the coil face")
    min_standoff_mm: Positive = Field(20.0, description="never closer (the map starts at 10 mm)")
    max_standoff_mm: Positive = Field(200.0, le=200.0, description="never further (x_μ ≤ 200 mm)")
    max_angle_deg: Positive = Field(90.0, le=120.0)
    field_leads_deg: list[Finite] = Field(
        default_factory=lambda: [0.0, 10.0, 20.0, 30.0, 45.0],
        description="field directions tried beyond the tip angle when no direction is given (least current wins)")
    coil_speed_mm_s: Positive = Field(150.0, description="UR10 TCP speed to the coil pose")
    reach_timeout_s: Positive = 60.0

    @model_validator(mode="after")
    def _geometry(self) -> CatheterConfig:
        base, normal = np.asarray(self.base_direction), np.asarray(self.bending_normal)
        if np.linalg.norm(base) < 1e-9 or np.linalg.norm(normal) < 1e-9:
            raise ValueError("base_direction and bending_normal must be non-zero")
        if abs(base @ normal) > 1e-6 * np.linalg.norm(base) * np.linalg.norm(normal):
            raise ValueError("bending_normal must be perpendicular to base_direction")
        if self.min_standoff_mm > self.standoff_mm or self.standoff_mm > self.max_standoff_mm:
            raise ValueError("standoff_mm must lie within [min_standoff_mm, max_standoff_mm]")
        return self


class OpenIGTLinkConfig(_Section):
    """The OpenIGTLink server (3D Slicer's OpenIGTLinkIF connects to it as a client, as to PLUS):
    a TRANSFORM for every tracked body, each arm's TCP and the catheter tip, at the tracker's
    rate, and the daemon's state as a STRING (armm_server/services/igtlink.py)."""

    enabled: bool = True
    host: str = Field("127.0.0.1", description="the address to listen on (0.0.0.0: every interface)")
    port: int = Field(18944, ge=0, le=65535, description="OpenIGTLink's registered port; 0: any free port")
    reference: str = Field("Reference", pattern=r"^[A-Za-z0-9]{1,9}$",
                           description="the frame the transforms are in ({G}): '<Tool>To<reference>'")
    state_rate_hz: float = Field(2.0, gt=0, le=30, allow_inf_nan=False, description="the state STRING's rate")
    max_clients: int = Field(8, ge=1, le=64)
    max_queued_bytes: int = Field(1 << 20, ge=4096, description="a client further behind misses frames")


class RecordingConfig(_Section):
    """MCAP recordings (API: /api/v1/recordings; armm_server/services/recording.py)."""

    directory: str = Field("~/.local/share/armm/recordings", description="where the files go")
    max_file_mb: float = Field(1024.0, ge=1, le=1e6, allow_inf_nan=False,
                               description="a file this large is finished and the next begun")
    chunk_s: float = Field(1.0, gt=0, le=60, allow_inf_nan=False,
                           description="the open chunk is written at least this often: what a crash may lose")
    chunk_bytes: int = Field(4 << 20, ge=1 << 12, le=1 << 30, description="a chunk's size before compression")
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    queue_limit: int = Field(200_000, ge=1000, description="messages waiting for the writer; beyond, dropped")
    catheter_hz: float = Field(20.0, gt=0, le=200, allow_inf_nan=False,
                               description="the catheter's sampling (and the arms' rings' draining) rate")
    scene_hz: float = Field(10.0, gt=0, le=120, allow_inf_nan=False,
                            description="the /scene topic's rate (at most the telemetry's)")
    writer_nice: int = Field(10, ge=0, le=19, description="the writer thread's niceness")
    writer_idle: bool = Field(True, description="the writer thread at SCHED_IDLE: only CPU time nothing else wants")


class FoxgloveConfig(_Section):
    """The recording's topics served live over the Foxglove WebSocket protocol (Foxglove or
    Lichtblick: *Open connection* → ``ws://host:port``; armm_server/services/foxglove_live.py).
    The protocol has no authentication: keep it on loopback, or behind a tunnel that has."""

    enabled: bool = False
    host: str = Field("127.0.0.1", description="the address to listen on (0.0.0.0: every interface)")
    port: int = Field(8765, ge=0, le=65535, description="Foxglove's default port; 0: any free port")
    topics: list[Literal["tracker", "arms", "scene", "catheter", "events", "commands"]] = Field(
        ["tracker", "arms", "scene", "catheter", "events"], min_length=1,
        description="the recording's topic groups served (the API's commands: only if asked)")
    queue_limit: int = Field(50_000, ge=100, description="messages waiting to be encoded; beyond, dropped")
    client_backlog: int = Field(1024, ge=16, le=1 << 20,
                                description="messages buffered per client; a slower client loses the oldest")
    encoder_nice: int = Field(10, ge=0, le=19, description="the encoding thread's niceness")
    encoder_idle: bool = Field(True, description="the encoding thread at SCHED_IDLE")


def _default_image_to_probe() -> list[list[float]]:
    """The simulated scanner's image (256 × 320 px over 38 × 50 mm), centred on the array, row 0 at
    the probe's face, its rows along the probe's z (the beam), its columns along the probe's x."""
    sx, sz = 38.0 / 256, 50.0 / 320
    return [[sx, 0.0, 0.0, -19.0 + 0.5 * sx], [0.0, 0.0, 1.0, 0.0], [0.0, sz, 0.0, 0.5 * sz], [0.0, 0.0, 0.0, 1.0]]


class UltrasoundDetectionConfig(_Section):
    """Finding the catheter's tip in the frames (planner/ultrasound.py): a template of its echo
    (its cross-section blurred by the scanner's point-spread function, its shadow under it),
    matched around where the tip is predicted, or in the whole frame without a prediction."""

    tip_radius_mm: Positive = Field(1.0, description="the tip's radius (the magnet's): the bright blob's size")
    axial_fwhm_mm: Positive = Field(0.35, description="the scanner's PSF, full width at half maximum, along the beam")
    lateral_fwhm_mm: Positive = Field(0.8, description="the same across the beam")
    search_mm: Positive = Field(6.0, le=100, description="how far from the predicted tip to look")
    min_score: Finite = Field(0.6, ge=-1, le=1, description="the template's correlation below which: not found")
    min_brightness: Finite = Field(230.0, ge=0, le=255, description="the echo's grey level below which: not found")


class UltrasoundConfig(_Section):
    """The ultrasound scanner on ``arm``'s probe: its frames (``driver``: OpenIGTLink IMAGE from PLUS,
    or the simulated scanner), the calibration ``image_to_probe`` (4×4, mm per pixel: pixel (u, v,
    0, 1) to the probe's frame, the arm's TCP; PLUS's ImageToProbe), the tip detection, and the
    rate the frames go to the console (armm_server/services/ultrasound.py)."""

    enabled: bool = False
    arm: str = Field("ur5", description="the arm that holds the probe: its TCP is the probe's frame")
    driver: UltrasoundDriverConfig = Field(default_factory=lambda: OpenIGTLinkImageDriverConfig(
        kind="openigtlink", host="127.0.0.8"))
    image_to_probe: list[list[Finite]] = Field(default_factory=_default_image_to_probe,
                                               description="ImageToProbe: 4×4, mm per pixel")
    detection: UltrasoundDetectionConfig = UltrasoundDetectionConfig()
    stream_rate_hz: float = Field(5.0, gt=0, le=60, allow_inf_nan=False,
                                  description="frames a second to each /ws/ultrasound client")

    @field_validator("image_to_probe")
    @classmethod
    def _four_by_four(cls, value: list[list[float]]) -> list[list[float]]:
        m = np.array(value, dtype=float)
        if m.shape != (4, 4) or not np.allclose(m[3], [0, 0, 0, 1]):
            raise ValueError("a 4×4 homogeneous matrix, last row 0 0 0 1")
        if abs(np.linalg.det(m[:3, :3])) < 1e-9:
            raise ValueError("singular: pixels would not map to distinct points")
        return value


class TelemetryConfig(_Section):
    rate_hz: float = Field(30.0, gt=0, le=120, allow_inf_nan=False)
    event_history: int = Field(500, ge=10, le=100_000)


class HealthConfig(_Section):
    max_silence_s: Positive = Field(0.5, description="a task silent this long fails /health")


_yaml_path: contextvars.ContextVar[Path | None] = contextvars.ContextVar("armm_yaml_path", default=None)


class SimulatedTrackerConfig(_Section):
    """The simulated tracker behind the NatNet driver. ``cameras`` (default): the room's camera rig
    (``rig_file``; the bundled 8 × Flex 13 layout when unset) projects every marker, hides what the
    boxes and arms occlude, adds the error model below, and reconstructs and labels the bodies as
    Motive would. ``noise``: ground truth plus Gaussian noise (no cameras, occlusion or latency)."""

    model: Literal["cameras", "noise"] = "cameras"
    rig_file: str | None = Field(None, description="camera rig YAML (cameras: name, position_m, target_m, fov)")
    centroid_noise_px: Finite = Field(0.1, ge=0, le=5, description="σ of each marker centroid, pixels")
    dropout_rate: Finite = Field(0.005, ge=0, le=1, description="chance a camera misses a marker it could see")
    ghosts_per_frame: Finite = Field(0.05, ge=0, le=50, description="mean false cross-camera matches a frame")
    calibration_position_mm: Finite = Field(0.2, ge=0, le=20, description="each camera's calibration error, σ/axis")
    calibration_rotation_deg: Finite = Field(0.01, ge=0, le=2, description="each camera's calibration error, σ/axis")
    marker_placement_mm: Finite = Field(0.3, ge=0, le=10, description="physical markers vs their template, σ per axis")
    marker_post_mm: Finite = Field(15.0, ge=0, le=100, description="height of a marker above the surface it sits on")
    latency_frames: int = Field(1, ge=0, le=12, description="frames between exposure and the frame's delivery")
    max_marker_error_mm: Positive = Field(2.0, description="a body fit with a larger mean marker error is invalid")
    noise_mm: Finite = Field(0.1, ge=0, description="model noise: σ of the position noise per axis")
    noise_deg: Finite = Field(0.05, ge=0, description="model noise: σ of the orientation noise")
    seed: int = 0

    @field_validator("rig_file")
    @classmethod
    def _rig_exists(cls, value: str | None) -> str | None:
        if value is not None and not Path(value).is_file():
            raise ValueError(f"rig_file {value!r} does not exist")
        return value


class SimulatedAmplifierConfig(_Section):
    """The simulated CiA 402 coil drive behind the cia402 driver (CANopen on python-can's virtual bus)."""

    resistance_ohm: Positive = 3.4
    inductance_h: Positive = 0.15
    rated_current_a: Positive = Field(15.0, description="0x6075: what 1000 ‰ of target torque means")
    trip_current_a: Positive = Field(16.0, description="over-current fault above this")
    continuous_current_a: Positive = Field(8.0, description="the I²t integral grows above this")
    i2t_limit_a2s: Positive = Field(200.0, description="over-temperature fault when the integral passes this")
    life_guard_s: Positive = Field(
        1.0, description="communication-loss fault (0x8130) when no controlword came for this long while enabled: "
                         "the drive's backstop for a dead master, longer than the driver's own loss detection "
                         "(two failed exchanges of up to 2 × 0.1 s)")


class SimulatedUltrasoundConfig(_Section):
    """The simulated scanner (simulators/ultrasound.py, ultrasound_server.py): B-mode frames of a gel
    phantom with a silicone tube — a body of the simulated room, ``phantom_body``, its frame at the
    block's bottom centre — seen from the probe on ``ultrasound.arm``, the catheter's tip where the
    CID has fed it along the tube."""

    rate_hz: float = Field(20.0, gt=0, le=60, allow_inf_nan=False, description="the scanner's frame rate")
    phantom_body: str = Field("PHANTOM", description="the simulated body that is the phantom")
    phantom_size_mm: Vec3 = (120.0, 80.0, 60.0)
    tube_center_mm: tuple[Finite, Finite] = Field((0.0, 40.0), description="the tube's axis (y, z) in the phantom")
    tube_inner_radius_mm: Positive = 2.5
    entry_mm: NonNegative = Field(20.0, description="inserted length at which the tip reaches the tube's mouth")
    frequency_mhz: Positive = 7.5


class SimulatedMockupConfig(_Section):
    """The catheter in experiment 1's arterial mockup (simulators/mockup.py): a body of the simulated
    room, ``body``, whose main vessel starts at ``entry_mm`` (body frame) along ``direction``, the
    catheter bending in the plane of normal ``normal``; its tip bent by the coil's true field at the
    drive's true current, fed by the simulated CID. The catheter's stiffness and magnet are
    ``catheter``'s (the daemon plans with the same catheter; the field differs: the noise-free coil)."""

    enabled: bool = True
    body: str = Field("MOCKUP", description="the simulated body that is the mockup")
    entry_mm: Vec3 = Field((-80.0, -200.0, -60.0), description="the main vessel's mouth in the body's frame")
    direction: Vec3 = Field((0.0, 1.0, 0.0), description="the main vessel's direction in the body's frame")
    normal: Vec3 = Field((0.0, 0.0, 1.0), description="the bending plane's normal in the body's frame")
    entry_length_mm: NonNegative = Field(20.0, description="inserted length at which the tip reaches the mouth")
    coil_arm: str = Field("ur10", description="the arm carrying the coil")


class SimulationConfig(_Section):
    """Simulated hardware the daemon starts with itself, behind its real drivers (the default run).

    ``ur_arms`` names arms whose driver is ``kind: ur``: the daemon serves a simulated UR controller
    (RTDE, secondary interface, dashboard) at that driver's host, a loopback address of its own.

    ``process``: where the simulators run. ``separate`` (default): in a child process the daemon
    starts, supervises and ends after its devices — a real room costs the daemon no CPU, and the
    simulated one should not either; the coil drive then needs a bus that crosses processes
    (``coil.driver.interface: udp_multicast``). ``in_daemon``: on the daemon's event loop, where a
    test can reach the models themselves; ``kind: sim`` drivers (which call their models directly)
    always run there.

    ``ur_process``: each served UR controller in a process of its own (simulators/ur_process.py),
    as a real controller is a box of its own. Beside the camera rig on one loop, two controllers
    publish ≈ 100–250 of their 500 states a second on a 2-core host; apart they publish them
    all, and the arm loops then step 500 times a second each: ≈ 0.4 of a core per arm today,
    which with the rig, the daemon and the controllers themselves saturates 2 cores. On by
    default in ``armm-sim all`` (the bench's stand-in for the lab's hardware); off in
    config.yaml for hosts of 2 cores, on for a host with 4 or more."""

    process: Literal["separate", "in_daemon"] = Field(
        "separate", description="separate: the simulators in a child process of the daemon (coil.driver on "
                                "udp_multicast); in_daemon: on the daemon's loop (always, with kind: sim drivers)")
    ur_process: bool = Field(
        False, description="each simulated UR controller in a process of its own, ticking at its full rate "
                           "(off: on the simulation's loop, beside the tracker, which delays its ticks)")
    ur_realtime_priority: int = Field(
        0, ge=0, le=99, description="SCHED_FIFO priority of each simulated UR controller process (ur_process), as "
                                    "a real controller's loop is real-time; 0: normal priority")
    nice: int = Field(
        -5, ge=-20, le=19, description="niceness of the simulation process (separate): below 0, a busy host serves the "
                                      "simulated devices first, as real ones never wait for it (needs CAP_SYS_NICE; "
                                      "refused, it runs at the daemon's and says so in the log)")
    startup_timeout_s: Positive = Field(30.0, description="every simulated server listens by then, or the start fails")
    ur_arms: list[str] = Field(default_factory=list, description="arms whose UR controllers the daemon simulates")
    tracker: SimulatedTrackerConfig | None = Field(
        None, description="serve a simulated NatNet tracker at tracking.driver.server (driver kind natnet)")
    amplifier: SimulatedAmplifierConfig | None = Field(
        None, description="simulate the coil drive on coil.driver's CAN bus (driver kind cia402, canopen)")
    cid: bool = Field(False, description="simulate the CID's servo on a pty linked at cid.driver.port (dynamixel)")
    ultrasound: SimulatedUltrasoundConfig | None = Field(
        None, description="serve the simulated scanner at ultrasound.driver's address (driver kind openigtlink)")
    mockup: SimulatedMockupConfig = Field(
        SimulatedMockupConfig(), description="the catheter in experiment 1's arterial mockup (with the coil simulated)")
    tracker_to_global: list[list[Finite]] | None = Field(
        None, description="the simulated room's true T_O^G (default: tracking.tracker_to_global, a perfect "
                          "registration); set it apart to rehearse a registration")

    @field_validator("tracker_to_global")
    @classmethod
    def _rigid_truth(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        return None if value is None else _check_rigid(value)


class RealtimeConfig(_Section):
    """Real-time scheduling of each arm's control process (docs/architecture.md: real-time scheduling)."""

    enabled: bool = Field(True, description="ask for SCHED_FIFO; refused → normal priority, reported in /ready")
    priority: int = Field(80, ge=1, le=99, description="SCHED_FIFO priority of the arm processes")
    cpus: dict[str, list[int]] = Field(default_factory=dict,
                                       description="optional CPU affinity per arm, e.g. {ur10: [1]}")
    lock_memory: bool = Field(True, description="mlockall: no page faults in the loop")
    nice: int = Field(
        -10, ge=-20, le=19, description="the arm processes' niceness where they run without SCHED_FIFO (not enabled, "
                                        "or refused): on a busy host each arm's step is served before the daemon's "
                                        "other work (needs CAP_SYS_NICE; refused → reported like SCHED_FIFO)")
    daemon_priority: int = Field(
        0, ge=0, le=98, description="with enabled: SCHED_FIFO priority of the daemon itself (its event loop and "
                                    "device threads), below the arm processes'; 0: normal priority. The world "
                                    "reaches the arms and an estop leaves through that loop (docs/architecture.md)")

    @model_validator(mode="after")
    def _daemon_below_the_arms(self) -> RealtimeConfig:
        if self.daemon_priority >= self.priority:
            raise ValueError(f"daemon_priority ({self.daemon_priority}) must be below the arm processes' priority "
                             f"({self.priority}): the daemon must never delay an arm's step")
        return self


class ControlConfig(_Section):
    """Where each arm's control loop runs."""

    arm_process: Literal["separate", "in_process"] = Field(
        "separate", description="separate: each arm with a ur driver in a control process of its own; in_process: "
                                "every arm on the daemon's event loop (mock and sim drivers always are)")
    realtime: RealtimeConfig = RealtimeConfig()
    startup_timeout_s: Positive = Field(30.0, description="an arm process not connected by then fails the start")


class AccessConfig(_Section):
    """Who may reach and command the daemon (docs/api.md, "Access")."""

    state_dir: str = Field("~/.local/state/armm", description="tokens.json, the first-start token and audit.db")
    allowed_hosts: list[str] | None = Field(
        None, description="Host header values served (a leading '*.' matches subdomains, '*' any); none: the "
                          "loopback names and the address served")
    cors_origins: list[str] = Field(default_factory=list, description="origins of other sites' pages allowed to "
                                                                       "call the API and open the telemetry socket")
    max_body_bytes: int = Field(262_144, ge=1024, le=16_777_216, description="larger request bodies get a 413")
    websocket_clients_per_token: int = Field(16, ge=1, le=10_000)
    websocket_clients_total: int = Field(256, ge=1, le=100_000)
    failed_auth_delay_s: Positive = Field(0.25, description="answer delay from the 4th failure in a minute of "
                                                            "one address, doubling each time")
    failed_auth_max_delay_s: Positive = Field(8.0)


class OperatorConfig(_Section):
    """The control lease (POST /api/v1/control)."""

    presence_timeout_s: Positive | None = Field(
        None, description="the holder must renew within this (POST /api/v1/control); when it lapses, moving arms "
                          "go to standby ('operator absent') and the coil ramps to 0. None: no presence needed")


class AuditConfig(_Section):
    """The audit log in <state dir>/audit.db."""

    retention_days: Positive | None = Field(365.0, description="rows older than this are pruned (None: kept)")
    max_mb: Positive | None = Field(1024.0, description="beyond this size the oldest tenth is pruned (None: none)")
    body_max_bytes: int = Field(16_384, ge=256, le=16_777_216, description="request bodies longer are clipped")
    lock_timeout_s: Positive = Field(
        10.0, description="how long a write waits for a lock another process holds on the log; then the "
                          "command's answer is a 503 saying it was carried out but not recorded")


class ArmmConfig(BaseSettings):
    """The whole daemon configuration (config.yaml)."""

    model_config = SettingsConfigDict(extra="forbid", frozen=True, env_prefix="ARMM_",
                                      env_nested_delimiter="__")

    arms: dict[str, ArmConfig]
    planner: PlannerConfig = PlannerConfig()
    workspace: WorkspaceConfig = WorkspaceConfig()
    tracking: TrackingConfig
    coil: CoilConfig
    cid: CIDConfig
    catheter: CatheterConfig = CatheterConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    openigtlink: OpenIGTLinkConfig = OpenIGTLinkConfig()
    recording: RecordingConfig = RecordingConfig()
    foxglove: FoxgloveConfig = FoxgloveConfig()
    ultrasound: UltrasoundConfig = UltrasoundConfig()
    health: HealthConfig = HealthConfig()
    hand: HandConfig = HandConfig()
    simulation: SimulationConfig = SimulationConfig()
    control: ControlConfig = ControlConfig()
    access: AccessConfig = AccessConfig()
    operator: OperatorConfig = OperatorConfig()
    audit: AuditConfig = AuditConfig()

    @model_validator(mode="after")
    def _simulated_arms(self) -> ArmmConfig:
        for name in self.simulation.ur_arms:
            arm = self.arms.get(name)
            if arm is None:
                raise ValueError(f"simulation.ur_arms names {name!r}, which is not an arm")
            driver = arm.driver
            if not isinstance(driver, URArmDriverConfig):
                raise ValueError(f"simulation.ur_arms: arm {name!r} needs driver kind 'ur', not {driver.kind!r}")
            if not driver.host.startswith("127."):
                raise ValueError(f"simulation.ur_arms: arm {name!r} is simulated on {driver.host}; "
                                 "a simulated controller serves a loopback address (127.x.y.z)")
        if self.simulation.tracker is not None:
            driver = self.tracking.driver
            if not isinstance(driver, NatNetTrackerDriverConfig):
                raise ValueError(f"simulation.tracker needs tracking.driver kind 'natnet', not {driver.kind!r}")
            if not driver.server.startswith("127."):
                raise ValueError(f"simulation.tracker is served on {driver.server}; a simulated tracker serves a "
                                 "loopback address (127.x.y.z)")
        if self.simulation.amplifier is not None:
            driver = self.coil.driver
            if not isinstance(driver, Cia402AmplifierDriverConfig) or driver.transport != "canopen":
                raise ValueError("simulation.amplifier needs coil.driver kind 'cia402' over canopen")
        if self.simulation.cid and not isinstance(self.cid.driver, DynamixelCIDDriverConfig):
            raise ValueError(f"simulation.cid needs cid.driver kind 'dynamixel', not {self.cid.driver.kind!r}")
        if self.simulation.ultrasound is not None:
            driver = self.ultrasound.driver
            if not isinstance(driver, OpenIGTLinkImageDriverConfig) or not driver.host.startswith("127."):
                raise ValueError("simulation.ultrasound needs ultrasound.driver kind 'openigtlink' on a loopback "
                                 "address (127.x.y.z)")
        if self.ultrasound.enabled and self.ultrasound.arm not in self.arms:
            raise ValueError(f"ultrasound.arm names {self.ultrasound.arm!r}, which is not an arm")
        hosts = [self.arms[n].driver.host for n in self.simulation.ur_arms]  # type: ignore[union-attr]
        if len(set(hosts)) != len(hosts):
            raise ValueError("simulation.ur_arms: each simulated controller needs an address of its own")
        return self

    @field_validator("arms")
    @classmethod
    def _arm_names(cls, arms: dict[str, ArmConfig]) -> dict[str, ArmConfig]:
        if not arms:
            raise ValueError("at least one arm is needed")
        for name in arms:
            if not re.fullmatch(r"[a-z][a-z0-9_]{0,31}", name):
                raise ValueError(f"arm name {name!r} must be lower-case letters, digits and _")
        return arms

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        path = _yaml_path.get()
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        if path is not None:
            sources.append(YamlConfigSettingsSource(settings_cls, yaml_file=path))
        return tuple(sources)


def _describe(error: ValidationError) -> str:
    lines = []
    for item in error.errors():
        key = ".".join(str(part) for part in item["loc"]) or "(top level)"
        lines.append(f"  {key}: {item['msg']}")
    return "\n".join(lines)


def load_config(path: str | Path | None = None, **overrides: Any) -> ArmmConfig:
    """Read and validate ``path`` (YAML). Raises :class:`ConfigError` naming each bad key."""
    file = None if path is None else Path(path)
    if file is not None and not file.is_file():
        raise ConfigError(f"configuration file {file} not found")
    token = _yaml_path.set(file)
    try:
        return ArmmConfig(**overrides)
    except ValidationError as error:
        raise ConfigError(f"invalid configuration {file or ''}:\n{_describe(error)}") from None
    finally:
        _yaml_path.reset(token)


def json_schema() -> str:
    """The JSON schema of config.yaml (published as config.schema.json and at /api/v1/config/schema)."""
    return json.dumps(ArmmConfig.model_json_schema(), indent=2)
