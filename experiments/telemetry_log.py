"""What an experiment keeps of the daemon's telemetry stream (``/ws/telemetry``, docs/api.md).

A thread reads the frames (30 Hz by default) while the experiment runs and keeps, per frame, what
the report and its plots need: each arm's TCP by its joints, its joint velocities measured and
commanded, the planner's TCP velocity, its state and its clearance to each obstacle; the tracked
bodies. Every row carries the experiment's label of the moment (``label``), so that figures can
be taken per trajectory, per trial, per branch.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from websockets.exceptions import WebSocketException
from websockets.sync.client import connect


@dataclass
class Row:
    t: float  # s, the frame's stamp (the daemon's monotonic clock)
    label: tuple
    arms: dict[str, dict[str, Any]]
    bodies: dict[str, list[float] | None]  # name → position (mm), None when not valid
    world_t: float | None = None  # s, the tracker frame's arrival (the same clock)


@dataclass
class TelemetryLog:
    url: str
    token: str
    rows: list[Row] = field(default_factory=list)
    label: tuple = ()
    error: str | None = None
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> TelemetryLog:
        self._thread = threading.Thread(target=self._run, name="telemetry-log", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 10.0
        while not self.rows and self.error is None and time.monotonic() < deadline:
            time.sleep(0.05)
        if not self.rows:
            raise RuntimeError(f"no telemetry from {self.url}: {self.error or 'nothing within 10 s'}")
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _ws_url(self) -> str:
        parts = urlsplit(self.url)
        scheme = "wss" if parts.scheme == "https" else "ws"
        return urlunsplit((scheme, parts.netloc, "/ws/telemetry", "", ""))

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                with connect(self._ws_url(), additional_headers={"Authorization": f"Bearer {self.token}"},
                             max_size=None, open_timeout=10) as socket:
                    while not self._stop.is_set():
                        with contextlib.suppress(TimeoutError):
                            self._keep(json.loads(socket.recv(timeout=0.5)))
            except (OSError, WebSocketException) as exc:
                self.error = f"{type(exc).__name__}: {exc}"
                self._stop.wait(0.5)  # then again: a frame gap, not the end of the record

    def _keep(self, frame: dict) -> None:
        arms = {}
        for arm in frame.get("arms", []):
            planner = arm.get("planner") or {}
            sample_ns = arm.get("sample_ns")
            arms[arm["name"]] = {"tcp_mm": (arm.get("tcp") or {}).get("position_mm"),
                                 "sample_t": None if sample_ns is None else sample_ns / 1e9,
                                 "rotvec": (arm.get("tcp") or {}).get("rotvec_rad"),
                                 "qd": arm.get("qd_rad_s"), "qd_cmd": planner.get("qd_cmd_rad_s"),
                                 "v_e_mm_s": planner.get("v_e_mm_s"), "v_a_mm_s": planner.get("v_a_mm_s"),
                                 "v_r_mm_s": planner.get("v_r_mm_s"),
                                 "position_error_mm": planner.get("position_error_mm"),
                                 "angle_error_deg": planner.get("angle_error_deg"),
                                 "rows": planner.get("rows"), "active_rows": planner.get("active_rows"),
                                 "state": arm.get("state"), "reason": arm.get("reason"),
                                 "clearances_mm": arm.get("clearances_mm") or {}}
        world = frame.get("world") or {}
        bodies = {b["name"]: (b["position_mm"] if b.get("valid") else None) for b in world.get("bodies", [])}
        world_t = world["stamp_ns"] / 1e9 if world.get("stamp_ns") else None
        self.rows.append(Row(frame["stamp_ns"] / 1e9, self.label, arms, bodies, world_t))

    def labelled(self, predicate) -> list[Row]:
        return [r for r in self.rows if predicate(r.label)]
