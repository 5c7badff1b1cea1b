"""One contract per device kind, run against its mock, its in-process simulated driver and its real
driver over the real transport to its simulator: the coil amplifier (CiA 402 over CANopen on the
virtual bus) and the catheter insertion device (Dynamixel 2.0 on a pty)."""

from __future__ import annotations

import asyncio
import contextlib
import itertools

import pytest

from drivers.base import LinkState
from drivers.cia402.driver import Cia402AmplifierDriver
from drivers.config import (
    Cia402AmplifierDriverConfig,
    DynamixelCIDDriverConfig,
    SimAmplifierDriverConfig,
    SimCIDDriverConfig,
)
from drivers.dynamixel.driver import DynamixelCIDDriver
from drivers.mock import MockAmplifier, MockInsertionDevice
from simulators.amplifier import CoilDriveSimulator
from simulators.cid import MX64Simulator
from simulators.embedded import SimAmplifierDriver, SimInsertionDevice

NAMES = (f"contract-{k}" for k in itertools.count())


@contextlib.asynccontextmanager
async def amplifier(kind: str):
    simulator = None
    if kind == "mock":
        driver = MockAmplifier()
    elif kind == "sim":
        driver = SimAmplifierDriver(SimAmplifierDriverConfig(kind="sim"))
    else:
        channel = next(NAMES)
        simulator = CoilDriveSimulator(channel=channel)
        simulator.start()
        driver = Cia402AmplifierDriver(Cia402AmplifierDriverConfig(kind="cia402", channel=channel))
    await driver.connect()
    try:
        yield driver
    finally:
        if simulator is not None:
            simulator.stop()


@contextlib.asynccontextmanager
async def insertion_device(kind: str, tmp_path):
    simulator = None
    if kind == "mock":
        driver = MockInsertionDevice()
    elif kind == "sim":
        driver = SimInsertionDevice(SimCIDDriverConfig(kind="sim", max_speed_mm_s=20.0))
    else:
        link = str(tmp_path / next(NAMES))
        simulator = MX64Simulator(1, link)
        simulator.start()
        driver = DynamixelCIDDriver(DynamixelCIDDriverConfig(kind="dynamixel", port=link))
    await driver.connect()
    try:
        yield driver
    finally:
        if simulator is not None:
            simulator.stop()


async def eventually(predicate, timeout: float = 5.0) -> None:
    deadline = asyncio.get_running_loop().time() + timeout
    while not predicate():
        assert asyncio.get_running_loop().time() < deadline
        await asyncio.sleep(0.01)


@pytest.mark.parametrize("kind", ["mock", "sim", "cia402"])
async def test_amplifier_contract(kind: str) -> None:
    async with amplifier(kind) as driver:
        assert driver.link.state == LinkState.CONNECTED
        driver.set_current(2.0)
        await eventually(lambda: abs(driver.status().current_a - 2.0) < 0.02)
        assert driver.status().target_current_a == pytest.approx(2.0) and driver.status().fault is None
        driver.ramp_to_zero()
        await eventually(lambda: abs(driver.status().current_a) < 0.02)
        assert driver.status().target_current_a == 0.0
        driver.set_current(1.0)
        await eventually(lambda: driver.status().current_a > 0.98)
        await driver.close()
        assert driver.link.state == LinkState.DISCONNECTED
        # closing ramps to 0 A and returns once the coil carries it (test_cia402_protocol: never a step)
        assert driver.status().target_current_a == 0.0
        assert abs(driver.status().current_a) < 0.05


@pytest.mark.parametrize("kind", ["mock", "sim", "dynamixel"])
async def test_insertion_device_contract(kind: str, tmp_path) -> None:
    async with insertion_device(kind, tmp_path) as driver:
        assert driver.link.state == LinkState.CONNECTED
        assert driver.status().length_m == pytest.approx(0.0, abs=1e-9)
        driver.move_to(0.012, 0.010)
        await eventually(lambda: abs(driver.status().length_m - 0.012) < 0.1e-3 and not driver.status().moving)
        assert driver.status().target_length_m == pytest.approx(0.012) and driver.status().fault is None
        driver.stop()
        await asyncio.sleep(0.1)
        assert not driver.status().moving
        driver.reboot()  # no fault to clear: it holds still where it is, the length unchanged
        await asyncio.sleep(0.3)
        assert driver.status().fault is None and not driver.status().moving
        assert driver.status().length_m == pytest.approx(0.012, abs=0.1e-3)
        await driver.close()
        assert driver.link.state == LinkState.DISCONNECTED
