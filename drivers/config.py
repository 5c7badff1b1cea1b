"""Configuration models of each driver kind; the daemon's config unions them by ``kind``.

They live beside the drivers (not in the daemon) so that the simulators, which may not import the
daemon, can read their own settings.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MockDriverConfig(_Strict):
    """An inert test double: the test sets what it reads and asserts what it was sent."""

    kind: Literal["mock"]


class SimArmDriverConfig(_Strict):
    """The arm of the embedded simulation (the kinematic UR controller model, in process)."""

    kind: Literal["sim"]
    watchdog_s: PositiveFloat = Field(0.1, description="stop when no command came for this long")
    clock: Literal["loop", "thread"] = Field(
        "loop",
        description="tick the controller model on the event loop (every state is answered in time; the "
        "loop's 1 ms timer granularity jitters the period) or in a thread of its own (an exact period, "
        "but the thread competes with the daemon for the GIL and states get skipped)",
    )


class URArmDriverConfig(_Strict):
    """A Universal Robots controller over RTDE (30004), its secondary interface (30002) for the
    control program, and its dashboard server (29999). Ports are UR's; change them only for a
    simulator or a port forward."""

    kind: Literal["ur"]
    host: str = Field(..., description="the controller's address (a simulated arm: 127.0.0.x of its own)")
    rtde_port: int = Field(30004, ge=1, le=65535)
    secondary_port: int = Field(30002, ge=1, le=65535)
    dashboard_port: int = Field(29999, ge=1, le=65535)
    frequency_hz: PositiveFloat | None = Field(
        None, description="RTDE output rate; default the controller's own (125 Hz CB3, 500 Hz e-Series)")
    watchdog_hz: PositiveFloat = Field(
        10.0, description="the controller stops the program if commands arrive less often than this")
    power_up: bool = Field(True, description="power on and release the brakes at connect if needed")
    timeout_s: PositiveFloat = Field(2.0, description="for each setup request and reply")
    reconnect_min_s: PositiveFloat = Field(0.2, description="first wait before a reconnect attempt")
    reconnect_max_s: PositiveFloat = Field(5.0, description="cap of the doubling wait between attempts")


class NatNetTrackerDriverConfig(_Strict):
    """An OptiTrack Motive server over NatNet (UDP): unicast by default, multicast by config."""

    kind: Literal["natnet"]
    server: str = Field(..., description="Motive's address (the simulated tracker: 127.0.0.4)")
    local_ip: str = Field("127.0.0.1", description="this machine's address on the tracker's network")
    command_port: int = Field(1510, ge=1, le=65535)
    data_port: int = Field(1511, ge=1, le=65535)
    multicast: bool = False
    multicast_group: str = "239.255.42.99"
    natnet_version: Literal["3.0", "3.1", "4.0", "4.1", "4.2"] = "4.1"
    rate_hz: PositiveFloat = Field(120.0, description="the cameras' frame rate (nominal)")
    keepalive_s: PositiveFloat = 1.0
    lost_after_s: PositiveFloat = Field(0.5, description="no frame for this long: the link is lost")
    timeout_s: PositiveFloat = 2.0


class SimTrackerDriverConfig(_Strict):
    """The simple embedded tracker: ground truth plus Gaussian noise."""

    kind: Literal["sim"]
    rate_hz: PositiveFloat = 120.0
    noise_mm: NonNegativeFloat = Field(0.1, description="σ of the position noise per axis")
    noise_deg: NonNegativeFloat = Field(0.05, description="σ of the orientation noise")
    seed: int = 0


class ReplayTrackerDriverConfig(_Strict):
    """A recording's tracker frames played back (drivers/replay.py): a lab run rerun on simulated arms."""

    kind: Literal["replay"]
    file: str = Field(..., description="an MCAP recording of the daemon (its /tracker/frames topic)")
    speed: PositiveFloat = Field(1.0, le=100.0, description="× the recorded timing")
    loop: bool = Field(False, description="start again at the end (else the link is lost there)")
    start_s: NonNegativeFloat = Field(0.0, description="skip this much of the recording")
    rate_hz: PositiveFloat = Field(120.0, description="the recorded tracker's frame rate (nominal)")


class Cia402AmplifierDriverConfig(_Strict):
    """A CiA 402 drive (Copley XEL class) in a torque/current mode, over CANopen or EtherCAT."""

    kind: Literal["cia402"]
    transport: Literal["canopen", "ethercat"] = "canopen"
    interface: str = Field("virtual", description="python-can interface: virtual, socketcan, udp_multicast, …")
    channel: str = Field("armm-coil", description="python-can channel (socketcan: can0)")
    bitrate: int | None = Field(None, description="CAN bitrate where the interface needs one")
    port: int | None = Field(None, ge=1, le=65535, description="udp_multicast: the bus's UDP port (None: python-can's "
                             "43113); two simulated rooms on one host need a port each")
    node_id: int = Field(1, ge=1, le=127)
    ifname: str = Field("eth0", description="EtherCAT: the network interface of the master")
    slave_position: int = Field(0, ge=0)
    mode: Literal["cst", "pt"] = Field("cst", description="cyclic synchronous torque, or profile torque")
    cycle_hz: PositiveFloat = Field(100.0, description="rate of the driver thread's exchange with the drive")
    slew_a_s: PositiveFloat = Field(10.0, description="the current ramps at most this fast, both ways")
    current_limit_a: PositiveFloat = Field(15.0, description="the driver refuses setpoints above this")
    enable_timeout_s: PositiveFloat = 2.0


class SimAmplifierDriverConfig(_Strict):
    """The embedded coil amplifier: an R-L coil under a rate-limited current loop."""

    kind: Literal["sim"]
    resistance_ohm: PositiveFloat = 3.4
    inductance_h: PositiveFloat = 0.15
    slew_a_s: PositiveFloat = Field(10.0, description="ramp rate of the current setpoint")


class DynamixelCIDDriverConfig(_Strict):
    """The CID's MX-64(2.0) servo on a serial line (Dynamixel Protocol 2.0, extended position)."""

    kind: Literal["dynamixel"]
    port: str = Field(..., description="serial device (a USB2Dynamixel: /dev/ttyUSB0; simulated: a pty link)")
    baudrate: int = Field(57600, description="the servo's configured rate (57600 is the factory default)")
    servo_id: int = Field(1, ge=0, le=252)
    gear_radius_mm: PositiveFloat = Field(10.0, description="radius of the wheel that feeds the catheter")
    poll_hz: PositiveFloat = Field(20.0, description="rate of the driver thread's reads")


class SimCIDDriverConfig(_Strict):
    """The embedded catheter insertion device: a servo that integrates its commanded speed."""

    kind: Literal["sim"]
    max_speed_mm_s: PositiveFloat = 20.0


class OpenIGTLinkImageDriverConfig(_Strict):
    """A scanner's B-mode frames as OpenIGTLink IMAGE messages, from PLUS (or the simulated scanner)."""

    kind: Literal["openigtlink"]
    host: str = Field(..., description="the IMAGE server's address (PLUS; the simulated scanner: 127.0.0.8)")
    port: int = Field(18944, ge=1, le=65535, description="PLUS's default OpenIGTLink port")
    device: str = Field("Image", min_length=1, max_length=20, description="the IMAGE messages' device name")
    lost_after_s: PositiveFloat = Field(1.0, description="no frame for this long: the link is lost")
    max_frame_bytes: int = Field(16 << 20, ge=1 << 10, description="a message larger than this drops the link")
    reconnect_s: PositiveFloat = Field(0.5, description="first wait before a reconnection (doubles up to 5 s)")
