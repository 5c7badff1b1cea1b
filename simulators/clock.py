"""The simulators' clock: call a tick on an absolute schedule on the event loop.

Late ticks do not accumulate drift: a tick more than one period late drops the missed ones (the
next deadline restarts from now) and counts an overrun, rather than bunching ticks together.
"""

from __future__ import annotations

import asyncio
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
