"""A latest-value holder with a version number: how tasks hand each other data.

A reader that falls behind gets the newest value and skips what it missed; nothing ever queues
without bound. Single event loop only (no locks): publish from the loop's thread.
"""

from __future__ import annotations

import asyncio
from typing import Generic, TypeVar

T = TypeVar("T")


class Latest(Generic[T]):
    def __init__(self, value: T | None = None) -> None:
        self._value = value
        self._version = 0 if value is None else 1
        self._changed = asyncio.Event()

    @property
    def version(self) -> int:
        return self._version

    @property
    def value(self) -> T | None:
        return self._value

    def publish(self, value: T, superseded: int = 0) -> int:
        """``value`` the newest; ``superseded``: how many older values came with it that no reader
        will see (they count in the version, so a reader counts them as skipped)."""
        self._value = value
        self._version += 1 + superseded
        changed, self._changed = self._changed, asyncio.Event()
        changed.set()
        return self._version

    async def wait_newer(self, version: int) -> tuple[int, T]:
        """The first value with a version above ``version`` (returns at once if there is one)."""
        while self._version <= version:
            await self._changed.wait()
        return self._version, self._value  # type: ignore[return-value]


class LatestReader(Generic[T]):
    """The one reader of a device's latest-value holder (an arm's states, a tracker's frames):
    each read returns the newest value and counts the ones it never saw into ``link.skipped``
    (robot states that got no command of their own). One class for every driver and stand-in,
    so the deadline-miss figure means the same everywhere."""

    def __init__(self, source: Latest[T], link: object) -> None:
        self.source = source
        self.link = link
        self._read_version = 0

    async def next(self) -> T:
        version, value = await self.source.wait_newer(self._read_version)
        if self._read_version:
            self.link.skipped += version - self._read_version - 1  # type: ignore[attr-defined]
        self._read_version = version
        return value

    def waiting(self) -> bool:
        """A value arrived that :meth:`next` has not returned yet."""
        return self.source.version > self._read_version
