"""Latency figures in one shape (ms) for the diagnostics of both kinds of arm handle."""

from __future__ import annotations

import numpy as np


def latency_summary_ms(latencies_ns: np.ndarray) -> dict | None:
    """p50/p99/max in ms of the latencies given (ns); None when there are none."""
    if latencies_ns.size == 0:
        return None
    ms = latencies_ns / 1e6
    return {"p50": round(float(np.percentile(ms, 50)), 4), "p99": round(float(np.percentile(ms, 99)), 4),
            "max": round(float(ms.max()), 4), "samples": int(ms.size)}
