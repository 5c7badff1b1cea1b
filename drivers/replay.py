"""The ``replay`` tracker: a recording's tracker frames played back into the daemon.

It reads the ``/tracker/frames`` topic of an MCAP recording (the frames as the tracker sent them,
in {O}) and hands them to the daemon at their recorded spacing (by the tracker's own clock),
``speed`` times faster, stamped with their arrival now — so a lab run's tracking drives the
simulated arms again, through the same tracking task, registration and planner. At the end of
the file it starts again (``loop``) or says the link is lost ("the recording ended"): the
tracking task then finds the tracker silent and every body lost, as with a real tracker gone.
A file without that topic, or one that cannot be read, is a connect error naming it.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .base import BodySample, LinkHealth, LinkState, TrackerDriver, TrackerFrame
from .config import ReplayTrackerDriverConfig
from .latest import Latest, LatestReader

TOPIC = "/tracker/frames"


def read_frames(path: str | Path, start_s: float = 0.0) -> Iterator[tuple[float, int, list[BodySample]]]:
    """(device time s, frame number, bodies) of each recorded tracker frame, in order, from
    ``start_s`` after the first (a recording's unfinished last chunk ends the frames early)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    first: float | None = None
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        try:
            for _schema, _channel, message in reader.iter_messages(topics=[TOPIC], log_time_order=False):
                frame = json.loads(message.data)
                t = float(frame["device_time_s"])
                first = t if first is None else first
                if t - first < start_s:
                    continue
                bodies = [BodySample(b["name"], np.array(b["position_m"], dtype=float),
                                     np.array(b["rotation"], dtype=float).reshape(3, 3), bool(b["valid"]),
                                     float(b.get("mean_error_m", 0.0))) for b in frame["bodies"]]
                yield t, int(frame["frame_number"]), bodies
        except (McapError, EOFError, ValueError, KeyError) as error:
            if first is None:
                raise ValueError(f"{path}: no readable {TOPIC} ({type(error).__name__}: {error})") from None


class ReplayTracker(TrackerDriver):
    def __init__(self, config: ReplayTrackerDriverConfig, context: object = None) -> None:
        self.config = config
        self.link = LinkHealth()
        self.rate_hz = config.rate_hz
        self._frames: Latest[TrackerFrame] = Latest()
        self._reader = LatestReader(self._frames, self.link)
        self._task: asyncio.Task | None = None
        self.played = 0
        self.passes = 0

    async def connect(self) -> None:
        path = Path(self.config.file).expanduser()
        try:
            frames = read_frames(path, self.config.start_s)
            first = next(frames)
        except (OSError, ValueError, StopIteration) as error:
            message = f"{path}: {error}" if not isinstance(error, StopIteration) else f"{path}: no {TOPIC} frames"
            self.link.set(LinkState.LOST, message)
            raise ConnectionError(message) from None
        self.link.set(LinkState.CONNECTED)
        self._task = asyncio.get_running_loop().create_task(self._play(first, frames), name="tracker:replay")

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None
        self.link.set(LinkState.DISCONNECTED)

    async def _play(self, first: tuple[float, int, list[BodySample]],
                    frames: Iterator[tuple[float, int, list[BodySample]]]) -> None:
        speed = self.config.speed
        number = 0
        while True:
            self.passes += 1
            t0, wall0 = first[0], time.monotonic()
            item: tuple[float, int, list[BodySample]] | None = first
            while item is not None:
                t, _recorded_number, bodies = item
                delay = wall0 + (t - t0) / speed - time.monotonic()
                # never a burst without yielding: the tracking task reads each frame (a frame it
                # did not read before the next is counted skipped, as with a real tracker)
                await asyncio.sleep(max(delay, 0.0))
                number += 1
                self._frames.publish(TrackerFrame(number, wall0 + (t - t0) / speed, time.monotonic_ns(),
                                                  tuple(bodies)))
                self.played += 1
                item = next(frames, None)
            if not self.config.loop:
                self.link.set(LinkState.LOST, "the recording ended")
                return
            frames = read_frames(self.config.file, self.config.start_s)
            first = next(frames)

    async def next_frame(self) -> TrackerFrame:
        frame = await self._reader.next()
        self.link.received += 1
        return frame

    def frame_waiting(self) -> bool:
        return self._reader.waiting()
