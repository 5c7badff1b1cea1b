"""The shared reconnect policy and the latest-value reader every driver uses."""

from __future__ import annotations

import pytest

from drivers.base import LinkHealth
from drivers.latest import Latest, LatestReader
from drivers.reconnect import Backoff


def test_backoff_doubles_to_its_cap_and_starts_again_once_the_link_holds() -> None:
    backoff = Backoff(0.2, 1.0)
    assert [backoff.next() for _ in range(5)] == [0.2, 0.4, 0.8, 1.0, 1.0]
    assert backoff.attempts == 5
    backoff.reset()
    assert backoff.next() == 0.2 and backoff.attempts == 1
    with pytest.raises(ValueError):
        Backoff(2.0, 1.0)


async def test_latest_reader_returns_the_newest_and_counts_what_it_skipped() -> None:
    link = LinkHealth()
    source: Latest[int] = Latest()
    reader = LatestReader(source, link)
    assert not reader.waiting()
    source.publish(1)
    assert reader.waiting() and await reader.next() == 1 and link.skipped == 0
    for value in (2, 3, 4):
        source.publish(value)
    assert await reader.next() == 4 and link.skipped == 2  # 2 and 3 never got a command of their own
    assert not reader.waiting()
