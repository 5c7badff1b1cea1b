"""The loop's cumulative histogram, against counts made by hand and Prometheus' own parser."""

from __future__ import annotations

import numpy as np
import pytest
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import HistogramMetricFamily
from prometheus_client.parser import text_string_to_metric_families

from armm_server.histogram import Histogram


def test_counts_are_cumulative_a_value_on_a_bound_counts_below_it_and_the_rest_above_all() -> None:
    h = Histogram([0.001, 0.002, 0.005])
    for v in (0.0005, 0.001, 0.0015, 0.002, 0.004, 0.5, 0.0):
        h.record(v)
    d = h.as_dict()
    assert d["buckets"] == [[0.001, 3], [0.002, 5], [0.005, 6], [float("inf"), 7]]
    assert d["count"] == 7 and d["sum"] == pytest.approx(0.509)
    h.reset()
    assert h.as_dict()["buckets"][-1] == [float("inf"), 0]
    with pytest.raises(ValueError):
        Histogram([0.002, 0.001])


def test_random_samples_match_numpy_and_read_back_through_the_exposition_format() -> None:
    rng = np.random.default_rng(3)
    bounds = [0.0005, 0.001, 0.002, 0.004, 0.008]
    values = rng.exponential(0.002, 5000)
    h = Histogram(bounds)
    for v in values:
        h.record(float(v))
    d = h.as_dict()
    for bound, count in d["buckets"]:
        assert count == int((values <= bound).sum())

    class Collected:
        def collect(self):
            family = HistogramMetricFamily("armm_test_seconds", "test", labels=["arm"])
            family.add_metric(["ur10"], [("+Inf" if b == float("inf") else repr(b), c) for b, c in d["buckets"]],
                              d["sum"])
            return [family]

    registry = CollectorRegistry(auto_describe=False)
    registry.register(Collected())
    parsed = next(text_string_to_metric_families(generate_latest(registry).decode()))
    buckets = {s.labels["le"]: s.value for s in parsed.samples if s.name.endswith("_bucket")}
    assert buckets["0.002"] == int((values <= 0.002).sum()) and buckets["+Inf"] == 5000
    count = next(s.value for s in parsed.samples if s.name.endswith("_count"))
    assert count == 5000
