"""`armm-sim all`: every device of a config file served by one process of its own, reached by the
real drivers over real transports (what a daemon started apart does)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import numpy as np
import yaml

from drivers.base import ArmSpec
from drivers.config import NatNetTrackerDriverConfig, URArmDriverConfig
from drivers.natnet.driver import NatNetTrackerDriver
from drivers.ur.driver import URArmDriver
from tests.conftest import CONFIG, own_room

EYE = tuple(tuple(row) for row in np.eye(4))


async def test_every_device_served_apart_answers_its_driver(tmp_path) -> None:
    data = own_room(yaml.safe_load(CONFIG.read_text()))
    data["cid"]["driver"]["port"] = str(tmp_path / "cid")
    ur5, tracker_at = data["arms"]["ur5"]["driver"]["host"], data["tracking"]["driver"]["server"]
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(data))
    process = subprocess.Popen([sys.executable, "-m", "simulators.cli", "all", "--config", str(path)],
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert process.stdout is not None
        line = process.stdout.readline()
        while line and '"serving"' not in line:  # notes first, if any
            line = process.stdout.readline()
        served = json.loads(line)["serving"]
        assert served["arm:ur10"] == data["arms"]["ur10"]["driver"]["host"] and served["tracker"] == tracker_at
        assert served["cid"] == str(tmp_path / "cid")
        coil = data["coil"]["driver"]
        assert served["amplifier"] == f"udp_multicast:{coil['channel']}"  # a bus that reaches other processes
        arm = URArmDriver(ArmSpec("ur5", "ur5", 500.0, tuple(data["arms"]["ur5"]["initial_q_rad"]), EYE, EYE,
                                  (3.0,) * 6), URArmDriverConfig(kind="ur", host=ur5))
        await arm.connect()
        tracker = NatNetTrackerDriver(NatNetTrackerDriverConfig(kind="natnet", server=tracker_at))
        await tracker.connect()
        try:
            sample = await arm.next_sample()
            np.testing.assert_allclose(sample.q, data["arms"]["ur5"]["initial_q_rad"], atol=1e-9)
            # a model request answered before the server's first frame names nobody; the driver asks
            # again when a frame carries bodies it cannot name
            for _ in range(60):
                frame = await tracker.next_frame()
                if frame.bodies:
                    break
            assert {b.name for b in frame.bodies} == {"UR10", "UR5"}  # the tools follow the simulated arms
        finally:
            await tracker.close()
            await arm.close()
    finally:
        process.send_signal(signal.SIGINT)
        assert process.wait(10) == 0


async def test_single_device_simulators_serve_their_driver(tmp_path) -> None:
    from drivers.config import DynamixelCIDDriverConfig
    from drivers.dynamixel.driver import DynamixelCIDDriver

    link = tmp_path / "cid"
    cid = subprocess.Popen([sys.executable, "-m", "simulators.cli", "cid", "--link", str(link)],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    tracker = subprocess.Popen([sys.executable, "-m", "simulators.cli", "tracker", "--host", "127.0.0.94"],
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        for process in (cid, tracker):
            assert process.stdout is not None and '"serving"' in process.stdout.readline()
        servo = DynamixelCIDDriver(DynamixelCIDDriverConfig(kind="dynamixel", port=str(link)))
        await servo.connect()
        natnet = NatNetTrackerDriver(NatNetTrackerDriverConfig(kind="natnet", server="127.0.0.94"))
        await natnet.connect()
        try:
            assert servo.status().length_m == 0.0
            assert (await natnet.next_frame()).bodies == ()  # an empty room, streaming
        finally:
            await natnet.close()
            await servo.close()
    finally:
        for process in (cid, tracker):
            process.send_signal(signal.SIGINT)
            assert process.wait(10) == 0
    assert not link.exists()  # the link goes with the simulator
