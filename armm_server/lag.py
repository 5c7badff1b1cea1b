"""How late the daemon's event loop wakes: the one figure that says whether the API, telemetry and
the services are being served on time (a 40 ms plan on the loop shows as a 40 ms lag).

A task sleeps ``period_s`` again and again and records by how much each wake-up came late; the
diagnostics report the percentiles over the recent window.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np


class LagProbe:
    WINDOW = 4096  # wake-ups kept: 41 s at 10 ms

    def __init__(self, period_s: float = 0.01) -> None:
        self.period_s = period_s
        self.reset()

    def reset(self) -> None:
        self._lags = np.zeros(self.WINDOW)
        self.count = 0

    async def run(self, beat=None) -> None:
        period_ns = int(self.period_s * 1e9)
        while True:
            before = time.monotonic_ns()
            await asyncio.sleep(self.period_s)
            late = time.monotonic_ns() - before - period_ns
            self._lags[self.count % self.WINDOW] = max(late, 0) / 1e6
            self.count += 1
            if beat is not None:
                beat()

    def summary(self) -> dict:
        window = self._lags[: min(self.count, self.WINDOW)]
        if window.size == 0:
            return {"p50": None, "p99": None, "max": None, "samples": 0}
        p50, p99 = np.percentile(window, [50, 99])
        return {"p50": round(float(p50), 3), "p99": round(float(p99), 3), "max": round(float(window.max()), 3),
                "samples": int(window.size)}
