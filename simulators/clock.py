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

    At least one, at most ``max_periods`` (100 ms at 500 Hz): the lateness of a busy host is
    caught up, a longer stall loses the rest of its time (the simulated robot runs behind the
    wall clock then). The price: a command held through the periods a busy simulator missed moves
    the arm further than the step that computed it allowed for (a real controller never stalls),
    and an arm driven onto a joint limit can cross it: on a 2-core host whose simulator ticks at
    ≈ 80 Hz, the UR10 on its way to a coil pose that winds joint 4 to −2π ends in a protective
    stop once in a bench run, with a cap of 50, 25 or 5 alike; without the catch-up it does not,
    but the simulated robot then runs at a fraction of real time."""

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
