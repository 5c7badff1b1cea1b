"""The OpenIGTLink server on the daemon with its simulated room, heard by pyigtl's client in a
process of its own (as 3D Slicer would connect)."""

from __future__ import annotations

import asyncio
import json
import os
import sys

import numpy as np

from armm_server.config import ArmmConfig
from tests.conftest import client_for, served_daemon, until


def _normal_priority() -> None:
    """In the client's process, before it runs: this test's event loop is the daemon's, at
    SCHED_FIFO (control.realtime.daemon_priority), and a process started from it would inherit
    that — its imports, half a second of a core at real-time priority, starved the simulated
    devices' process (normal priority) until the arms' state streams fell silent and the deflection
    ended. Slicer runs on another machine, or at least at normal priority."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


async def listen(port: int, seconds: float) -> dict:
    process = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "tests.integration.igtl_client", "127.0.0.1", str(port), str(seconds),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, preexec_fn=_normal_priority)
    out, err = await asyncio.wait_for(process.communicate(), seconds + 30)
    assert process.returncode == 0, err.decode()
    return json.loads(out.decode().strip().splitlines()[-1])


async def test_slicer_hears_every_body_each_tcp_the_tip_and_the_state(config: ArmmConfig) -> None:
    async with served_daemon(config) as (address, daemon):
        system, server = daemon.system, daemon.igtlink
        assert server is not None
        await until(lambda: server.port is not None, 10.0)
        await until(lambda: all(a.link()["state"] == "connected" for a in system.arms.values()), 15.0)
        async with client_for(address, config) as client:  # a deflection: the tip is predicted
            deflected = await client.post("/api/v1/catheter/deflect", json={"angle_deg": 30.0})
            assert deflected.status_code == 202, deflected.text
            await until(lambda: daemon.catheter.state == "holding", 60.0)
        heard = await listen(server.port, 2.0)
        devices = heard["devices"]
        assert heard["connected"] and all(len(name) <= 20 for name in devices)
        assert {"UR10ToReference", "UR5ToReference", "UR10TcpToReference", "UR5TcpToReference",
                "CathTipToReference", "ArmmState"} <= set(devices), sorted(devices)
        for name in ("UR10ToReference", "UR10TcpToReference", "CathTipToReference"):
            assert devices[name]["type"] == "TRANSFORM" and devices[name]["count"] > 10  # frame after frame
        # the poses are the daemon's, in {G}, in mm (float32 on the wire)
        world = system.tracking.world.value
        body = world.bodies["UR10"]
        last = np.array(devices["UR10ToReference"]["last"])
        assert np.abs(last[:3, 3] - body.position * 1e3).max() < 5.0  # the body moved little in the last frames
        np.testing.assert_allclose(last[3], [0, 0, 0, 1])
        tcp = system.arms["ur10"].kin.tcp_pose()  # the arm holds the coil still
        last = np.array(devices["UR10TcpToReference"]["last"])
        np.testing.assert_allclose(last[:3, 3], tcp[:3, 3] * 1e3, atol=0.05)
        np.testing.assert_allclose(last[:3, :3], tcp[:3, :3], atol=1e-5)
        tip = daemon.catheter.tip_pose()
        last = np.array(devices["CathTipToReference"]["last"])
        np.testing.assert_allclose(last[:3, 3], tip[:3, 3] * 1e3, atol=0.05)
        np.testing.assert_allclose(last[:3, 2], daemon.catheter.plan.tip_direction, atol=1e-3)
        state = json.loads(devices["ArmmState"]["last"])
        assert state["estop"] is False and state["catheter"]["state"] == "holding"
        assert set(state["arms"]) == {"ur10", "ur5"}
        assert server.status()["clients"] == 0  # it hung up, and the server let it go
        assert server.stats.clients_served == 1
