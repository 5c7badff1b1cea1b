"""The ultrasound view through the daemon: the simulated scanner streams B-mode frames over
OpenIGTLink IMAGE to the daemon's driver (a real socket), the probe on the UR5 over the phantom;
the catheter fed by the CID appears in the image and is found where the simulation truly has it."""

from __future__ import annotations

import asyncio
import json

import cv2
import numpy as np
import pytest
import websockets
from scipy.spatial.transform import Rotation

from armm_server.config import ArmmConfig, UltrasoundConfig
from drivers.config import OpenIGTLinkImageDriverConfig
from drivers.openigtlink.image import OpenIGTLinkImageDriver
from simulators.catheter import VesselCatheter
from simulators.ultrasound import BModeSimulator, Phantom
from simulators.ultrasound_server import UltrasoundScannerSimulator
from simulators.world import SimArm, SimWorld
from tests.conftest import client_for, config_with, free_port, lifespan_daemon, served_daemon, token_for, until


def scanner_config() -> ArmmConfig:
    # a phantom 40 mm long: the tip crosses the image plane (its middle) 22.5 mm after it enters
    return config_with(ultrasound={"enabled": True},
                       simulation={"ultrasound": {"phantom_size_mm": [40.0, 80.0, 60.0], "entry_mm": 0.0}})


def phantom_under(tcp: dict) -> tuple[list[float], list[float]]:
    """The phantom's pose (position mm, rotvec) with the probe at the middle of its top surface,
    the beam into it and the tube across the image plane (along the probe's y)."""
    R_tcp = Rotation.from_rotvec(tcp["rotvec_rad"]).as_matrix()
    x_axis, z_axis = R_tcp[:, 1], -R_tcp[:, 2]
    R = np.column_stack([x_axis, np.cross(z_axis, x_axis), z_axis])
    origin = np.array(tcp["position_mm"]) - 60.0 * z_axis
    return origin.tolist(), Rotation.from_matrix(R).as_rotvec().tolist()


def crossing_mm(truth: dict) -> np.ndarray:
    """Where the true tip's axis meets the image plane (the probe's x–z plane)."""
    probe = np.array(truth["probe_pose_mm"])
    tip, d = np.array(truth["tip_mm"]), np.array(truth["tip_direction"])
    normal, origin = probe[:3, 1], probe[:3, 3]
    return tip + float(normal @ (origin - tip)) / float(normal @ d) * d


async def test_the_catheter_fed_into_the_phantom_is_found_in_the_image_where_it_truly_is() -> None:
    config = scanner_config()
    async with served_daemon(config) as (address, daemon), client_for(address, config) as client:
        system = daemon.system
        await until(lambda: all(a.link()["state"] == "connected" for a in system.arms.values()), 15.0)
        tcp = (await client.get("/api/v1/arms/ur5")).json()["tcp"]
        position, rotvec = phantom_under(tcp)
        assert (await client.post("/api/v1/sim/bodies", json={"name": "PHANTOM", "position_mm": position,
                                                               "rotvec_rad": rotvec})).status_code == 201

        async def frames() -> int:
            return (await client.get("/api/v1/ultrasound")).json()["frames"]

        before = await frames()

        async def new_frames() -> bool:  # of the room with the phantom in it
            return await frames() >= before + 3

        await until(new_frames, 10.0)
        status = (await client.get("/api/v1/ultrasound")).json()
        assert status["link"]["state"] == "connected" and status["image"] == {"rows": 320, "columns": 256}
        assert not (await client.get("/api/v1/ultrasound/tip")).json()["found"]  # nothing in the tube yet
        async def frame() -> np.ndarray:
            png = await client.get("/api/v1/ultrasound/image")
            assert png.status_code == 200 and png.headers["content-type"] == "image/png"
            return cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_GRAYSCALE)

        async def the_gel_shows() -> bool:
            return float((await frame()).mean()) > 40.0

        try:
            await until(the_gel_shows, 10.0)
        except AssertionError:
            truth = (await client.get("/api/v1/sim/ultrasound")).json()
            raise AssertionError(f"the phantom never showed: probe at {tcp}, truth {truth}") from None
        image = await frame()
        assert image.shape == (320, 256)
        row = round(20.0 / (50.0 / 320))  # the tube 20 mm under the probe: its lumen dark, the gel grey
        assert image[row - 3:row + 4, 125:131].mean() < 0.5 * image[row - 3:row + 4, 30:60].mean()
        # the catheter fed 22.5 mm: its tip in the tube, across the image plane
        fed = await client.post("/api/v1/catheter/insert", json={"length_mm": 22.5, "speed_mm_s": 10.0})
        assert fed.status_code == 202, fed.text

        async def settled() -> bool:
            state = (await client.get("/api/v1/catheter")).json()
            return abs(state["insertion_length_mm"] - 22.5) < 0.2 and state["state"] != "inserting"

        await until(settled, 15.0)
        await asyncio.sleep(0.5)  # frames of the tip at rest
        tip = (await client.get("/api/v1/ultrasound/tip")).json()
        truth = (await client.get("/api/v1/sim/ultrasound")).json()
        assert tip["found"], tip
        error = np.array(tip["position_mm"]) - crossing_mm(truth)
        assert np.linalg.norm(error) < 0.6, (error, tip, truth)
        annotated = await client.get("/api/v1/ultrasound/image", params={"annotate": "true"})
        assert annotated.headers["x-tip-found"] == "1"
        assert cv2.imdecode(np.frombuffer(annotated.content, np.uint8), cv2.IMREAD_COLOR).shape == (320, 256, 3)
        assert any(e.source == "ultrasound" and "found" in e.message for e in system.events.recent(200))
        # the frames on their WebSocket: the detection, then the PNG
        async with websockets.connect(f"ws://{address}/ws/ultrasound?token={token_for(config)}") as ws:
            header = json.loads(await asyncio.wait_for(ws.recv(), 5))
            frame = await asyncio.wait_for(ws.recv(), 5)
        assert header["tip"]["found"] and isinstance(frame, bytes) and frame.startswith(b"\x89PNG")
        async with websockets.connect(f"ws://{address}/ws/ultrasound?token=nonsense") as ws:
            with pytest.raises(websockets.ConnectionClosed) as closed:
                await asyncio.wait_for(ws.recv(), 5)
        assert closed.value.rcvd.code == 1008
        # pulled back out of the plane: no longer found, and said so
        assert (await client.post("/api/v1/catheter/insert",
                                  json={"length_mm": -15.0, "speed_mm_s": 10.0})).status_code == 202

        async def lost() -> bool:
            return not (await client.get("/api/v1/ultrasound/tip")).json()["found"]

        await until(lost, 10.0)
        await until(lambda: any(e.source == "ultrasound" and "no longer found" in e.message
                                for e in system.events.recent(200)), 5.0)


async def test_without_a_scanner_the_routes_say_so(config: ArmmConfig) -> None:
    async with lifespan_daemon(config) as (client, _daemon):
        for path in ("/api/v1/ultrasound", "/api/v1/ultrasound/image", "/api/v1/ultrasound/tip",
                     "/api/v1/sim/ultrasound"):
            answer = await client.get(path)
            assert answer.status_code == 404 and ("ultrasound" in answer.json()["detail"]), path


async def test_the_driver_reads_the_simulated_scanner_and_reconnects_when_it_comes_back() -> None:
    """The driver against the scanner alone, over a real socket: frames arrive whole and in order;
    the scanner stopped, the link is lost; started again, the driver is back by itself."""
    world = SimWorld()
    from planner.kinematics import ArmKinematics
    from simulators.ur_controller import URControllerModel

    kin = ArmKinematics("ur5", np.eye(4), np.eye(4))
    q = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
    world.arms["ur5"] = SimArm("ur5", URControllerModel("ur5", q, 125.0, kin.q_lower, kin.q_upper), kin, None)
    port = free_port()
    scanner = UltrasoundScannerSimulator(world, "ur5", BModeSimulator(), VesselCatheter(), None, "127.0.0.1", port,
                                         30.0, lambda: 0.0)
    driver = OpenIGTLinkImageDriver(OpenIGTLinkImageDriverConfig(kind="openigtlink", host="127.0.0.1", port=port,
                                                                 lost_after_s=0.5, reconnect_s=0.1))
    await scanner.start()
    ticking = asyncio.create_task(scanner.tick_forever())
    await driver.connect()
    try:
        first = await asyncio.wait_for(driver.next_frame(), 10)
        second = await asyncio.wait_for(driver.next_frame(), 10)
        assert first.image.shape == (320, 256) and first.image.dtype == np.uint8
        assert second.frame_number > first.frame_number and second.arrival_ns > first.arrival_ns
        assert driver.link.state == "connected" and driver.link.missed == 0
        ticking.cancel()
        await scanner.stop()
        await until(lambda: driver.link.state in ("lost", "reconnecting"), 5.0)
        scanner = UltrasoundScannerSimulator(world, "ur5", BModeSimulator(), None, None, "127.0.0.1", port, 30.0,
                                             lambda: 0.0)
        await scanner.start()
        ticking = asyncio.create_task(scanner.tick_forever())
        await until(lambda: driver.link.state == "connected", 10.0)
        assert driver.link.connects >= 2
    finally:
        ticking.cancel()
        await driver.close()
        await scanner.stop()


def test_the_configuration_refuses_a_bad_calibration() -> None:
    with pytest.raises(ValueError, match="4×4"):
        UltrasoundConfig(image_to_probe=[[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    with pytest.raises(ValueError, match="singular"):
        UltrasoundConfig(image_to_probe=[[1, 0, 0, 0], [0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
    assert Phantom().size_mm == (120.0, 80.0, 60.0)
