"""The composition root (armm_server/daemon.py) hooks the services on to the System, which knows
none of them: telemetry runs as one of the System's supervised tasks, an estop ends a deflection,
shutdown closes the services before the arms are stopped."""

from __future__ import annotations

import asyncio

from tests.conftest import lifespan_daemon, mock_config, until


async def test_telemetry_runs_in_the_systems_task_group_under_its_supervision() -> None:
    async with lifespan_daemon(mock_config()) as (_, daemon):
        system = daemon.system
        assert "telemetry" in [task.get_name() for task in system._tasks]
        await until(lambda: daemon.telemetry.frames_built >= 2, 5.0)
        frame = daemon.telemetry.frame()
        assert {"estop", "arms", "world", "catheter"} <= frame.keys()
        assert frame["catheter"].keys() == daemon.catheter.status().keys()
        assert daemon.telemetry.snapshot()["workspace"]["radius_mm"] == daemon.config.workspace.radius_mm


async def test_an_estop_ends_the_catheters_deflection() -> None:
    async with lifespan_daemon(mock_config()) as (client, daemon):
        catheter = daemon.catheter
        catheter.plan = catheter.plan_deflection(20.0)
        catheter.state = "holding"
        assert (await client.post("/api/v1/estop")).status_code == 200
        assert catheter.state == "idle" and catheter.reason == "estop requested over the API"
        assert (await client.post("/api/v1/estop/reset")).status_code == 200


async def test_shutdown_closes_the_services_before_the_arms_stop() -> None:
    seen: list[str] = []
    async with lifespan_daemon(mock_config()) as (_, daemon):
        system = daemon.system

        async def forever() -> None:
            try:
                await asyncio.Event().wait()
            finally:  # the catheter's close waits for its job: the arms are not stopped yet
                seen.append("job ended")

        arm = next(iter(system.arms.values()))
        stop = arm.stop

        async def stopping(*args: object, **kwargs: object) -> None:
            seen.append("arm stopped")
            await stop(*args, **kwargs)

        arm.stop = stopping  # type: ignore[method-assign]
        # not a job of the System's: only the catheter's own close (its shutdown hook) ends it
        daemon.catheter._task = asyncio.create_task(forever(), name="test:deflection")
        await asyncio.sleep(0)
    assert seen == ["job ended", "arm stopped"]
