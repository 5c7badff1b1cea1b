"""The latest-value holder, the event history, health verdicts, the driver registry."""

from __future__ import annotations

import asyncio
import time

import pytest

from armm_server.events import EventLog
from armm_server.health import Health
from drivers.latest import Latest
from drivers.mock import MockArm
from drivers.registry import driver_class


async def test_latest_skips_to_the_newest_value() -> None:
    holder: Latest[int] = Latest()
    for value in range(5):
        holder.publish(value)
    version, value = await holder.wait_newer(0)
    assert (version, value) == (5, 4)
    waiter = asyncio.create_task(holder.wait_newer(version), name="test:waiter")
    await asyncio.sleep(0)
    assert not waiter.done()
    holder.publish(99)
    assert await asyncio.wait_for(waiter, 1) == (6, 99)


def test_event_history_is_bounded_and_reports_what_was_evicted() -> None:
    log = EventLog(history=10)
    for i in range(25):
        log.emit("test", "kind", f"event {i}")
    events, missed = log.since(0)
    assert [e.seq for e in events] == list(range(16, 26)) and missed == 15
    events, missed = log.since(20)
    assert [e.seq for e in events] == [21, 22, 23, 24, 25] and missed == 0
    assert log.since(25) == ([], 0)


def test_health_fails_on_fault_and_on_silence() -> None:
    health = Health(default_silence_s=0.05, startup_grace_s=0.0)
    health.register("a")
    health.register("b")
    health.beat("a")
    health.beat("b")
    assert health.report()[0]
    health.fault("a", "boom")
    healthy, report = health.report()
    assert not healthy and report["a"]["status"] == "fault" and report["a"]["error"] == "boom"
    health2 = Health(default_silence_s=0.01, startup_grace_s=0.0)
    health2.register("c")
    health2.beat("c")
    time.sleep(0.02)
    assert not health2.report()[0]


def test_registry_imports_lazily_and_names_the_known_kinds() -> None:
    assert driver_class("arm", "mock") is MockArm
    with pytest.raises(LookupError, match="known: mock, sim"):
        driver_class("arm", "telepathy")


def test_the_leak_check_fails_a_test_that_leaves_a_task(pytester: pytest.Pytester) -> None:
    from pathlib import Path

    pytester.makeconftest((Path(__file__).resolve().parents[1] / "conftest.py").read_text())
    pytester.makepyfile(
        """
        import asyncio

        async def test_leaks():
            asyncio.create_task(asyncio.sleep(30), name="forgotten")

        async def test_clean():
            task = asyncio.create_task(asyncio.sleep(0), name="awaited")
            await task
        """
    )
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-o", "asyncio_mode=auto")
    result.assert_outcomes(passed=2, errors=1)
    result.stdout.fnmatch_lines(["*test left tasks running: forgotten*"])
