"""Inert test doubles of every driver: the test sets what they read and asserts what they were sent.

Nothing here moves by itself (that is what a simulator does). ``push_*`` methods feed samples to
the code under test; ``commands`` and friends record what it asked for.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from drivers.base import (
    AmplifierStatus,
    ArmDriver,
    ArmSample,
    ArmSpec,
    BodySample,
    CoilAmplifierDriver,
    DriverContext,
    InsertionDeviceDriver,
    InsertionStatus,
    LinkHealth,
    LinkState,
    TrackerDriver,
    TrackerFrame,
    UltrasoundDriver,
    UltrasoundFrame,
)
from drivers.latest import Latest, LatestReader


@dataclass(frozen=True)
class VelocityCommand:
    qd: np.ndarray
    acceleration: float
    stop: bool


class MockArm(ArmDriver):
    def __init__(self, spec: ArmSpec, config: object = None, context: DriverContext | None = None) -> None:
        self.spec = spec
        self.link = LinkHealth()
        self.commands: list[VelocityCommand] = []
        self._samples: Latest[ArmSample] = Latest()
        self._read_version = 0

    async def connect(self) -> None:
        self.link.set(LinkState.CONNECTED)

    async def close(self) -> None:
        self.link.set(LinkState.DISCONNECTED)

    def push_sample(self, q: np.ndarray, qd: np.ndarray | None = None, device_time_s: float = 0.0) -> None:
        self._samples.publish(ArmSample(np.asarray(q, dtype=float),
                                        np.zeros(6) if qd is None else np.asarray(qd, dtype=float),
                                        device_time_s, time.monotonic_ns()))

    async def next_sample(self) -> ArmSample:
        self._read_version, sample = await self._samples.wait_newer(self._read_version)
        self.link.received += 1
        return sample

    def sample_waiting(self) -> bool:
        return self._samples.version > self._read_version

    def command_velocity(self, qd: np.ndarray, acceleration: float) -> None:
        self.commands.append(VelocityCommand(np.array(qd, dtype=float), acceleration, False))
        self.link.sent += 1

    def stop(self, acceleration: float) -> None:
        self.commands.append(VelocityCommand(np.zeros(6), acceleration, True))
        self.link.sent += 1


class MockTracker(TrackerDriver):
    def __init__(self, config: object = None, context: DriverContext | None = None) -> None:
        self.link = LinkHealth()
        self.rate_hz = 120.0
        self._frames: Latest[TrackerFrame] = Latest()
        self._read_version = 0
        self._frame_number = 0

    async def connect(self) -> None:
        self.link.set(LinkState.CONNECTED)

    async def close(self) -> None:
        self.link.set(LinkState.DISCONNECTED)

    def push_frame(self, bodies: list[BodySample], device_time_s: float | None = None) -> None:
        self._frame_number += 1
        stamp = time.monotonic() if device_time_s is None else device_time_s
        self._frames.publish(TrackerFrame(self._frame_number, stamp, time.monotonic_ns(), tuple(bodies)))

    async def next_frame(self) -> TrackerFrame:
        self._read_version, frame = await self._frames.wait_newer(self._read_version)
        self.link.received += 1
        return frame

    def frame_waiting(self) -> bool:
        return self._frames.version > self._read_version


class MockUltrasound(UltrasoundDriver):
    """Frames the test pushes (``push_frame``), read as the scanner's."""

    def __init__(self, config: object = None, context: DriverContext | None = None) -> None:
        self.link = LinkHealth()
        self._frames: Latest[UltrasoundFrame] = Latest()
        self._reader = LatestReader(self._frames, self.link)
        self._frame_number = 0

    async def connect(self) -> None:
        self.link.set(LinkState.CONNECTED)

    async def close(self) -> None:
        self.link.set(LinkState.DISCONNECTED)

    def push_frame(self, image: np.ndarray, device_time_s: float | None = None) -> None:
        self._frame_number += 1
        self.link.received += 1
        stamp = time.monotonic() if device_time_s is None else device_time_s
        self._frames.publish(UltrasoundFrame(np.asarray(image, dtype=np.uint8), stamp, time.monotonic_ns(),
                                             self._frame_number))

    async def next_frame(self) -> UltrasoundFrame:
        return await self._reader.next()


class MockAmplifier(CoilAmplifierDriver):
    """Records setpoints; reports the last one as measured (no dynamics)."""

    def __init__(self, config: object = None, context: DriverContext | None = None) -> None:
        self.link = LinkHealth()
        self.setpoints: list[float] = []
        self.fault: str | None = None

    async def connect(self) -> None:
        self.link.set(LinkState.CONNECTED)

    async def close(self) -> None:
        self.ramp_to_zero()
        self.link.set(LinkState.DISCONNECTED)

    def set_current(self, amps: float) -> None:
        self.setpoints.append(float(amps))

    def ramp_to_zero(self) -> None:
        self.setpoints.append(0.0)

    def reset_fault(self) -> str | None:
        self.fault = None
        return None

    def status(self) -> AmplifierStatus:
        last = self.setpoints[-1] if self.setpoints else 0.0
        return AmplifierStatus(current_a=last, target_current_a=last, enabled=True, fault=self.fault)


class MockInsertionDevice(InsertionDeviceDriver):
    """Records moves; reports the last target as reached (no dynamics)."""

    def __init__(self, config: object = None, context: DriverContext | None = None) -> None:
        self.link = LinkHealth()
        self.moves: list[tuple[float, float]] = []
        self.stops = 0
        self.reboots = 0
        self.fault: str | None = None

    async def connect(self) -> None:
        self.link.set(LinkState.CONNECTED)

    async def close(self) -> None:
        self.stop()
        self.link.set(LinkState.DISCONNECTED)

    def move_to(self, length_m: float, speed_m_s: float) -> None:
        self.moves.append((float(length_m), float(speed_m_s)))

    def stop(self) -> None:
        self.stops += 1

    def status(self) -> InsertionStatus:
        last = self.moves[-1][0] if self.moves else 0.0
        return InsertionStatus(length_m=last, target_length_m=last, moving=False, fault=self.fault)

    def reboot(self) -> None:
        self.reboots += 1
        self.fault = None
