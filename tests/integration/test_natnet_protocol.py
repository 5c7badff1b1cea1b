"""The NatNet driver against the NatNet simulator over UDP on loopback, its faults, and a standard
NatNet client (the PyPI ``natnet`` package) against the simulator."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time

import numpy as np
import pytest

from drivers.base import BodySample, LinkState
from drivers.config import NatNetTrackerDriverConfig
from drivers.natnet.driver import NatNetConnectionError, NatNetTrackerDriver
from planner.se3 import rotvec_to_matrix
from simulators.tracker import NatNetSimulator

R = rotvec_to_matrix(np.array([0.1, -0.2, 0.3]))


def room(bodies: dict[str, np.ndarray]):
    def measure(t: float) -> tuple[BodySample, ...]:
        return tuple(BodySample(name, p + np.array([0.0, 0.0, 0.01 * t]), R, True, 1e-4) for name, p in bodies.items())
    return measure


@contextlib.asynccontextmanager
async def natnet_server(host: str, bodies: dict[str, np.ndarray], version=(4, 1, 0, 0)):
    sim = NatNetSimulator(room(bodies), host, version=version)
    task = asyncio.create_task(sim.run())
    while sim._transport is None:
        await asyncio.sleep(0.01)
    try:
        yield sim
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def config(host: str, **extra) -> NatNetTrackerDriverConfig:
    return NatNetTrackerDriverConfig(kind="natnet", server=host, **extra)


@pytest.mark.parametrize("version", ["3.1", "4.1", "4.2"])
async def test_frames_arrive_at_120_hz_with_names_poses_and_device_stamps(version: str) -> None:
    bodies = {"UR10": np.array([0.1, 0.2, 0.3]), "OBS": np.array([-0.5, 0.0, 1.0])}
    async with natnet_server("127.0.0.41", bodies):
        driver = NatNetTrackerDriver(config("127.0.0.41", natnet_version=version))
        await driver.connect()
        try:
            assert driver.server_info is not None and driver.server_info.application == "Motive"
            assert driver.version[:2] == tuple(int(v) for v in version.split("."))
            assert set(driver.names.values()) == {"UR10", "OBS"}
            first = await asyncio.wait_for(driver.next_frame(), 1.0)
            last = first
            for _ in range(60):
                last = await asyncio.wait_for(driver.next_frame(), 1.0)
            # 60 frames of a 120 Hz tracker: half a second of its clock
            assert last.device_time_s - first.device_time_s == pytest.approx(0.5, abs=0.05)
            assert last.frame_number - first.frame_number >= 60
            poses = {b.name: b for b in last.bodies}
            np.testing.assert_allclose(poses["UR10"].position, bodies["UR10"] + [0, 0, 0.01 * last.device_time_s],
                                       atol=1e-6)  # float32 on the wire
            np.testing.assert_allclose(poses["OBS"].rotation, R, atol=1e-6)
            assert poses["OBS"].valid and poses["OBS"].mean_error == pytest.approx(1e-4)
            assert driver.link.state == LinkState.CONNECTED
        finally:
            await driver.close()


async def test_a_body_added_later_is_named_after_the_models_are_asked_again() -> None:
    bodies = {"A": np.zeros(3)}
    async with natnet_server("127.0.0.42", bodies):
        driver = NatNetTrackerDriver(config("127.0.0.42"))
        await driver.connect()
        try:
            await asyncio.wait_for(driver.next_frame(), 1.0)
            bodies["HAND"] = np.array([0.3, 0.3, 0.3])
            for _ in range(30):
                frame = await asyncio.wait_for(driver.next_frame(), 1.0)
                if any(b.name == "HAND" for b in frame.bodies):
                    break
            assert {b.name for b in frame.bodies} == {"A", "HAND"}
        finally:
            await driver.close()


async def test_frames_that_stop_make_the_link_lost_and_it_comes_back() -> None:
    async with natnet_server("127.0.0.43", {"A": np.zeros(3)}) as sim:
        driver = NatNetTrackerDriver(config("127.0.0.43", keepalive_s=0.1, lost_after_s=0.3))
        await driver.connect()
        try:
            await asyncio.wait_for(driver.next_frame(), 1.0)
            sim.paused = True  # the tracker stops streaming
            await asyncio.sleep(0.6)
            assert driver.link.state == LinkState.LOST and "no NatNet frame" in (driver.link.last_error or "")
            sim.paused = False
            await asyncio.wait_for(driver.next_frame(), 1.0)
            assert driver.link.state == LinkState.CONNECTED
        finally:
            await driver.close()


async def test_no_server_is_a_clear_connect_error() -> None:
    driver = NatNetTrackerDriver(config("127.0.0.44", timeout_s=0.3))
    with pytest.raises(NatNetConnectionError, match=r"no NatNet server answered at 127\.0\.0\.44:1510"):
        await driver.connect()


def test_a_standard_natnet_client_works_against_the_simulator() -> None:
    """The PyPI ``natnet`` client (threads of its own) against the simulator on its own event loop."""
    natnet = pytest.importorskip("natnet")
    bodies = {"UR10": np.array([0.1, 0.2, 0.3])}
    loop = asyncio.new_event_loop()
    sim = NatNetSimulator(room(bodies), "127.0.0.45")
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    running = asyncio.run_coroutine_threadsafe(sim.run(), loop)
    frames: list = []
    names: list = []
    try:
        time.sleep(0.2)
        client = natnet.NatNetClient(server_ip_address="127.0.0.45", local_ip_address="127.0.0.1", use_multicast=False)
        client.on_data_frame_received_event.handlers.append(frames.append)
        client.on_data_description_received_event.handlers.append(names.append)
        with client:
            client.request_modeldef()
            deadline = time.monotonic() + 3.0
            while (len(frames) < 20 or not names) and time.monotonic() < deadline:
                client.update_sync()
        assert len(frames) >= 20
        body = frames[-1].rigid_bodies[0]
        assert body.id_num == sim.ids["UR10"] and body.tracking_valid
        np.testing.assert_allclose(body.pos[:2], [0.1, 0.2], atol=1e-6)
        assert any("UR10" in str(description) for description in names)
    finally:
        async def shutdown() -> None:  # in the simulator's loop: cancel it and let it close its sockets
            others = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for task in others:
                task.cancel()
            await asyncio.gather(*others, return_exceptions=True)

        asyncio.run_coroutine_threadsafe(shutdown(), loop).result(2)
        assert running.cancelled()
        loop.call_soon_threadsafe(loop.stop)
        thread.join(2)
        loop.close()
