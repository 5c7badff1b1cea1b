"""A cumulative histogram of the kind Prometheus exposes: counts per bucket, their sum and count.

Written here, not taken from prometheus_client: its Histogram takes a lock and keeps its values
in the process that records them, while the samples here are recorded on an arm's control loop
(500 times a second, in a process of its own) and exposed by the daemon, which asks for them at
scrape time over the arm process's pipe. :meth:`record` is a bisection over a few bounds and two
additions: no allocation, no lock (one writer: the loop)."""

from __future__ import annotations

from bisect import bisect_left
from collections.abc import Sequence


class Histogram:
    def __init__(self, bounds: Sequence[float]) -> None:
        if list(bounds) != sorted(set(bounds)) or not bounds:
            raise ValueError("a histogram's bounds must be increasing")
        self.bounds = tuple(float(b) for b in bounds)
        self.reset()

    def reset(self) -> None:
        self.counts = [0] * (len(self.bounds) + 1)  # the last: above every bound
        self.sum = 0.0
        self.count = 0

    def record(self, value: float) -> None:
        self.counts[bisect_left(self.bounds, value)] += 1  # a value on a bound counts in that bucket (le)
        self.sum += value
        self.count += 1

    def as_dict(self) -> dict:
        """``buckets``: [upper bound, samples at or below it] (cumulative), the last bound +Inf."""
        running, buckets = 0, []
        for bound, n in zip((*self.bounds, float("inf")), self.counts, strict=True):
            running += n
            buckets.append([bound, running])
        return {"buckets": buckets, "sum": self.sum, "count": self.count}


# bounds in seconds for the control loop (a 2 ms period at 500 Hz, 8 ms at 125 Hz)
PERIOD_BOUNDS_S = (0.001, 0.0015, 0.0019, 0.0021, 0.0025, 0.003, 0.004, 0.006, 0.0081, 0.01, 0.02, 0.05, 0.1, 0.5)
STEP_BOUNDS_S = (0.0001, 0.0002, 0.0003, 0.0005, 0.00075, 0.001, 0.0015, 0.002, 0.004, 0.008, 0.02, 0.1)
LATENCY_BOUNDS_S = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.05, 0.1)
