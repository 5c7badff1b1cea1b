"""One contract for every arm driver: the mock (fed by a loop that integrates its commands), the
in-process simulated arm, and the UR driver over RTDE to the UR simulator on loopback."""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np
import pytest

from drivers.base import ArmDriver, ArmSpec, DriverContext, LinkState
from drivers.config import SimArmDriverConfig, URArmDriverConfig
from drivers.mock import MockArm
from drivers.ur.driver import URArmDriver
from simulators.embedded import EmbeddedSimulation, SimArmDriver
from simulators.ur import URSimulator
from simulators.ur_controller import URControllerModel
from tests.conftest import cancel_tasks

Q0 = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
EYE = tuple(tuple(row) for row in np.eye(4))
SPEC = ArmSpec("ur10", "ur10", 500.0, tuple(Q0), EYE, EYE, (3.0,) * 6)


async def _integrate(driver: MockArm) -> None:
    """The mock's counterpart: a 500 Hz controller that ramps to the last command."""
    q, qd, t = Q0.copy(), np.zeros(6), 0.0
    while True:
        if driver.commands:
            command = driver.commands[-1]
            step = command.acceleration * 0.002
            qd = qd + np.clip(command.qd - qd, -step, step)
        q = q + qd * 0.002
        t += 0.002
        driver.push_sample(q, qd, t)
        await asyncio.sleep(0.002)


@contextlib.asynccontextmanager
async def backend(kind: str):
    tasks: list[asyncio.Task] = []
    driver: ArmDriver
    if kind == "mock":
        driver = MockArm(SPEC)
        await driver.connect()
        tasks.append(asyncio.create_task(_integrate(driver)))
    elif kind == "sim":
        sim = EmbeddedSimulation()
        driver = SimArmDriver(SPEC, SimArmDriverConfig(kind="sim", watchdog_s=10.0), DriverContext(sim))
        tasks.append(asyncio.create_task(sim.run()))
        await driver.connect()
    else:
        server = URSimulator(URControllerModel("ur10", Q0.copy(), 500.0, watchdog_s=1e9), "127.0.0.21")
        tasks.append(asyncio.create_task(server.run()))
        while not server._servers:
            await asyncio.sleep(0.01)
        driver = URArmDriver(SPEC, URArmDriverConfig(kind="ur", host="127.0.0.21"))
        await driver.connect()
    try:
        yield driver
    finally:
        await driver.close()
        await cancel_tasks(tasks)


KINDS = pytest.mark.parametrize("kind", ["mock", "sim", "ur"])


@KINDS
async def test_states_come_at_the_controller_rate_with_rising_stamps(kind: str) -> None:
    async with backend(kind) as driver:
        assert driver.link.state == LinkState.CONNECTED
        first = await asyncio.wait_for(driver.next_sample(), 1.0)
        previous = first
        for _ in range(100):
            sample = await asyncio.wait_for(driver.next_sample(), 1.0)
            assert sample.device_time_s > previous.device_time_s and sample.arrival_ns > previous.arrival_ns
            assert sample.q.shape == (6,) and sample.qd.shape == (6,)
            previous = sample
        # 100 states of a 500 Hz controller span 0.2 s of its clock (more if states were skipped)
        assert previous.device_time_s - first.device_time_s >= 0.2 - 1e-6
        np.testing.assert_allclose(first.q, Q0, atol=1e-9)


@KINDS
async def test_speedj_ramps_to_the_commanded_velocity_and_stop_brings_it_to_zero(kind: str) -> None:
    async with backend(kind) as driver:
        target = np.array([0.3, -0.2, 0.0, 0.0, 0.1, 0.0])
        sample = None
        for _ in range(150):  # 0.3 s: the ramp at 2 rad/s² takes 0.15 s
            sample = await asyncio.wait_for(driver.next_sample(), 1.0)
            driver.command_velocity(target, 2.0)
        assert sample is not None
        np.testing.assert_allclose(sample.qd, target, atol=1e-6)
        assert sample.q[0] > Q0[0] + 0.02
        for _ in range(150):
            sample = await asyncio.wait_for(driver.next_sample(), 1.0)
            driver.stop(4.0)
        np.testing.assert_allclose(sample.qd, 0.0, atol=1e-9)
        assert driver.link.sent >= 300
