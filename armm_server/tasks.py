"""Ending the daemon's own asyncio tasks: cancel them and wait until they have finished their
``finally`` blocks (a task merely cancelled may still be running when its owner closes the
devices it uses, or be left behind by a shutdown)."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Iterable


async def cancel_and_wait(tasks: Iterable[asyncio.Task | None]) -> None:
    """Cancel every task given (None and finished ones are skipped) and wait for all of them; what
    they raise on the way out is theirs to report, not the caller's."""
    pending = [t for t in tasks if t is not None and not t.done()]
    for task in pending:
        task.cancel()
    await asyncio.gather(*pending, return_exceptions=True)


#: How a service starts a task on request under the daemon's supervision (``System.start_job``):
#: ``start_job(name, component, run)`` → the task, which the service keeps to cancel and wait for.
JobStarter = Callable[[str, str | None, Callable[[], Awaitable[None]]], asyncio.Task]
