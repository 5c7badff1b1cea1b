"""One reconnect policy for every driver that keeps a link (aioesphomeapi's shape): wait, try,
double the wait up to a cap, start again from the first wait once the link holds."""

from __future__ import annotations


class Backoff:
    def __init__(self, first_s: float, cap_s: float) -> None:
        if first_s <= 0 or cap_s < first_s:
            raise ValueError(f"backoff needs 0 < first ({first_s}) ≤ cap ({cap_s})")
        self.first_s = first_s
        self.cap_s = cap_s
        self.wait_s = first_s
        self.attempts = 0

    def next(self) -> float:
        """The wait before the next attempt (and the one after it doubles, capped)."""
        wait = self.wait_s
        self.wait_s = min(2 * self.wait_s, self.cap_s)
        self.attempts += 1
        return wait

    def reset(self) -> None:
        """The link holds again."""
        self.wait_s = self.first_s
        self.attempts = 0
