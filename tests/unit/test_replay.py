"""The replay tracker against a recording written by the recorder's writer."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

import numpy as np
import pytest

from armm_server.services import recording_topics as topics
from armm_server.services.mcap_file import RecordingWriter, json_topic
from drivers.base import BodySample, LinkState, TrackerFrame
from drivers.config import ReplayTrackerDriverConfig
from drivers.replay import ReplayTracker


def recording(tmp_path: Path, frames: int) -> Path:
    w = RecordingWriter(tmp_path, "r", max_file_bytes=10**9, chunk_s=0.5, chunk_bytes=1 << 20, compression="zstd",
                        queue_limit=10_000, metadata={}, attachments={})
    for k in range(frames):
        body = BodySample("OBS", np.array([0.01 * k, 0.2, 0.3]), np.eye(3), k % 5 != 4, 1e-4)
        w.put(topics.TRACKER, 10**9 + k * 10**7, TrackerFrame(100 + k, 5.0 + 0.01 * k, k, (body,)))
    w.close()
    return tmp_path / "r-0001.mcap"


async def test_every_frame_in_order_then_the_link_is_lost_at_the_end(tmp_path: Path) -> None:
    path = recording(tmp_path, 30)
    tracker = ReplayTracker(ReplayTrackerDriverConfig(kind="replay", file=str(path), speed=2.0))
    await tracker.connect()
    try:
        got = []
        while tracker.link.state == LinkState.CONNECTED or tracker.frame_waiting():
            with contextlib.suppress(TimeoutError):
                got.append(await asyncio.wait_for(tracker.next_frame(), 0.1))
        assert tracker.link.last_error == "the recording ended" and tracker.played == 30
        assert len(got) + tracker.link.skipped == 30 and len(got) >= 15  # a frame not read in time: skipped
        k = [round(f.bodies[0].position[0] / 0.01) for f in got]
        assert k == sorted(set(k))  # in order, none twice
        assert all(f.bodies[0].valid == (i % 5 != 4) for f, i in zip(got, k, strict=True))
        stamps = [f.device_time_s for f in got]
        assert np.allclose(np.diff(stamps), np.diff(k) * 0.01 / 2.0)  # the recorded spacing, twice as fast
    finally:
        await tracker.close()


async def test_start_s_skips_the_beginning_and_a_file_without_frames_is_refused(tmp_path: Path) -> None:
    path = recording(tmp_path, 30)
    tracker = ReplayTracker(ReplayTrackerDriverConfig(kind="replay", file=str(path), speed=1.0, start_s=0.095))
    await tracker.connect()
    first = await asyncio.wait_for(tracker.next_frame(), 5.0)
    await tracker.close()
    assert round(first.bodies[0].position[0], 6) == 0.1  # frames from 0.095 s on: the 11th
    other = tmp_path / "other"
    other.mkdir()
    w = RecordingWriter(other, "e", max_file_bytes=10**9, chunk_s=0.5, chunk_bytes=1 << 20, compression="zstd",
                        queue_limit=100, metadata={}, attachments={})
    w.put(json_topic("/events", "armm.Event", {"type": "object"}), 1, {"message": "nothing tracked"})
    w.close()
    empty = ReplayTracker(ReplayTrackerDriverConfig(kind="replay", file=str(other / "e-0001.mcap")))
    with pytest.raises(ConnectionError, match="/tracker/frames"):
        await empty.connect()
    assert empty.link.state == LinkState.LOST
