"""The CID driver (dynamixel-sdk) against the simulated MX-64(2.0) on a pseudo-terminal."""

from __future__ import annotations

import asyncio
import contextlib
import itertools

import pytest

from drivers.base import LinkState
from drivers.config import DynamixelCIDDriverConfig
from drivers.dynamixel.driver import DynamixelCIDDriver, ServoError
from simulators.cid import MX64Simulator

LINKS = (f"/tmp/armm-test-cid-{k}" for k in itertools.count())


@contextlib.asynccontextmanager
async def cid(servo_id: int = 1):
    link = next(LINKS)
    simulator = MX64Simulator(servo_id, link)
    simulator.start()
    driver = DynamixelCIDDriver(DynamixelCIDDriverConfig(kind="dynamixel", port=link, servo_id=servo_id))
    try:
        yield driver, simulator
    finally:
        await driver.close()
        simulator.stop()


async def wait(predicate, timeout: float = 5.0) -> None:
    deadline = asyncio.get_running_loop().time() + timeout
    while not predicate():
        assert asyncio.get_running_loop().time() < deadline
        await asyncio.sleep(0.02)


async def test_insert_20_mm_is_reported_as_20_mm() -> None:
    async with cid() as (driver, simulator):
        await driver.connect()
        assert driver.link.state == LinkState.CONNECTED
        assert simulator.table[11] == 4 and simulator.table[64] == 1  # extended position, torque on
        driver.move_to(0.020, 0.010)
        await wait(lambda: driver.status().moving)
        await wait(lambda: not driver.status().moving and driver.status().length_m > 0.019)
        status = driver.status()
        assert status.length_m == pytest.approx(0.020, abs=0.1e-3) and status.target_length_m == 0.020
        assert status.fault is None
        driver.move_to(0.005, 0.020)  # and back
        await wait(lambda: abs(driver.status().length_m - 0.005) < 0.1e-3 and not driver.status().moving)


async def test_an_overload_is_reported_and_the_cid_stops() -> None:
    async with cid() as (driver, simulator):
        await driver.connect()
        driver.move_to(0.050, 0.005)
        await wait(lambda: driver.status().length_m > 0.002)
        simulator.inject_overload()
        await wait(lambda: driver.status().fault is not None)
        assert "overload" in driver.status().fault
        stopped_at = simulator.length_ticks
        await asyncio.sleep(0.3)
        assert simulator.length_ticks == stopped_at  # torque off: the feed stopped
        driver.move_to(0.060, 0.005)  # refused while the fault holds: nothing is written
        await asyncio.sleep(0.2)
        assert simulator.length_ticks == stopped_at
        length = driver.status().length_m
        driver.reboot()  # the only way out: the fault clears, the length carries on, it holds still
        await wait(lambda: driver.status().fault is None)
        assert driver.status().length_m == pytest.approx(length, abs=0.05e-3)
        assert driver.status().target_length_m == pytest.approx(length, abs=0.05e-3)
        await asyncio.sleep(0.2)
        assert abs(simulator.length_ticks - stopped_at) <= 1
        driver.move_to(length + 0.002, 0.010)
        await wait(lambda: abs(driver.status().length_m - (length + 0.002)) < 0.1e-3 and not driver.status().moving)


async def test_a_servo_that_stops_answering_is_reported_and_held_when_it_comes_back() -> None:
    async with cid() as (driver, simulator):
        await driver.connect()
        driver.move_to(0.030, 0.005)
        await wait(lambda: driver.status().length_m > 0.002)
        simulator.silent = True
        await wait(lambda: driver.link.state == LinkState.LOST)
        assert "not answering" in driver.status().fault and not driver.status().moving
        simulator.silent = False
        await wait(lambda: driver.link.state == LinkState.CONNECTED)
        await asyncio.sleep(0.3)
        held = simulator.length_ticks
        await asyncio.sleep(0.3)
        assert simulator.length_ticks == held  # holding where it was: the move is not resumed


async def test_a_lost_packet_is_asked_again_and_a_move_asked_meanwhile_goes_out() -> None:
    """One packet lost on the line (noise, or a simulator starved for a moment) is a missed reply,
    counted, not a lost servo; the goal that was being written is written on the next poll."""
    async with cid() as (driver, simulator):
        await driver.connect()
        await wait(lambda: driver.polls > 2)
        polls = driver.polls
        simulator.lost_packets = 1
        await wait(lambda: driver.link.missed == 1 and driver.polls > polls + 2)
        assert driver.link.state == LinkState.CONNECTED and driver.status().fault is None
        simulator.lost_writes = 1  # the move's first write is lost: the move must still go out
        driver.move_to(0.004, 0.010)
        await wait(lambda: not driver.status().moving and abs(driver.status().length_m - 0.004) < 0.1e-3)
        assert driver.link.missed == 2 and driver.link.state == LinkState.CONNECTED


async def test_a_move_pending_when_the_servo_went_silent_is_void_when_it_answers_again() -> None:
    """Asked while the line was failing (accepted: no fault shows before the link is lost), the move
    never went out; when the servo answers again it holds where it stood, as after any loss."""
    async with cid() as (driver, simulator):
        await driver.connect()
        await wait(lambda: driver.polls > 2)
        held = simulator.length_ticks
        simulator.lost_packets = 10_000  # from now on every packet is lost: the move cannot go out
        driver.move_to(0.010, 0.010)
        await wait(lambda: driver.link.state == LinkState.LOST)
        assert driver.status().target_length_m == pytest.approx(driver.status().length_m)
        simulator.lost_packets = 0
        await wait(lambda: driver.link.state == LinkState.CONNECTED)
        await asyncio.sleep(0.3)
        assert abs(simulator.length_ticks - held) <= 1  # the stale move was not resumed


async def test_a_wrong_id_is_a_clear_connect_error() -> None:
    link = next(LINKS)
    simulator = MX64Simulator(3, link)
    simulator.start()
    try:
        driver = DynamixelCIDDriver(DynamixelCIDDriverConfig(kind="dynamixel", port=link, servo_id=1))
        with pytest.raises(ServoError, match="servo 1"):
            await driver.connect()
    finally:
        simulator.stop()
