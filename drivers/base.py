"""The driver interfaces: one abstract class per device kind, and the samples they produce.

Every sample carries two stamps: the device's own time and ``time.monotonic_ns()`` on arrival.
Positions are SI (m, rad); tracker samples are in the tracker's frame {O}.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from .simulation import Simulation


class LinkState(StrEnum):
    DISCONNECTED = "disconnected"
    CONNECTING = "connecting"
    CONNECTED = "connected"
    LOST = "lost"
    RECONNECTING = "reconnecting"


@dataclass
class LinkHealth:
    """What a driver knows of its link; readiness and the dashboard read it."""

    state: LinkState = LinkState.DISCONNECTED
    last_error: str | None = None
    since_ns: int = field(default_factory=time.monotonic_ns)
    received: int = 0
    sent: int = 0
    skipped: int = 0  # samples overwritten by a newer one before anybody read them
    missed: int = 0  # requests that got no (or a garbled) reply in time and were asked again
    connects: int = 0  # times the link came up (the reconnects: all but the first)
    _mark: tuple | None = field(default=None, init=False, repr=False)  # for rates(): (t, received, sent, rx, tx)

    def set(self, state: LinkState, error: str | None = None) -> bool:
        """Change state; True when it actually changed (so callers log transitions only)."""
        if state == self.state and error is None:
            return False
        changed = state != self.state
        if changed and state == LinkState.CONNECTED:
            self.connects += 1
        self.state = state
        self.since_ns = time.monotonic_ns() if changed else self.since_ns
        if error is not None:
            self.last_error = error
        return changed

    def rates(self) -> tuple[float, float]:
        """(received, sent) packets per second since the previous call at least 0.5 s ago."""
        now = time.monotonic_ns()
        mark = self._mark
        if mark is None:
            self._mark = (now, self.received, self.sent, 0.0, 0.0)
            return 0.0, 0.0
        t, received, sent, rx, tx = mark
        if now - t >= 500_000_000:
            seconds = (now - t) / 1e9
            rx, tx = (self.received - received) / seconds, (self.sent - sent) / seconds
            self._mark = (now, self.received, self.sent, rx, tx)
        return rx, tx

    def as_dict(self) -> dict:
        rx, tx = self.rates()
        return {"state": str(self.state), "last_error": self.last_error,
                "since_ns": self.since_ns, "received": self.received, "sent": self.sent, "skipped": self.skipped,
                "missed": self.missed, "reconnects": max(self.connects - 1, 0),
                "received_per_s": round(rx, 1), "sent_per_s": round(tx, 1)}


@dataclass(frozen=True)
class ArmSpec:
    """What every arm driver needs to know of its arm, from the daemon's configuration."""

    name: str
    model: str  # "ur5" | "ur10"
    control_rate_hz: float
    initial_q: tuple[float, ...]
    base: tuple[tuple[float, ...], ...]  # 4×4 pose of the base in {G}
    tool: tuple[tuple[float, ...], ...]  # 4×4 pose of the TCP in the flange frame
    acceleration_limits: tuple[float, ...]  # rad/s², used by the robot's own ramp
    tool_body: str | None = None  # the tracked rigid body on the tool, if any


@dataclass(frozen=True, slots=True)
class ArmSample:
    """One state message of the robot controller (RTDE output recipe, or its simulation)."""

    q: np.ndarray
    qd: np.ndarray
    device_time_s: float
    arrival_ns: int
    protective_stop: bool = False
    speed_scaling: float = 1.0
    controllable: bool = True  # the controller executes commands (a UR: its control program runs)


class ArmDriver(ABC):
    """A 6-axis arm commanded by joint velocity (speedj) and read at its controller's rate."""

    spec: ArmSpec
    link: LinkHealth

    @abstractmethod
    async def connect(self) -> None: ...

    @abstractmethod
    async def close(self) -> None: ...

    @abstractmethod
    async def next_sample(self) -> ArmSample:
        """Wait for the controller's next state; the arm task's clock."""

    @abstractmethod
    def sample_waiting(self) -> bool:
        """A state has arrived that :meth:`next_sample` has not returned yet. A task whose wait
        timed out asks this before calling the stream silent: after a stall of the event loop the
        timeout and the state that did arrive come due together, and the timeout may run first."""

    @abstractmethod
    def command_velocity(self, qd: np.ndarray, acceleration: float) -> None:
        """speedj: ramp the joints to ``qd`` (rad/s) at ``acceleration`` (rad/s²). Never blocks."""

    @abstractmethod
    def stop(self, acceleration: float) -> None:
        """Decelerate every joint to zero at ``acceleration`` (rad/s²). Never blocks."""


@dataclass(frozen=True, slots=True)
class BodySample:
    """A rigid body as the tracker reports it, in {O}."""

    name: str
    position: np.ndarray  # m
    rotation: np.ndarray  # 3×3
    valid: bool
    mean_error: float = 0.0  # m, mean marker residual


@dataclass(frozen=True, slots=True)
class TrackerFrame:
    frame_number: int
    device_time_s: float
    arrival_ns: int
    bodies: tuple[BodySample, ...]


class TrackerDriver(ABC):
    """An optical tracker streaming rigid bodies (NatNet, or its simulation)."""

    link: LinkHealth
    rate_hz: float

    @abstractmethod
    async def connect(self) -> None: ...

    @abstractmethod
    async def close(self) -> None: ...

    @abstractmethod
    async def next_frame(self) -> TrackerFrame:
        """Wait for the next frame of data."""

    @abstractmethod
    def frame_waiting(self) -> bool:
        """A frame has arrived that :meth:`next_frame` has not returned yet (see
        :meth:`ArmDriver.sample_waiting`)."""


@dataclass(frozen=True, slots=True)
class AmplifierStatus:
    current_a: float  # measured coil current
    target_current_a: float  # the value the driver's ramp is heading to
    enabled: bool
    fault: str | None = None


class CoilAmplifierDriver(ABC):
    """The coil's current amplifier (CiA 402 in current mode, or its simulation).

    Implementations ramp the current at their slew limit: a setpoint is never a step.
    """

    link: LinkHealth

    @abstractmethod
    async def connect(self) -> None: ...

    @abstractmethod
    async def close(self) -> None:
        """Ramp the current to zero, disable, disconnect."""

    @abstractmethod
    def set_current(self, amps: float) -> None: ...

    @abstractmethod
    def ramp_to_zero(self) -> None: ...

    @abstractmethod
    def status(self) -> AmplifierStatus: ...

    def reset_fault(self) -> str | None:
        """Clear a reported fault once the drive runs again (a fault stays reported, refusing the
        coil, until someone looks at it). Returns why it cannot be cleared, or None. A driver of a
        drive that cannot fault has nothing to clear."""
        return None


@dataclass(frozen=True, slots=True)
class InsertionStatus:
    length_m: float  # measured insertion length
    target_length_m: float
    moving: bool
    fault: str | None = None


class InsertionDeviceDriver(ABC):
    """The catheter insertion device (a Dynamixel servo feeding the catheter, or its simulation)."""

    link: LinkHealth
    #: the slowest speed it moves at (m/s); a slower request is refused, never silently raised
    min_speed_m_s: float = 1e-6

    @abstractmethod
    async def connect(self) -> None: ...

    @abstractmethod
    async def close(self) -> None:
        """Stop, then disconnect."""

    @abstractmethod
    def move_to(self, length_m: float, speed_m_s: float) -> None: ...

    @abstractmethod
    def stop(self) -> None: ...

    @abstractmethod
    def status(self) -> InsertionStatus: ...

    @abstractmethod
    def reboot(self) -> None:
        """Clear a latched fault (the servo's reboot), keeping the length reference; holds still after."""


@dataclass(frozen=True, slots=True)
class UltrasoundFrame:
    image: np.ndarray  # rows × columns, uint8: the B-mode frame as the scanner shows it
    device_time_s: float  # the scanner's stamp (its clock)
    arrival_ns: int  # time.monotonic_ns() when the whole frame had arrived
    frame_number: int  # counted by the driver from its connection


class UltrasoundDriver(ABC):
    """An ultrasound scanner streaming B-mode frames (OpenIGTLink IMAGE, as PLUS serves them)."""

    link: LinkHealth

    @abstractmethod
    async def connect(self) -> None: ...

    @abstractmethod
    async def close(self) -> None: ...

    @abstractmethod
    async def next_frame(self) -> UltrasoundFrame:
        """Wait for the next frame (a reader that fell behind gets the newest)."""


class Device(Protocol):
    """What the daemon does with every device's driver: connect it, read its link, close it."""

    link: LinkHealth

    async def connect(self) -> None: ...

    async def close(self) -> None: ...


@dataclass
class DriverContext:
    """Shared resources handed to every driver factory: ``sim``, the simulated room when the
    configuration asks for one (the ``kind: sim`` drivers reach its models through it)."""

    sim: Simulation | None = None
