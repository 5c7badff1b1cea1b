"""The daemon's figures in Prometheus' text exposition format (GET /metrics).

Gathered at scrape time, not kept up to date between scrapes: each arm's loop figures come over
its process's pipe (:meth:`ArmHandle.diagnostics`: the histograms its loop fills, see
armm_server/histogram.py), the rest from what the daemon holds. prometheus_client builds the
families and writes the format (its own parser reads it back in the tests). A scrape every few
seconds costs the daemon one round trip per arm.

Every name starts ``armm_``; units are in the name (seconds, amperes, metres); counters end in
``_total`` and restart from 0 when the loop statistics are reset (Prometheus treats a decrease as
a counter reset).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING, Any

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric

from ..arm import ArmState

if TYPE_CHECKING:
    from ..arms.handle import ArmHandle
    from ..events import EventLog
    from ..lag import LagProbe
    from ..tracking import TrackingTask
    from .catheter import CatheterService
    from .telemetry import Telemetry

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class Metrics:
    """Given what it reads: the arm handles, the devices (a callable: an arm's restart replaces
    its driver), the tracking task, the event log, the event loop's lag probe, the estop's latch,
    the telemetry service and the catheter service."""

    def __init__(self, *, arms: Mapping[str, ArmHandle], devices: Callable[[], Mapping[str, Any]],
                 tracking: TrackingTask, events: EventLog, lag: LagProbe, estop_latched: Callable[[], bool],
                 telemetry: Telemetry, catheter: CatheterService) -> None:
        self.arms = arms
        self.devices = devices
        self.tracking = tracking
        self.events = events
        self.lag = lag
        self.estop_latched = estop_latched
        self.telemetry = telemetry
        self.catheter = catheter

    async def exposition(self) -> bytes:
        """The page Prometheus scrapes."""
        names = list(self.arms)
        answers = await asyncio.gather(*(self.arms[n].diagnostics() for n in names))
        registry = CollectorRegistry(auto_describe=False)
        registry.register(_Families(list(_families(self, dict(zip(names, answers, strict=True))))))
        return generate_latest(registry)

class _Families:
    def __init__(self, families: list[Metric]) -> None:
        self.families = families

    def collect(self) -> Iterable[Metric]:
        return self.families


def _histogram(family: HistogramMetricFamily, labels: list[str], h: Mapping[str, Any] | None) -> None:
    if not h:
        return
    buckets = [("+Inf" if bound == float("inf") else repr(float(bound)), count) for bound, count in h["buckets"]]
    family.add_metric(labels, buckets, h["sum"])


def _families(self: Metrics, diagnostics: Mapping[str, dict]) -> Iterable[Metric]:
    yield from _arm_families(self, diagnostics)
    yield from _link_families(self)
    yield from _tracker_families(self)
    status = self.catheter.status()
    current = GaugeMetricFamily("armm_coil_current_amperes", "The coil current, measured (A).")
    current.add_metric([], status["coil_current_a"])
    target = GaugeMetricFamily("armm_coil_target_current_amperes", "The coil current asked of the amplifier (A).")
    target.add_metric([], status["target_current_a"])
    insertion = GaugeMetricFamily("armm_catheter_insertion_length_meters", "The insertion device's length (m).")
    insertion.add_metric([], status["insertion_length_mm"] / 1e3)
    yield from (current, target, insertion)
    estop = GaugeMetricFamily("armm_estop_latched", "1 while the emergency stop is latched.")
    estop.add_metric([], 1.0 if self.estop_latched() else 0.0)
    clients = GaugeMetricFamily("armm_websocket_clients", "Telemetry WebSocket clients connected.")
    clients.add_metric([], self.telemetry.clients)
    frames = CounterMetricFamily("armm_telemetry_frames", "Telemetry frames built.")
    frames.add_metric([], self.telemetry.frames_built)
    events = CounterMetricFamily("armm_events", "Events emitted, by source, kind and level.",
                                 labels=["source", "kind", "level"])
    for (source, kind, level), count in sorted(self.events.counts.items()):
        events.add_metric([source, kind, level], count)
    lag = GaugeMetricFamily("armm_event_loop_lag_seconds", "The daemon's event loop: how late its wake-ups "
                            "were over the recent window.", labels=["quantile"])
    for key, quantile in (("p50", "0.5"), ("p99", "0.99"), ("max", "1")):
        value = self.lag.summary()[key]
        if value is not None:
            lag.add_metric([quantile], value / 1e3)
    yield from (estop, clients, frames, events, lag)


def _arm_families(self: Metrics, diagnostics: Mapping[str, dict]) -> Iterable[Metric]:
    period = HistogramMetricFamily("armm_arm_loop_period_seconds", "Time between the robot states the loop "
                                   "answered (the loop's period).", labels=["arm"])
    step = HistogramMetricFamily("armm_arm_step_seconds", "Time from a robot state to its command.", labels=["arm"])
    latency = HistogramMetricFamily("armm_arm_frame_to_command_seconds", "A tracker frame's arrival → the first "
                                    "command computed from it.", labels=["arm"])
    cycles = CounterMetricFamily("armm_arm_cycles", "Control cycles run.", labels=["arm"])
    misses = CounterMetricFamily("armm_arm_deadline_misses", "Robot states without a fresh command before the "
                                 "next (overwritten unread, or answered after the next came).", labels=["arm"])
    late = CounterMetricFamily("armm_arm_late_periods", "States more than 1.5 periods after the previous.",
                               labels=["arm"])
    robot_missed = CounterMetricFamily("armm_arm_robot_missed_periods", "Controller periods for which no state "
                                       "arrived.", labels=["arm"])
    qp = CounterMetricFamily("armm_arm_qp_failures", "Steps whose QP was not solved (the arm held still).",
                             labels=["arm"])
    starts = CounterMetricFamily("armm_arm_process_starts", "Starts of the arm's control process.", labels=["arm"])
    state = GaugeMetricFamily("armm_arm_state", "1 for the arm's state, 0 for the others.", labels=["arm", "state"])
    for name, arm in self.arms.items():
        d = diagnostics[name]
        stats = d["stats"] or {}
        histograms = stats.get("histograms", {})
        _histogram(period, [name], histograms.get("period_s"))
        _histogram(step, [name], histograms.get("step_s"))
        _histogram(latency, [name], histograms.get("frame_to_command_s"))
        cycles.add_metric([name], stats.get("cycles", 0))
        misses.add_metric([name], d["skipped_samples"] + stats.get("answered_late", 0))
        late.add_metric([name], stats.get("late_periods", 0))
        robot_missed.add_metric([name], stats.get("robot_missed_periods", 0))
        qp.add_metric([name], d.get("qp_failures", 0))
        starts.add_metric([name], getattr(arm, "starts", 1))
        for s in ArmState:
            state.add_metric([name, str(s)], 1.0 if arm.state == s else 0.0)
    yield from (period, step, latency, cycles, misses, late, robot_missed, qp, starts, state)


def _link_families(self: Metrics) -> Iterable[Metric]:
    up = GaugeMetricFamily("armm_link_up", "1 while the device's link is connected.", labels=["device"])
    reconnects = CounterMetricFamily("armm_link_reconnects", "Times the link came back after the first.",
                                     labels=["device"])
    received = CounterMetricFamily("armm_link_received", "Packets (states, frames, replies) received.",
                                   labels=["device"])
    missed = CounterMetricFamily("armm_link_missed", "Requests with no (or a garbled) reply in time.",
                                 labels=["device"])
    links = {f"arm:{name}": arm.link() for name, arm in self.arms.items()}
    links.update({name: device.link.as_dict() for name, device in self.devices().items()
                  if not name.startswith("arm:")})
    for device, link in sorted(links.items()):
        up.add_metric([device], 1.0 if link.get("state") == "connected" else 0.0)
        reconnects.add_metric([device], link.get("reconnects", 0))
        received.add_metric([device], link.get("received", 0))
        missed.add_metric([device], link.get("missed", 0))
    yield from (up, reconnects, received, missed)


def _tracker_families(self: Metrics) -> Iterable[Metric]:
    tracking = self.tracking
    world = tracking.world.value
    rate = GaugeMetricFamily("armm_tracker_frame_rate_hertz", "Tracker frames received per second.")
    rate.add_metric([], tracking.driver.link.rates()[0])  # type: ignore[attr-defined]
    bodies = GaugeMetricFamily("armm_tracker_bodies", "Tracked bodies by what the tracker says of them now.",
                               labels=["state"])
    looks = {"visible": 0, "not_seen": 0, "lost": 0}
    for body in (world.bodies.values() if world is not None else ()):
        looks["lost" if body.lost else "visible" if body.valid else "not_seen"] += 1
    for look, n in looks.items():
        bodies.add_metric([look], n)
    silent = GaugeMetricFamily("armm_tracker_silent", "1 while no tracker frame comes (every body lost).")
    silent.add_metric([], 1.0 if tracking.silent else 0.0)
    yield from (rate, bodies, silent)
