"""The simulators' clock: call a tick on an absolute schedule on the event loop.

Late ticks do not accumulate drift: a tick more than one period late drops the missed ones (the
next deadline restarts from now) and counts an overrun, rather than bunching ticks together.
A simulated controller still moves its arm through the periods it missed (:class:`PeriodCounter`):
a real one never stops its physics because the host was busy, so the robot's time and motion
follow the wall clock and only the states of the missed periods are lost.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable


async def paced(period: float, tick: Callable[[], None], late: Callable[[float], None] | None = None,
                overrun: Callable[[], None] | None = None) -> None:
    """Tick every ``period`` seconds until cancelled; ``late(seconds)`` hears of every late tick,
    ``overrun()`` of every tick more than a period late."""
    loop = asyncio.get_running_loop()
    deadline = loop.time()
    while True:
        deadline += period
        delay = deadline - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        else:
            if late is not None:
                late(-delay)
            if -delay > period:
                if overrun is not None:
                    overrun()
                deadline = loop.time()
            await asyncio.sleep(0)
        tick()


class PeriodCounter:
    """How many controller periods have passed since the last tick, from the monotonic clock.

    At most ``max_periods`` at once (a host stalled for longer loses the rest of the time, as a
    robot whose controller froze would); at least one."""

    def __init__(self, period: float, max_periods: int = 50, clock: Callable[[], float] = time.monotonic) -> None:
        self.period = period
        self.max_periods = max_periods
        self._clock = clock
        self._last = clock()

    def __call__(self) -> int:
        now = self._clock()
        periods = min(self.max_periods, max(1, round((now - self._last) / self.period)))
        self._last += periods * self.period
        if now - self._last > self.period:  # further behind than one tick may cover: that time is lost
            self._last = now
        return periods
