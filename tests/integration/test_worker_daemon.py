"""The planning worker attached to a running daemon (as System will own it): a deflection asked over
the API is planned in the worker — the same plan as inline — and a registration fit goes through it
too; a worker process killed under the running daemon is replaced, and the next deflection planned."""

from __future__ import annotations

import asyncio
import os
import signal
from pathlib import Path

import numpy as np

from armm_server.config import ArmmConfig
from armm_server.worker import Worker
from planner.se3 import transform_from_rotvec
from tests.conftest import config_with, lifespan_daemon


async def arms_ready(system) -> None:
    for _ in range(2000):
        if all(a.sample is not None for a in system.arms.values()):
            return
        await asyncio.sleep(0.01)
    raise AssertionError("the arms never reported a state")


def private_config(tmp_path: Path) -> ArmmConfig:
    """config.yaml, its simulated CID on a pty of this test's own (not the shared default path)."""
    data = config_with().model_dump()
    data["cid"]["driver"]["port"] = str(tmp_path / "cid")
    return ArmmConfig.model_validate(data)


async def test_the_daemons_deflection_and_fit_run_in_the_worker(tmp_path: Path) -> None:
    async with lifespan_daemon(private_config(tmp_path)) as (client, daemon):
        system = daemon.system
        own = getattr(system, "worker", None) is None  # until System owns one: attach one here
        worker = Worker(system.events, timeout_s=120.0) if own else system.worker
        if own:
            await worker.start()
            system.worker = worker
        try:
            await arms_ready(system)
            calls, restarts = worker.calls, worker.restarts
            inline = daemon.catheter.plan_deflection(30.0)
            response = await client.post("/api/v1/catheter/deflect", json={"angle_deg": 30.0})
            assert response.status_code == 202, response.text
            plan = response.json()
            assert worker.calls == calls + 2  # the current search, then the roll search: one call each
            assert plan["current_a"] == round(inline.current, 4)
            assert plan["coil"]["position_mm"] == (inline.coil[:3, 3] * 1e3).round(3).tolist()

            T = transform_from_rotvec(np.array([0.01, -0.02, 0.005]), np.array([0.0, 0.0, 0.05]))
            tracker = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, 0.3], [0.2, 0.2, 0.1]])
            world = tracker @ T[:3, :3].T + T[:3, 3]
            result = await daemon.registration.fit_off_loop(tracker, world, "pairs")
            assert worker.calls == calls + 3 and result["rms_mm"] < 1e-6
            np.testing.assert_allclose(daemon.registration.T, T, atol=1e-12)

            (pid,) = worker.pids
            os.kill(pid, signal.SIGKILL)
            again = await client.post("/api/v1/catheter/deflect", json={"angle_deg": 20.0})
            if again.status_code != 202:  # submitted before the death was noticed: refused, nothing moved
                assert again.status_code == 503 and "planning worker" in again.json()["detail"], again.text
                again = await client.post("/api/v1/catheter/deflect", json={"angle_deg": 20.0})
            assert again.status_code == 202, again.text  # planned by the replacement
            assert worker.pids != [pid] and worker.restarts == restarts + 1
            assert any(e.source == "worker" and f"{pid} died" in e.message for e in system.events.recent(200))
        finally:
            daemon.catheter.stop("test over")
            if own:
                await worker.close()
                del system.worker
