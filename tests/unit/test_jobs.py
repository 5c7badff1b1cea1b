"""A service's job (a deflection, an automatic registration) runs under the daemon's supervision."""

from __future__ import annotations

import asyncio

from tests.conftest import lifespan_client, mock_config


async def test_a_job_that_raises_is_an_event_and_puts_the_system_in_its_safe_state() -> None:
    async with lifespan_client(mock_config()) as (_, system):
        safe: list[str] = []
        system.safe_state = safe.append  # type: ignore[method-assign]

        async def broken() -> None:
            await asyncio.sleep(0)
            raise ValueError("a bug in the service")

        task = system.start_job("catheter:deflect", None, broken)
        await task  # the supervisor took the exception: the task itself ends cleanly
        assert safe == ["task catheter:deflect crashed"]
        crashed = [e for e in system.events.recent() if e.kind == "fault"]
        assert crashed and "task catheter:deflect crashed: ValueError: a bug in the service" in crashed[-1].message


async def test_the_jobs_still_running_at_shutdown_are_cancelled_and_waited_for() -> None:
    ended: list[str] = []

    async def forever() -> None:
        try:
            await asyncio.Event().wait()
        finally:
            ended.append("cleaned up")

    async with lifespan_client(mock_config()) as (_, system):
        task = system.start_job("registration:auto", None, forever)
        await asyncio.sleep(0.01)
    assert task.cancelled() and ended == ["cleaned up"]
