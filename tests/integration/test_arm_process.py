"""Each arm's loop in a control process of its own (the default run): commands and states across
the boundary, estop into every arm process, a killed arm process (fault, the robot's watchdog,
the rest running, an explicit restart), a killed daemon (each arm process stops its robot and
exits), one owner per arm."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml

from armm_server.arm import ArmState
from armm_server.arms.shm import ArmGeometryReader
from tests.conftest import CONFIG, ROOT, config_with, free_port, lifespan_client, lifespan_daemon, own_room, until
from tests.integration.test_api import DOWN

TARGET_UR10 = {"position_mm": [-300, 280, 420], "rotvec_rad": DOWN}
TARGET_UR5 = {"position_mm": [320, -260, 330], "rotvec_rad": DOWN}


def controller(system, name: str):
    return system.sim.world.arms[name].controller


async def arms_connected(system) -> None:
    await until(lambda: all(a.sample is not None for a in system.arms.values()), 20.0)


async def test_each_arm_runs_in_a_control_process_of_its_own() -> None:
    # real-time asked for (config.yaml leaves it off beside the simulators): granted where the OS allows
    # ... and the daemon's own loop below them (here the test's process, which runs the daemon)
    realtime = {"enabled": True, "priority": 10, "lock_memory": False, "daemon_priority": 5}
    policy_before = os.sched_getscheduler(0)
    async with lifespan_client(config_with(control={"realtime": realtime})) as (client, system):
        await arms_connected(system)
        arms = (await client.get("/api/v1/arms")).json()
        pids = {a["name"]: a["process"]["pid"] for a in arms}
        assert all(a["process"]["mode"] == "process" and a["process"]["alive"] for a in arms)
        assert len(set(pids.values())) == 2 and os.getpid() not in pids.values()
        ready = (await client.get("/ready")).json()
        daemon = ready["realtime"]
        assert daemon["requested"]
        if daemon["granted"]:
            assert os.sched_getscheduler(0) == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 5
            threads = {t.name: t.native_id for t in threading.enumerate()}
            assert os.sched_getscheduler(threads["cia402-cycle"]) == os.SCHED_FIFO  # its device threads too ...
            assert os.sched_getscheduler(threads["dynamixel-cid"]) == os.SCHED_OTHER  # ... but one that polls
            # what the daemon starts does not inherit it: the planning worker and the simulation
            for pid in [*system.worker.pids, system.sim.pid]:
                assert os.sched_getscheduler(pid) == os.SCHED_OTHER, pid
        else:
            assert daemon["refused"] and "SCHED_FIFO" in daemon["refused"][0]
        for name in pids:
            assert ready["devices"][f"arm:{name}"]["state"] == "connected"
            said = ready["devices"][f"arm:{name}"]["realtime"]  # what the OS allowed, said
            assert said["requested"]
            if said["granted"]:
                assert os.sched_getscheduler(pids[name]) == os.SCHED_FIFO
                assert os.sched_getparam(pids[name]).sched_priority == 10
            else:
                assert said["refused"] and "SCHED_FIFO" in said["refused"][0]
        response = await client.post("/api/v1/arms/ur10/target", json=TARGET_UR10)
        assert response.status_code == 202 and response.json()["state"] == "moving"
        await until(lambda: system.arms["ur10"].state == ArmState.REACHED, 30.0,
                    why=lambda: system.arms["ur10"].as_dict())
        tcp = (await client.get("/api/v1/arms/ur10")).json()["tcp"]["position_mm"]
        np.testing.assert_allclose(tcp, TARGET_UR10["position_mm"], atol=1.5)
        # the UR10's process publishes its parts each cycle in shared memory (what the UR5's reads)
        block = system.blocks.geometry["ur10"]
        reader = ArmGeometryReader(block.name, block.parts)
        try:
            assert reader.read() and time.monotonic_ns() - reader.stamp_ns < 1e9
            np.testing.assert_allclose(reader.values[-1, 9:12] * 1e3, TARGET_UR10["position_mm"],
                                       atol=200.0)  # its tool's centre, at the target
        finally:
            reader.close()
    assert os.sched_getscheduler(0) == policy_before  # the daemon stopped: its scheduling is undone


async def test_without_fifo_the_arm_processes_go_before_ordinary_work_and_publish_their_parts() -> None:
    async with lifespan_client(config_with(control={"realtime": {"enabled": False}})) as (client, system):
        await arms_connected(system)
        ready = (await client.get("/ready")).json()
        for name, arm in system.arms.items():
            said = ready["devices"][f"arm:{name}"]["realtime"]
            assert not said["requested"] and said["policy"] == "SCHED_OTHER"
            if said["refused"]:  # no CAP_SYS_NICE: said, as an event too
                assert "niceness -10" in said["refused"][0]
                assert any(e.kind == "realtime" and name in e.message for e in system.events.recent(100))
            else:
                assert said["nice"] == -10
                threads = [int(t) for t in os.listdir(f"/proc/{arm.pid}/task")]  # each: a niceness is a thread's
                assert len(threads) > 1 and all(os.getpriority(os.PRIO_PROCESS, t) == -10 for t in threads)
        # the planner's parts, placed, for the console's 3D view: capsules along the chain, the tool
        frame = system.arms["ur10"].telemetry()
        capsules = [p for p in frame["parts"] if p["kind"] == "capsule"]
        tool = [p for p in frame["parts"] if p["name"] == "tool"]
        assert len(capsules) >= 6 and all(p["radius_mm"] > 30 for p in capsules)
        assert len(tool) == 1 and tool[0]["kind"] == "cylinder" and len(tool[0]["rotation"]) == 3
        base = np.array(frame["base_mm"])
        assert min(np.linalg.norm(np.array(p["a_mm"]) - base) for p in capsules) < 200  # from the base up
        assert "parts" not in (await client.get("/api/v1/arms/ur10")).json()  # telemetry only


async def test_estop_reaches_every_arm_process() -> None:
    async with lifespan_client(config_with(simulation={"process": "in_daemon"})) as (client, system):
        await arms_connected(system)
        assert (await client.post("/api/v1/arms/ur10/target", json=TARGET_UR10)).status_code == 202
        await until(lambda: np.abs(controller(system, "ur10").qd).max() > 0.05, 10.0)
        response = await client.post("/api/v1/estop")
        assert response.json()["arms"] == {"ur10": "estop", "ur5": "estop"}
        for name in ("ur10", "ur5"):
            await until(lambda name=name: not controller(system, name).qd_target.any(), 2.0)
        await until(lambda: np.abs(controller(system, "ur10").qd).max() < 1e-6, 5.0)
        diagnostics = (await client.get("/api/v1/diagnostics/loops")).json()["arms"]
        for name in ("ur10", "ur5"):
            assert diagnostics[name]["estop_to_stop_ms"]["samples"] == 1  # measured in the arm process
            assert (await client.get(f"/api/v1/arms/{name}")).json()["state"] == "estop"


async def test_a_killed_arm_process_faults_its_arm_only_and_restarts_on_request() -> None:
    async with lifespan_client(config_with(simulation={"process": "in_daemon"})) as (client, system):
        await arms_connected(system)
        assert (await client.post("/api/v1/arms/ur10/target", json=TARGET_UR10)).status_code == 202
        await until(lambda: np.abs(controller(system, "ur10").qd).max() > 0.05, 10.0)
        pid = system.arms["ur10"].pid
        os.kill(pid, signal.SIGKILL)
        await until(lambda: system.arms["ur10"].state == ArmState.FAULT, 5.0)
        state = (await client.get("/api/v1/arms/ur10")).json()
        assert "exited with code -9" in state["reason"] and state["process"]["alive"] is False
        assert state["link"]["state"] != "connected"
        # the robot's own watchdog stops it: nobody is left to command it
        await until(lambda: np.abs(controller(system, "ur10").qd).max() < 1e-6, 5.0)
        assert any("RTDE watchdog:" in e for e in system.sim.ur_servers["ur10"].events)
        health = await client.get("/health")
        assert health.status_code == 503
        assert health.json()["components"]["arm:ur10"]["status"] == "fault"
        assert "exited" in health.json()["components"]["arm:ur10"]["error"]
        events = (await client.get("/api/v1/events")).json()["events"]
        assert any(e["source"] == "arm:ur10" and e["kind"] == "fault" for e in events)
        # the rest of the daemon carries on: the UR5 moves, the UR10 refuses until restarted
        assert (await client.post("/api/v1/arms/ur5/target", json=TARGET_UR5)).status_code == 202
        refused = await client.post("/api/v1/arms/ur10/target", json=TARGET_UR10)
        assert refused.status_code == 409 and "restart" in refused.json()["detail"]
        restarted = await client.post("/api/v1/arms/ur10/restart")
        assert restarted.status_code == 202, restarted.text
        body = restarted.json()
        assert body["state"] == "idle" and body["process"]["alive"] and body["process"]["pid"] != pid
        assert body["target"] is None  # nothing resumes by itself
        await asyncio.sleep(0.3)
        assert not controller(system, "ur10").qd_target.any()
        await until(lambda: system.health.report()[1]["arm:ur10"]["healthy"], 5.0)
        again = await client.post("/api/v1/arms/ur10/restart")
        assert again.status_code == 409 and again.json()["state"] == "idle"  # only a faulted arm restarts
        assert (await client.post("/api/v1/arms/ur10/target", json=TARGET_UR10)).status_code == 202


def descendants_of(pid: int) -> set[int]:
    """Every live process below ``pid``, from /proc."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


async def test_the_arm_processes_stop_their_robots_when_the_daemon_is_killed(tmp_path) -> None:
    from simulators.ur import URSimulator
    from simulators.ur_controller import URControllerModel

    data = own_room(yaml.safe_load(CONFIG.read_text()))
    sims = {}
    for name, arm in data["arms"].items():
        model = URControllerModel(arm["model"], np.array(arm["initial_q_rad"]), 500.0)
        sims[name] = URSimulator(model, arm["driver"]["host"])
    data["simulation"]["ur_arms"] = []
    data["tracking"]["registration"]["store"] = None
    data["access"] = {"state_dir": str(tmp_path / "state")}  # its first-start operator token is written there
    data["cid"]["driver"]["port"] = str(tmp_path / "cid")
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(data))
    tasks = [asyncio.create_task(sim.run(), name=f"test:ur:{name}") for name, sim in sims.items()]
    port = free_port()
    log = tmp_path / "daemon.log"
    daemon = subprocess.Popen([sys.executable, "-m", "armm_server.cli", "--config", str(path), "--port", str(port),
                               "--log-level", "warning"], cwd=ROOT, stderr=log.open("w"))
    try:
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=10) as client:
            async def up() -> bool:
                try:
                    return (await client.get("/ready")).status_code == 200
                except httpx.TransportError:
                    return False

            await until(up, 60.0)
            client.headers["Authorization"] = f"Bearer {(tmp_path / 'state' / 'token').read_text().strip()}"
            assert (await client.post("/api/v1/control")).status_code == 200
            pids = {a["name"]: a["process"]["pid"] for a in (await client.get("/api/v1/arms")).json()}
            assert (await client.post("/api/v1/arms/ur10/target", json=TARGET_UR10)).status_code == 202
        ur10 = sims["ur10"].controller
        await until(lambda: np.abs(ur10.qd_target).max() > 0.05, 10.0)
        descendants = descendants_of(daemon.pid)  # arm processes, the worker, its forkserver, the simulation
        assert set(pids.values()) <= descendants
        daemon.kill()
        daemon.wait(5)
        killed = time.monotonic()
        await until(lambda: not ur10.qd_target.any(), 2.0)
        stopped_after = time.monotonic() - killed
        def gone(pid: int) -> bool:
            try:
                return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
            except FileNotFoundError:
                return True

        await until(lambda: all(gone(pid) for pid in pids.values()), 10.0)  # each arm process has exited
        await until(lambda: all(gone(pid) for pid in descendants), 10.0)  # ... and nothing else is left
        said = log.read_text()
        for name in pids:  # ... because it saw the daemon gone, after stopping its robot
            assert f"arm {name}: the daemon is gone; robot stopped" in said, said[-2000:]
        # the stop came from the arm process (its driver's stop script), not the robot's watchdog
        assert any("stopped (stop script)" in e for e in sims["ur10"].events), sims["ur10"].events
        assert not any("RTDE watchdog:" in e for e in sims["ur10"].events), (stopped_after, sims["ur10"].events)
        await until(lambda: np.abs(ur10.qd).max() < 1e-6, 5.0)
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait(5)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


async def test_one_owner_per_arm_and_estop_overrides_it() -> None:
    async with lifespan_daemon(config_with()) as (client, daemon):
        system = daemon.system
        await arms_connected(system)
        auto = await client.post("/api/v1/registration/workspace", json={"auto": True})
        assert auto.status_code == 202
        await until(lambda: system.arms["ur10"].owner == "registration", 5.0)
        refused = await client.post("/api/v1/arms/ur10/target", json=TARGET_UR10)
        assert refused.status_code == 409
        body = refused.json()
        assert body["holder"] == "registration" and "held by registration" in body["detail"]
        # the catheter too: the arm's hold refuses it (the catheter does not ask the registration)
        deflect = await client.post("/api/v1/catheter/deflect", json={"angle_deg": 20.0})
        assert deflect.status_code == 409 and "held by registration" in deflect.json()["detail"], deflect.text
        assert (await client.get("/api/v1/arms/ur10")).json()["owner"]["holder"] == "registration"
        # the other arm is nobody's: it takes the operator's target
        assert (await client.post("/api/v1/arms/ur5/target", json=TARGET_UR5)).status_code == 202
        assert (await client.post("/api/v1/estop")).status_code == 200
        await until(lambda: system.arms["ur10"].owner is None, 5.0)
        await until(lambda: daemon.registration.auto.state in ("failed", "cancelled"), 5.0)
        assert (await client.post("/api/v1/estop/reset")).status_code == 200


@pytest.mark.parametrize("mode", ["in_process"])
async def test_the_in_process_mode_runs_the_same_api(mode: str) -> None:
    """control.arm_process: in_process keeps both loops on the daemon's event loop (the shape the
    unit tests and scenes use); the same requests behave the same."""
    async with lifespan_client(config_with(control={"arm_process": mode})) as (client, system):
        await arms_connected(system)
        arms = (await client.get("/api/v1/arms")).json()
        assert {a["process"]["mode"] for a in arms} == {"in_process"}
        assert (await client.post("/api/v1/arms/ur10/target", json=TARGET_UR10)).status_code == 202
        await until(lambda: system.arms["ur10"].state == ArmState.REACHED, 30.0)
        restart = await client.post("/api/v1/arms/ur10/restart")
        assert restart.status_code == 409
