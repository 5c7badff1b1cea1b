"""The default run's simulators in a process of their own (``simulation.process: separate``): served
from another pid, the coil drive reached over a bus that crosses processes, the simulated room
edited across the pipe, a killed simulation faulting ``sim`` while the daemon keeps answering,
and a shutdown that ends the simulation after the devices and leaves no process behind."""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from armm_server.system import System
from drivers.registry import SIMULATION_PROCESS, load
from tests.conftest import camera_rig_config, config_with, lifespan_client, until


def gone(pid: int) -> bool:
    """No such process (a zombie would still be one: it must have been reaped)."""
    return not Path(f"/proc/{pid}").exists()


async def test_the_default_run_serves_every_device_from_a_process_of_its_own(caplog) -> None:
    caplog.set_level(logging.INFO, logger="armm")
    async with lifespan_client(config_with()) as (client, system):
        sim = system.sim
        assert type(sim).__name__ == "RemoteSimulation" and sim.pid not in (None, os.getpid())
        assert set(sim.served) == {"arm:ur10", "arm:ur5", "tracker", "amplifier", "cid"}
        assert sim.served["amplifier"] == f"udp_multicast:{system.config.coil.driver.channel}"
        # served first on a busy host (simulation.nice), or the refusal said in the log
        refused = any("niceness -5 refused" in r.getMessage() for r in caplog.records)
        threads = [int(t) for t in os.listdir(f"/proc/{sim.pid}/task")]  # each: a niceness is a thread's
        assert sim.nice == -5 and (refused or all(os.getpriority(os.PRIO_PROCESS, t) == -5 for t in threads))

        async def ready() -> bool:
            return (await client.get("/ready")).status_code == 200

        await until(ready, 30.0)
        loops = (await client.get("/api/v1/diagnostics/loops")).json()
        assert set(loops) >= {"arms", "simulators"}
        for name in ("arm:ur10", "arm:ur5", "tracker"):  # the statistics as before, and where they come from
            assert loops["simulators"][name]["pid"] == sim.pid and loops["simulators"][name]["process"] == "separate"
            assert loops["simulators"][name]["ticks"] > 0
        # the coil drive answers the daemon's CiA 402 driver over udp_multicast, from the other process
        system.amplifier.set_current(1.0)
        await until(lambda: system.amplifier.status().current_a > 0.95, 10.0)
        system.amplifier.ramp_to_zero()
        await until(lambda: abs(system.amplifier.status().current_a) < 0.02, 10.0)
        assert (await client.get("/health")).json()["components"]["sim"]["status"] == "ok"
    # the simulators' log records reach the daemon's logging, from their process
    forwarded = [r for r in caplog.records if r.name == "armm.sim.ur" and r.processName == "armm-sim"]
    assert any("stopped (stop script)" in r.getMessage() for r in forwarded)  # the drivers closed first
    assert gone(sim.pid) and sim.exit_code == 0


def fifo_is_granted() -> bool:
    """Whether this host lets a process of ours run at SCHED_FIFO (root in CI; not in a container
    without CAP_SYS_NICE), tried on a throwaway child."""
    child = subprocess.Popen(["sleep", "5"])
    try:
        os.sched_setscheduler(child.pid, os.SCHED_FIFO, os.sched_param(1))
        return True
    except OSError:
        return False
    finally:
        child.kill()
        child.wait()


async def test_each_simulated_ur_controller_can_run_in_a_process_of_its_own() -> None:
    config = config_with(simulation={"ur_process": True, "ur_realtime_priority": 7})
    async with lifespan_client(config) as (client, system):
        sim = system.sim
        await until(lambda: all(a.sample is not None for a in system.arms.values()), 20.0)
        loops = (await client.get("/api/v1/diagnostics/loops")).json()
        controllers = [loops["simulators"][name] for name in ("arm:ur10", "arm:ur5")]
        pids = {c["pid"] for c in controllers}
        assert len(pids) == 2 and not pids & {sim.pid, os.getpid()}
        assert all(c["process"] == "ur controller" and c["ticks"] > 0 for c in controllers)
        if fifo_is_granted():  # each controller ticks at the real-time priority asked, as a real one does
            assert all(os.sched_getscheduler(pid) == os.SCHED_FIFO for pid in pids)
            assert all(os.sched_getparam(pid).sched_priority == 7 for pid in pids)
        # the simulated tracker reads their joints across the process: the probe's body moves with the arm
        async def probe_mm() -> list[float]:
            bodies = (await client.get("/api/v1/world")).json()["bodies"]
            return next(b["position_mm"] for b in bodies if b["name"] == "UR5")

        before = await probe_mm()
        target = {"position_mm": [320, -260, 330], "rotvec_rad": [3.14159265, 0.0, 0.0]}
        assert (await client.post("/api/v1/arms/ur5/target", json=target)).status_code == 202
        await asyncio.sleep(1.5)
        after = await probe_mm()
        assert max(abs(a - b) for a, b in zip(after, before, strict=True)) > 10.0
    assert gone(sim.pid) and all(gone(pid) for pid in pids)


async def test_simulated_bodies_are_edited_across_the_process() -> None:
    async with lifespan_client(camera_rig_config()) as (client, system):
        body = {"name": "OBS", "position_mm": [0, 300, 200], "markers_mm": [[0, 0, 0], [30, 0, 0], [0, 40, 0]],
                "motion": {"kind": "sine", "axis": [0, 0, 1], "amplitude_mm": 5, "period_s": 4}}
        created = await client.post("/api/v1/sim/bodies", json=body)
        assert created.status_code == 201, created.text
        assert created.json()["markers_mm"][1] == [30.0, 0.0, 0.0]
        assert created.json()["motion"]["amplitude_mm"] == pytest.approx(5.0)
        assert (await client.post("/api/v1/sim/bodies", json=body)).status_code == 409  # taken
        reserved = await client.post("/api/v1/sim/bodies", json={"name": "UR10", "position_mm": [0, 0, 0]})
        assert reserved.status_code == 409 and "tool body" in reserved.json()["detail"]
        listed = (await client.get("/api/v1/sim/bodies")).json()
        assert [b["name"] for b in listed] == ["OBS"] and listed[0]["position_mm"] == [0.0, 300.0, 200.0]

        async def tracked():
            world = (await client.get("/api/v1/world")).json()
            return next((b for b in world["bodies"] if b["name"] == "OBS"), None)

        obs = await until(tracked, 15.0)  # the child's cameras see it, its NatNet server streams it
        assert abs(obs["position_mm"][1] - 300) < 3
        removed = await client.delete("/api/v1/sim/bodies/OBS")
        assert removed.status_code == 200 and removed.json()["name"] == "OBS"
        missing = await client.delete("/api/v1/sim/bodies/OBS")  # the child's KeyError, mapped as in process
        assert missing.status_code == 404 and missing.json()["field"] == "name"
        assert (await client.get("/api/v1/sim/bodies")).json() == []
        with pytest.raises(KeyError):
            system.sim.remove_body("nobody")


async def test_a_killed_simulation_faults_sim_and_the_daemon_keeps_answering() -> None:
    async with lifespan_client(config_with()) as (client, system):
        sim = system.sim
        pid = sim.pid
        os.kill(pid, signal.SIGKILL)

        async def faulted() -> bool:
            return (await client.get("/health")).json()["components"]["sim"]["status"] == "fault"

        await until(faulted, 5.0)
        health = await client.get("/health")
        assert health.status_code == 503
        assert "killed by SIGKILL" in health.json()["components"]["sim"]["error"]
        events = (await client.get("/api/v1/events")).json()["events"]
        assert any(e["kind"] == "fault" and "task sim crashed" in e["message"] and "SIGKILL" in e["message"]
                   for e in events)
        assert gone(pid)  # reaped at once
        loops = await client.get("/api/v1/diagnostics/loops")
        assert loops.status_code == 200 and loops.json()["simulators"] == {}
        assert (await client.get("/api/v1/arms")).status_code == 200
        assert (await client.get("/api/v1/catheter")).status_code == 200
        with pytest.raises(RuntimeError, match="not running"):
            system.sim.bodies()
        bodies = await client.get("/api/v1/sim/bodies")  # the room is not there to edit: 503, not 500
        assert bodies.status_code == 503 and "simulation is unavailable" in bodies.json()["detail"]
    assert sim.exit_code == -signal.SIGKILL


async def test_a_simulation_that_cannot_start_says_why_and_leaves_nothing(tmp_path) -> None:
    sim = load(SIMULATION_PROCESS)(np.eye(4))
    sim.serve_cid(str(tmp_path / "no" / "such" / "dir" / "cid"))  # its symlink cannot be made
    runner = asyncio.create_task(sim.run(), name="test:sim")
    with pytest.raises(RuntimeError, match="simulation process") as raised:
        await asyncio.wait_for(sim.wait_ready(), 30.0)
    assert "No such file or directory" in str(raised.value) or "FileNotFoundError" in str(raised.value)
    with pytest.raises(RuntimeError, match="exited with code 1"):
        await runner
    assert gone(sim.pid)


async def test_an_orphaned_simulation_stops_its_devices_and_exits(tmp_path) -> None:
    """The daemon gone (its end of the pipe closed, as when it is killed): the child ends by itself."""
    link = tmp_path / "cid"
    sim = load(SIMULATION_PROCESS)(np.eye(4))
    sim.serve_cid(str(link))
    runner = asyncio.create_task(sim.run(), name="test:sim")
    try:
        await asyncio.wait_for(sim.wait_ready(), 30.0)
        assert link.is_symlink()
        asyncio.get_running_loop().remove_reader(sim._conn.fileno())
        sim._conn.close()  # what the kernel does for a killed daemon
        with pytest.raises(RuntimeError, match="exited with code 3"):
            await asyncio.wait_for(runner, 10.0)
        assert not link.exists()  # the CID's pty was taken down on the way out
        assert gone(sim.pid)
    finally:
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)


def test_a_virtual_can_bus_cannot_reach_a_simulation_apart() -> None:
    config = config_with(coil={"driver": {"kind": "cia402", "interface": "virtual", "channel": "armm-coil"}})
    with pytest.raises(ValueError, match="udp_multicast"):
        System(config)


async def test_in_daemon_keeps_the_simulation_on_the_daemons_loop() -> None:
    config = config_with(simulation={"process": "in_daemon"})
    async with lifespan_client(config) as (client, system):
        assert type(system.sim).__name__ == "EmbeddedSimulation"
        await until(lambda: system.sim.ur_servers["ur10"].stats["ticks"] > 10, 30.0)
        loops = (await client.get("/api/v1/diagnostics/loops")).json()
        assert loops["simulators"]["arm:ur10"]["pid"] == os.getpid()
        assert loops["simulators"]["arm:ur10"]["process"] == "in_daemon"


async def test_a_stuck_simulation_answers_nothing_within_the_timeout_then_answers_again(tmp_path) -> None:
    """A call is bounded (TimeoutError), a late reply is not taken for the next call's, and a
    simulation not heard from goes unresponsive (the ``sim`` component's heartbeat stops)."""
    sim = load(SIMULATION_PROCESS)(np.eye(4), call_timeout_s=0.3, responsive_s=0.5)
    sim.serve_cid(str(tmp_path / "cid"))
    runner = asyncio.create_task(sim.run(), name="test:sim")
    try:
        await asyncio.wait_for(sim.wait_ready(), 30.0)
        assert sim.bodies() == [] and sim.responsive
        os.kill(sim.pid, signal.SIGSTOP)
        try:
            with pytest.raises(TimeoutError, match="did not answer bodies"):
                sim.bodies()
            assert sim.loop_stats() == {}  # the diagnostics keep answering
            assert await sim.ask_loop_stats() == {}  # ... as the API asks, without blocking its loop
            await until(lambda: not sim.responsive, 5.0)
        finally:
            os.kill(sim.pid, signal.SIGCONT)
        await until(lambda: sim.responsive, 10.0)
        sim.add_body("B", np.zeros(3), np.zeros(3))  # its reply, not a late one of the calls before
        assert [b.name for b in sim.bodies()] == ["B"]
        assert sim.reserved_body_names() == set()
    finally:
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)
    assert gone(sim.pid) and sim.exit_code == 0
