"""One contract for every tracker driver: the mock (fed at 120 Hz by the test), the in-process
simulated tracker, and the NatNet driver over UDP to the NatNet simulator, by unicast and by
multicast. Each places a body in its room, then reads it back as the daemon would."""

from __future__ import annotations

import asyncio
import contextlib
import itertools

import numpy as np
import pytest

from drivers.base import BodySample, DriverContext, LinkState, TrackerDriver
from drivers.config import NatNetTrackerDriverConfig, SimTrackerDriverConfig
from drivers.mock import MockTracker
from drivers.natnet.driver import NatNetTrackerDriver
from planner.se3 import matrix_to_rotvec, rotvec_to_matrix
from simulators.embedded import EmbeddedSimulation, SimTrackerDriver
from simulators.tracker import NatNetSimulator
from tests.conftest import cancel_tasks

ROTVEC = np.array([0.2, -0.1, 0.4])
HOSTS = (f"127.0.0.{k}" for k in itertools.count(60))
PORTS = itertools.count(1710, 2)


class Room:
    """The bodies the backend's tracker sees: name → (position m, rotation)."""

    def __init__(self) -> None:
        self.bodies: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.sim: EmbeddedSimulation | None = None

    def place(self, name: str, position: np.ndarray) -> None:
        if self.sim is not None:
            with contextlib.suppress(KeyError):
                self.sim.remove_body(name)
            self.sim.add_body(name, position, ROTVEC)
        self.bodies[name] = (np.asarray(position, dtype=float), rotvec_to_matrix(ROTVEC))

    def measure(self, t: float) -> tuple[BodySample, ...]:
        return tuple(BodySample(n, p.copy(), R, True, 1e-4) for n, (p, R) in self.bodies.items())


async def _feed(driver: MockTracker, room: Room) -> None:
    t = 0.0
    while True:
        driver.push_frame(list(room.measure(t)), t)
        t += 1 / 120
        await asyncio.sleep(1 / 120)


@contextlib.asynccontextmanager
async def backend(kind: str):
    room = Room()
    tasks: list[asyncio.Task] = []
    driver: TrackerDriver
    if kind == "mock":
        driver = MockTracker()
        tasks.append(asyncio.create_task(_feed(driver, room)))
    elif kind == "sim":
        room.sim = EmbeddedSimulation()
        driver = SimTrackerDriver(SimTrackerDriverConfig(kind="sim", noise_mm=0.1), DriverContext(room.sim))
        tasks.append(asyncio.create_task(room.sim.run()))
    else:
        host, data_port = next(HOSTS), next(PORTS)
        group = "239.255.42.99" if kind == "natnet-multicast" else None
        server = NatNetSimulator(room.measure, host, data_port - 1, data_port, multicast_group=group)
        await server.start()
        tasks.append(asyncio.create_task(server.tick_forever()))
        driver = NatNetTrackerDriver(NatNetTrackerDriverConfig(
            kind="natnet", server=host, command_port=data_port - 1, data_port=data_port,
            multicast=group is not None, multicast_group=group or "239.255.42.99"))
    room.place("UR10", np.array([0.1, 0.2, 0.3]))
    await driver.connect()
    try:
        yield driver, room
    finally:
        await driver.close()
        await cancel_tasks(tasks)


KINDS = pytest.mark.parametrize("kind", ["mock", "sim", "natnet", "natnet-multicast"])


async def frame_with(driver: TrackerDriver, name: str, near: np.ndarray, tolerance: float = 2e-3,
                     timeout: float = 3.0) -> BodySample:
    """The first body ``name`` within ``tolerance`` of ``near`` (a moved body shows within a few frames)."""
    async with asyncio.timeout(timeout):
        while True:
            frame = await driver.next_frame()
            for body in frame.bodies:
                if body.name == name and np.linalg.norm(body.position - near) < tolerance:
                    return body


@KINDS
async def test_connects_and_reports_a_placed_body_with_its_pose(kind: str) -> None:
    async with backend(kind) as (driver, _):
        assert driver.link.state == LinkState.CONNECTED
        body = await frame_with(driver, "UR10", np.array([0.1, 0.2, 0.3]))
        assert body.valid
        np.testing.assert_allclose(body.rotation @ body.rotation.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(body.rotation) == pytest.approx(1.0, abs=1e-6)
        assert np.linalg.norm(matrix_to_rotvec(body.rotation) - ROTVEC) < np.radians(0.5)
        assert 0.0 <= body.mean_error < 1e-3


@KINDS
async def test_frames_are_new_each_read_with_rising_numbers_and_device_time_at_the_rate(kind: str) -> None:
    async with backend(kind) as (driver, _):
        frames = [await asyncio.wait_for(driver.next_frame(), 1.0) for _ in range(30)]
        numbers = [f.frame_number for f in frames]
        assert all(b > a for a, b in itertools.pairwise(numbers)), numbers
        assert all(b.device_time_s > a.device_time_s for a, b in itertools.pairwise(frames))
        assert all(b.arrival_ns >= a.arrival_ns for a, b in itertools.pairwise(frames))
        per_frame = (frames[-1].device_time_s - frames[0].device_time_s) / (numbers[-1] - numbers[0])
        assert per_frame == pytest.approx(1 / driver.rate_hz, rel=0.5)
        assert driver.link.received >= 30
        assert getattr(driver, "stale_frames", 0) == 0  # no frame delivered twice (multicast and unicast)


@KINDS
async def test_a_moved_body_and_a_new_one_show_in_later_frames(kind: str) -> None:
    async with backend(kind) as (driver, room):
        await frame_with(driver, "UR10", np.array([0.1, 0.2, 0.3]))
        room.place("UR10", np.array([-0.2, 0.0, 0.5]))
        room.place("OBS", np.array([0.4, 0.4, 0.2]))
        await frame_with(driver, "UR10", np.array([-0.2, 0.0, 0.5]))
        await frame_with(driver, "OBS", np.array([0.4, 0.4, 0.2]))


@KINDS
async def test_close_marks_the_link_disconnected(kind: str) -> None:
    async with backend(kind) as (driver, _):
        await asyncio.wait_for(driver.next_frame(), 1.0)
    assert driver.link.state == LinkState.DISCONNECTED
