"""The tracking task: {O} → {G}, the velocity filter, lost bodies, a silent tracker."""

from __future__ import annotations

import asyncio
import time

import numpy as np

from armm_server.events import EventLog
from armm_server.health import Health
from armm_server.tracking import ConstantVelocityFilter, TrackingTask
from drivers.base import BodySample
from drivers.mock import MockTracker
from planner.se3 import rotvec_to_matrix, transform_from_rotvec


def test_velocity_filter_recovers_a_constant_velocity_exactly() -> None:
    f = ConstantVelocityFilter(5)
    v = np.array([0.3, -0.1, 0.05])
    for k in range(10):
        out = f.add(k / 120, np.array([1.0, 2.0, 3.0]) + v * k / 120)
    np.testing.assert_allclose(out, v, atol=1e-12)
    assert f.add(0.0, np.zeros(3)) is not None  # an out-of-order stamp is ignored
    np.testing.assert_allclose(f.velocity(), v, atol=1e-12)


def test_frames_are_transformed_into_the_global_frame() -> None:
    T_O_G = transform_from_rotvec(np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, np.pi / 2]))
    task = TrackingTask(MockTracker(), T_O_G, 0.05, 5, EventLog(), Health())
    tracker: MockTracker = task.driver  # type: ignore[assignment]
    tracker.push_frame([BodySample("OBS", np.array([1.0, 0.0, 0.0]), np.eye(3), True)], device_time_s=0.0)
    world = task.ingest(tracker._frames.value)  # type: ignore[arg-type]
    body = world.bodies["OBS"]
    np.testing.assert_allclose(body.position, [0.1, 1.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(body.rotation, rotvec_to_matrix(np.array([0, 0, np.pi / 2])), atol=1e-12)
    assert body.valid and not body.lost


async def test_unseen_body_becomes_lost_then_recovers() -> None:
    events = EventLog()
    tracker = MockTracker()
    task = TrackingTask(tracker, np.eye(4), 0.05, 5, events, Health())
    runner = asyncio.create_task(task.run(), name="tracking:test")
    try:
        tracker.push_frame([BodySample("HAND", np.zeros(3), np.eye(3), True),
                            BodySample("OBS", np.ones(3), np.eye(3), True)])
        await asyncio.sleep(0.01)
        assert task.world.value.bodies["HAND"].valid  # type: ignore[union-attr]
        for _ in range(10):  # OBS keeps coming, HAND does not
            tracker.push_frame([BodySample("OBS", np.ones(3), np.eye(3), True)])
            await asyncio.sleep(1 / 120)
        hand = task.world.value.bodies["HAND"]  # type: ignore[union-attr]
        assert hand.lost and not hand.valid
        assert not task.world.value.bodies["OBS"].lost  # type: ignore[union-attr]
        assert any(e.message == "body HAND lost" for e in events.recent())
        tracker.push_frame([BodySample("HAND", np.zeros(3), np.eye(3), True)])
        await asyncio.sleep(0.01)
        assert not task.world.value.bodies["HAND"].lost  # type: ignore[union-attr]
        assert any(e.message == "body HAND recovered" for e in events.recent())
        await asyncio.sleep(0.12)  # the tracker goes silent: everything is lost
        assert all(b.lost for b in task.world.value.bodies.values())  # type: ignore[union-attr]
        assert any("tracker silent" in e.message for e in events.recent())
    finally:
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)


async def test_a_body_in_use_that_is_lost_is_an_error_naming_its_uses() -> None:
    """Two users say which bodies they use; losing one of those is an error that names them,
    losing a body nobody uses stays a warning; the uses are asked anew each time."""
    events = EventLog()
    task = TrackingTask(MockTracker(), np.eye(4), 0.05, 5, events, Health())
    uses = {"GLOVE": "hand HAND"}
    task.add_users(lambda: list(uses.items()))
    task.add_users(lambda: [("GLOVE", "automatic registration"), ("CATH", "catheter base")])
    assert task.in_use() == {"GLOVE": ["hand HAND", "automatic registration"], "CATH": ["catheter base"]}
    tracker: MockTracker = task.driver  # type: ignore[assignment]
    tracker.push_frame([BodySample(n, np.zeros(3), np.eye(3), True) for n in ("GLOVE", "CATH", "SPARE")])
    task.world.publish(task.ingest(tracker._frames.value))  # type: ignore[arg-type]
    uses.clear()
    task.world.publish(task._age(task.world.value, time.monotonic_ns() + 10**9))  # type: ignore[arg-type]
    lost = {e.data["body"]: e for e in events.recent() if "lost" in e.message}
    assert lost["CATH"].message == "body CATH lost while in use (catheter base)"
    assert lost["CATH"].level == "error" and lost["CATH"].data["in_use"] == ["catheter base"]
    assert lost["GLOVE"].message == "body GLOVE lost while in use (automatic registration)"
    assert lost["SPARE"].message == "body SPARE lost" and lost["SPARE"].level == "warning"


async def test_a_stalled_event_loop_is_not_a_silent_tracker() -> None:
    """After the loop stalls past the silence timeout, the frame that came during the stall and the
    timeout are due together and the timeout may run first: that is the loop's lateness, not the
    tracker's silence. (A stall with no frame behind it is silence: the last test above.)"""
    events = EventLog()
    tracker = MockTracker()
    task = TrackingTask(tracker, np.eye(4), 0.05, 5, events, Health())
    runner = asyncio.create_task(task.run(), name="tracking:test")
    loop = asyncio.get_running_loop()
    obs = [BodySample("OBS", np.ones(3), np.eye(3), True)]
    try:
        for _ in range(5):
            tracker.push_frame(obs)
            await asyncio.sleep(1 / 120)
        for _ in range(3):
            await asyncio.sleep(0)  # the task has read the frame and waits again, its timeout armed
            loop.call_later(0.04, tracker.push_frame, obs)  # a frame well within the 50 ms
            loop.call_soon(time.sleep, 0.1)  # ... but the loop is blocked past both
            await asyncio.sleep(0.12)
            tracker.push_frame(obs)
            await asyncio.sleep(1 / 120)
        assert not any("silent" in e.message or "lost" in e.message for e in events.recent()), \
            [e.message for e in events.recent()]
        assert task.world.value.frame_number == tracker._frame_number  # type: ignore[union-attr]
    finally:
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)
