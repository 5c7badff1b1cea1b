"""Experiment 1 of the paper: magnetic actuation in the arterial mockup (``armm-experiment 1``).

The mockup — a main vessel (the aorta) with seven branches at known take-off angles, on a base
plate — is held by the UR5 and registered as an obstacle that the UR5 carries (the UR10 avoids
it, the UR5 does not). The catheter runs in the aorta: the daemon is told so
(``PUT /api/v1/catheter/route``: the segment's base on the mockup, advancing with the insertion).
For each trajectory and trial, from its home pose, the UR10 takes the coil to the pose opposite
each branch in turn (``POST /api/v1/catheter/deflect``: the daemon plans the pose and the
current, moves the coil there through its obstacle-aware planner with the current at 0, then
ramps it), after the CID has fed the catheter until the bending segment starts at that branch's
take-off. Trajectory 1: the mockup still; 2: breathing horizontally (towards the coil); 3:
breathing vertically — a 5 mm sine the UR5 follows (targets streamed to it), as the paper's
respiratory motion. Three trials each.

Recorded per branch and trial: the coil pose error, the current, the field at the tip, the
commanded tip angle beside the achieved one (on the simulated hardware, the simulation's true
tip: ``GET /api/v1/sim/catheter``) and the daemon's prediction, the insertion error, the time,
and the UR10's least clearance to the mockup. Per trajectory, from the telemetry stream: Table
2's rows — the UR10's tool as tracked against its TCP by the encoders (max, mean, RMS) and the
planner's error (the TCP against where the commanded velocity of the frame before would have
taken it; and the joints' velocity against the command) — beside the paper's figures.

Everything goes through the daemon's public API (experiments/client.py). On the simulated
hardware the experiment also puts the mockup on the UR5 (``/api/v1/sim/bodies``, carried by it)
and takes its geometry from the simulation; on real hardware the mockup is a tracked body of the
same name whose geometry is the protocol's.

Geometry (mm). The UR5 holds the mockup with its TCP at ``hold_mm``, pointing down. The mockup's
frame is {G}-aligned there: its origin (the tracked body's) is the top corner of the base plate
farthest from {G}'s origin — where Algorithm 1 expects an object's marker — so the registered
box is the plate. The aorta runs along +y 60 mm in front of the plate (towards the UR10), the
catheter bending in the horizontal plane towards the UR10; the branches take off along it at
``takeoffs_mm`` from its mouth.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np

from planner.se3 import matrix_to_rotvec, rotvec_to_matrix

from .client import ApiRefused, Daemon
from .telemetry_log import TelemetryLog

MOCKUP = "MOCKUP"
PAPER_TABLE2 = {  # the paper's Table 2, experiment 1 (mm): ε_m, ε_σ (mean), ε_RMS
    "tracking": {1: (3.79, 2.92, 2.99), 2: (2.15, 1.65, 1.82), 3: (2.58, 1.98, 2.07)},
    "planner": {1: (2.49, 1.25, 1.55), 2: (2.56, 1.06, 1.45), 3: (2.42, 1.85, 1.90)},
}


@dataclass(frozen=True)
class MagneticProtocol:
    branches_deg: tuple[float, ...] = (15.0, 23.0, 31.0, 39.0, 47.0, 55.0, 63.0)
    takeoffs_mm: tuple[float, ...] = (20.0, 40.0, 60.0, 80.0, 100.0, 120.0, 140.0)  # along the aorta
    trajectories: tuple[int, ...] = (1, 2, 3)
    trials: int = 3
    branches: tuple[int, ...] | None = None  # indices of the branches visited (None: all)
    hold_mm: tuple[float, float, float] = (250.0, 0.0, 450.0)  # the UR5's TCP holding the mockup
    marker_mm: tuple[float, float, float] = (260.0, 100.0, 370.0)  # the mockup's body origin there, {G}
    plate_dims_mm: tuple[float, float, float] = (20.0, 200.0, 120.0)  # the base plate: the registered box
    entry_mm: tuple[float, float, float] = (-80.0, -200.0, -60.0)  # the aorta's mouth, mockup frame
    direction: tuple[float, float, float] = (0.0, 1.0, 0.0)  # the aorta, mockup frame
    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)  # the bending plane's normal, mockup frame
    entry_length_mm: float = 20.0  # inserted length at which the tip reaches the aorta's mouth
    breathing_mm: float = 5.0
    breathing_period_s: float = 4.0
    breathing_axes: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    stream_hz: float = 5.0  # the UR5's breathing targets
    standoffs_mm: tuple[float, ...] = (30.0, 25.0, 20.0)  # tried in turn when the current limit binds
    approach_mm: float = 150.0  # from home, the coil first goes this far back along its axis from the pose
    hold_s: float = 4.0  # the tip observed this long once the current holds (a whole breath)
    insert_speed_mm_s: float = 10.0
    reached_deg: float = 3.0  # the achieved angle within this of the branch's: in the branch

    def visited(self) -> list[int]:
        return list(range(len(self.branches_deg))) if self.branches is None else list(self.branches)


@dataclass
class BranchResult:
    trajectory: int
    trial: int
    branch: int  # 1..7
    angle_deg: float
    takeoff_mm: float
    insertion_commanded_mm: float | None = None
    insertion_mm: float | None = None
    insertion_error_pct: float | None = None
    standoff_mm: float | None = None
    current_a: float | None = None
    field_mt: float | None = None  # planned, at the predicted tip
    field_at_tip_mt: float | None = None  # truth (simulated), mean over the hold
    coil_planned_mm: list[float] | None = None
    tip_planned_mm: list[float] | None = None  # where the plan has the bent tip
    coil_reached_mm: list[float] | None = None
    coil_error_mm: float | None = None
    coil_angle_error_deg: float | None = None
    predicted_deg: float | None = None  # the daemon's, at the measured current
    achieved_deg: float | None = None  # truth (simulated), mean over the hold
    achieved_span_deg: list[float] | None = None  # its least and largest over the hold
    angle_error_deg: float | None = None
    in_branch: bool | None = None
    min_clearance_mm: float | None = None  # the UR10 to the mockup's box, over its move and the hold
    seconds: float = 0.0
    refused: str | None = None


class Breathing:
    """The UR5 follows a sine about its holding pose: targets streamed at ``rate_hz``."""

    def __init__(self, daemon: Daemon, centre_mm: np.ndarray, rotvec: list[float], axis: np.ndarray,
                 amplitude_mm: float, period_s: float, rate_hz: float) -> None:
        self.d, self.centre, self.rotvec = daemon, centre_mm, rotvec
        self.axis, self.amplitude, self.period, self.rate = axis, amplitude_mm, period_s, rate_hz
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="breathing", daemon=True)

    def start(self) -> Breathing:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        started = time.monotonic()
        while not self._stop.wait(1.0 / self.rate):
            phase = 2.0 * math.pi * (time.monotonic() - started) / self.period
            at = self.centre + self.amplitude * math.sin(phase) * self.axis
            try:
                self.d.post("/api/v1/arms/ur5/target", {"position_mm": at.tolist(), "rotvec_rad": self.rotvec})
            except (ApiRefused, OSError, httpx.TransportError) as exc:  # an estop: the experiment sees it
                self.error = str(exc)
                return


class MagneticExperiment:
    """Runs the experiment against ``daemon``; ``progress(done, total, what)`` as it goes;
    ``should_stop()`` raises to end it early (Ctrl-C)."""

    def __init__(self, daemon: Daemon, protocol: MagneticProtocol, out_dir: Path, simulated: bool,
                 progress: Callable[[int, int, str], None], should_stop: Callable[[], None],
                 url: str, token: str) -> None:
        self.d = daemon
        self.p = protocol
        self.out = out_dir
        self.simulated = simulated
        self.progress = progress
        self.should_stop = should_stop
        self.url, self.token = url, token
        self.results: list[BranchResult] = []
        self.home: dict[str, dict] = {}
        self.geometry: dict = {}
        self.route_before: dict | None = None
        self.segment_mm = 60.0
        self.sphere: dict | None = None
        self.box_vertices: list | None = None
        self.log: TelemetryLog | None = None
        self.breathing: Breathing | None = None
        self._placed_body = False
        self._registered = False
        self._at_home = False

    # ---- the room ----------------------------------------------------------------------------------

    def set_up(self) -> None:
        """The arms' homes; the UR5 to the holding pose; the mockup on it (simulated: put there),
        registered as the UR5's payload; the catheter's route along its aorta; the telemetry."""
        for arm in ("ur10", "ur5"):
            self.home[arm] = self.d.arm(arm)["tcp"]
        self.log = TelemetryLog(self.url, self.token).start()
        self.log.label = ("setup",)
        self.d.post("/api/v1/catheter/release")
        self._feed_to(0.0)  # the catheter out: it goes in along the aorta once the mockup is there
        self.d.move("ur5", list(self.p.hold_mm), self.home["ur5"]["rotvec_rad"], should_stop=self.should_stop)
        self.geometry = {"entry_mm": list(self.p.entry_mm), "direction": list(self.p.direction),
                         "normal": list(self.p.normal), "entry_length_mm": self.p.entry_length_mm}
        if self.simulated:
            truth = self.d.get("/api/v1/sim/catheter")
            self.geometry = {k: truth["mockup"][k] for k in ("entry_mm", "direction", "normal", "entry_length_mm")}
            if truth["mockup"]["body"] != MOCKUP:
                raise RuntimeError(f"the simulation's mockup is body {truth['mockup']['body']!r}, not {MOCKUP}")
            if MOCKUP not in {b["name"] for b in self.d.get("/api/v1/sim/bodies")}:
                tcp = self.d.arm("ur5")["tcp"]
                R_tcp = rotvec_to_matrix(tcp["rotvec_rad"])
                offset = R_tcp.T @ (np.array(self.p.marker_mm) - np.array(tcp["position_mm"]))
                self.d.post("/api/v1/sim/bodies", {"name": MOCKUP, "position_mm": offset.tolist(),
                                                   "rotvec_rad": matrix_to_rotvec(R_tcp.T).tolist(),
                                                   "carried_by": "ur5"})
                self._placed_body = True
        self.d.wait_tracked(MOCKUP)
        objects = {o["label"] for o in self.d.get("/api/v1/objects")}
        if MOCKUP not in objects:
            self.d.post("/api/v1/objects", {"label": MOCKUP, "body": MOCKUP, "kind": "dynamic",
                                            "dims_mm": list(self.p.plate_dims_mm), "carried_by": "ur5"})
            self._registered = True
        described = self.d.get(f"/api/v1/objects/{MOCKUP}")
        self.sphere, self.box_vertices = described.get("sphere"), described.get("obb_vertices_mm")
        self.route_before = self.d.get("/api/v1/catheter/route")
        self.segment_mm = float(self.route_before["segment_length_mm"])
        e1 = np.array(self.geometry["direction"], dtype=float)
        e1 /= np.linalg.norm(e1)
        base_at_zero = np.array(self.geometry["entry_mm"]) - (self.geometry["entry_length_mm"] + self.segment_mm) * e1
        self.d.call("PUT", "/api/v1/catheter/route", json={
            "anchor_body": MOCKUP, "anchor_position_mm": base_at_zero.tolist(), "base_direction": e1.tolist(),
            "bending_normal": self.geometry["normal"], "follows_insertion": True})

    def tear_down(self) -> None:
        """The coil off, the catheter out, the UR5 home, the room as it was (every step tried)."""
        if self.breathing is not None:
            self.breathing.stop()
        steps = [lambda: self.d.post("/api/v1/catheter/release")]
        if self.route_before is not None:
            before = {k: self.route_before[k] for k in ("anchor_body", "anchor_position_mm", "base_direction",
                                                        "bending_normal", "follows_insertion")}
            steps.append(lambda: self.d.call("PUT", "/api/v1/catheter/route", json=before))
        if self._registered:
            steps.append(lambda: self.d.delete(f"/api/v1/objects/{MOCKUP}"))
        if self._placed_body:
            steps.append(lambda: self.d.delete(f"/api/v1/sim/bodies/{MOCKUP}"))
        for step in steps:
            with contextlib.suppress(ApiRefused, OSError, httpx.TransportError):
                step()
        if self.log is not None:
            self.log.stop()

    # ---- the run -----------------------------------------------------------------------------------

    def run(self) -> None:
        visits = [(traj, trial) for traj in self.p.trajectories for trial in range(1, self.p.trials + 1)]
        per = len(self.p.visited())
        total = len(visits) * per
        for n, (traj, trial) in enumerate(visits):
            what = f"trajectory {traj}, trial {trial}"
            self.progress(n * per, total, what)
            self.one_trial(traj, trial, lambda k, n=n, what=what: self.progress(n * per + k, total, what))
        self.progress(total, total, "done")

    def one_trial(self, traj: int, trial: int, tick: Callable[[int], None]) -> None:
        assert self.log is not None
        self.log.label = ("home", traj, trial)
        self.d.post("/api/v1/catheter/release")
        first = self.p.visited()[0]
        self._start_feed(self._insertion_for(first))  # the CID feeds while the coil goes home
        ur10 = self.home["ur10"]
        self.d.move("ur10", ur10["position_mm"], ur10["rotvec_rad"], should_stop=self.should_stop)
        self._at_home = True
        ur5_rotvec = self.home["ur5"]["rotvec_rad"]
        self.d.move("ur5", list(self.p.hold_mm), ur5_rotvec, should_stop=self.should_stop)
        axis = np.array(self.p.breathing_axes[traj - 1], dtype=float)
        if np.linalg.norm(axis) > 0:
            self.breathing = Breathing(Daemon(self.url, self.token), np.array(self.p.hold_mm), ur5_rotvec,
                                       axis / np.linalg.norm(axis), self.p.breathing_mm, self.p.breathing_period_s,
                                       self.p.stream_hz).start()
        try:
            for k, branch in enumerate(self.p.visited()):
                self.should_stop()
                self.results.append(self.one_branch(traj, trial, branch))
                tick(k + 1)
        finally:
            if self.breathing is not None:
                self.breathing.stop()
                self.breathing = None
            self.d.post("/api/v1/catheter/release")

    def _insertion_for(self, branch: int) -> float:
        return self.geometry["entry_length_mm"] + self.p.takeoffs_mm[branch] + self.segment_mm

    def one_branch(self, traj: int, trial: int, branch: int) -> BranchResult:
        assert self.log is not None
        started = time.monotonic()
        angle = self.p.branches_deg[branch]
        result = BranchResult(traj, trial, branch + 1, angle, self.p.takeoffs_mm[branch])
        self.log.label = ("branch", traj, trial, branch + 1)
        length = self._insertion_for(branch)
        result.insertion_commanded_mm = round(length, 3)
        self._feed_to(length)
        status = self.d.get("/api/v1/catheter")
        settle = time.monotonic() + 2.0  # the daemon judges an insertion once the CID has stood still
        while status["insertion_error_pct"] is None and time.monotonic() < settle:
            time.sleep(0.05)
            status = self.d.get("/api/v1/catheter")
        result.insertion_mm = status["insertion_length_mm"]
        result.insertion_error_pct = status["insertion_error_pct"]
        ask, why = None, None
        for standoff in self.p.standoffs_mm:  # the current limit binds: closer
            try:
                preview = self.d.post("/api/v1/catheter/deflect/preview", {"angle_deg": angle, "standoff_mm": standoff})
                ask = {"angle_deg": angle, "standoff_mm": standoff}
                break
            except ApiRefused as refused:
                if refused.status != 422:
                    raise
                why = str(refused.detail)
        if ask is None:
            result.refused = why
            result.seconds = round(time.monotonic() - started, 2)
            return result
        if self._at_home:
            self._approach(preview["coil"])
        self._wait_mid_breath()  # the coil is placed for the mockup's mean position, not a breath's end
        plan = self.d.post("/api/v1/catheter/deflect", ask)
        result.standoff_mm, result.current_a, result.field_mt = plan["standoff_mm"], plan["current_a"], plan["field_mt"]
        result.coil_planned_mm = plan["coil"]["position_mm"]
        result.tip_planned_mm = plan["tip_mm"]
        self._wait_catheter("holding", 90.0)
        view = self.d.arm("ur10")["tcp"]
        result.coil_reached_mm = view["position_mm"]
        result.coil_error_mm = round(float(np.linalg.norm(np.array(view["position_mm"]) -
                                                          np.array(plan["coil"]["position_mm"]))), 3)
        axis = rotvec_to_matrix(view["rotvec_rad"])[:, 2]
        cosine = float(np.clip(axis @ np.array(plan["coil"]["axis"]), -1.0, 1.0))
        result.coil_angle_error_deg = round(math.degrees(math.acos(cosine)), 4)
        achieved, fields = [], []
        end = time.monotonic() + self.p.hold_s
        predicted = None
        while time.monotonic() < end:
            self.should_stop()
            status = self.d.get("/api/v1/catheter")
            if status["state"] != "holding":
                raise RuntimeError(f"the deflection to {angle:g}° ended while held: {status['state']} "
                                   f"({status['reason']})")
            predicted = status["predicted_angle_deg"]
            if self.simulated:
                truth = self.d.get("/api/v1/sim/catheter")
                if truth["angle_deg"] is not None:
                    achieved.append(truth["angle_deg"])
                    fields.append(truth["field_mt"])
            time.sleep(0.1)
        result.predicted_deg = predicted
        if achieved:
            result.achieved_deg = round(float(np.mean(achieved)), 3)
            result.achieved_span_deg = [round(min(achieved), 3), round(max(achieved), 3)]
            result.angle_error_deg = round(result.achieved_deg - angle, 3)
            result.in_branch = abs(result.angle_error_deg) <= self.p.reached_deg
            result.field_at_tip_mt = round(float(np.mean(fields)), 3)
        clearances = [r.arms["ur10"]["clearances_mm"].get(MOCKUP) for r in self.log.rows
                      if r.label == ("branch", traj, trial, branch + 1) and "ur10" in r.arms]
        known = [c for c in clearances if c is not None]
        result.min_clearance_mm = round(min(known), 2) if known else None
        result.seconds = round(time.monotonic() - started, 2)
        return result

    def _wait_mid_breath(self) -> None:
        """While the mockup breathes, return as it passes its mean position (tracked: the mean over
        the last breath of its position along the breathing axis), so that the plan — made from
        the tracked mockup of the moment — puts the coil before the mean, the tip swinging about
        the planned angle rather than to one side of it."""
        if self.breathing is None or self.log is None:
            return
        axis, period = self.breathing.axis, self.p.breathing_period_s
        deadline = time.monotonic() + 2.0 * period
        while time.monotonic() < deadline:
            rows = [r for r in self.log.rows[-int(60 * period):] if r.bodies.get(MOCKUP) is not None]
            if rows and rows[-1].t - rows[0].t >= period:
                along = np.array([r.bodies[MOCKUP] for r in rows if r.t >= rows[-1].t - period]) @ axis
                if abs(along[-1] - along.mean()) < 0.1 * self.p.breathing_mm:
                    return
            self.should_stop()
            time.sleep(0.01)

    def _approach(self, coil: dict) -> None:
        """From home, the coil first to a point in front of its pose, along its axis, already turned
        as it will be there (the potential field alone would take it round the UR5 and the mockup
        into a local minimum; the last stretch is then a straight move, no turn)."""
        at = np.array(coil["position_mm"]) - self.p.approach_mm * np.array(coil["axis"], dtype=float)
        self.d.move("ur10", at.tolist(), coil["rotvec_rad"], should_stop=self.should_stop)
        self._at_home = False

    # ---- the devices -------------------------------------------------------------------------------

    def _wait_catheter(self, state: str, timeout_s: float) -> None:
        """Until the deflection just asked for is in ``state`` (positioning and energising on the way)."""
        deadline = time.monotonic() + timeout_s
        while True:
            status = self.d.get("/api/v1/catheter")
            if status["state"] == state:
                return
            if status["state"] not in ("positioning", "energising"):  # fault, or idle: it was ended
                raise RuntimeError(f"the deflection ended before it held ({status['state']}): {status['reason']}")
            self.should_stop()
            if time.monotonic() > deadline:
                raise TimeoutError(f"the catheter not {state} within {timeout_s:g} s (it is {status['state']})")
            time.sleep(0.1)

    def _start_feed(self, length_mm: float) -> None:
        self.d.start_feed(length_mm, self.p.insert_speed_mm_s)

    def _feed_to(self, length_mm: float) -> None:
        self.d.feed_to(length_mm, self.p.insert_speed_mm_s, self.should_stop)

    # ---- the report's figures ----------------------------------------------------------------------

    def summary(self) -> dict:
        return summarise(self.results, [] if self.log is None else self.log.rows, self.p)


def _stats(values: list[float]) -> dict | None:
    v = np.array([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return None
    return {"max": round(float(np.abs(v).max()), 3), "mean": round(float(v.mean()), 3),
            "rms": round(float(np.sqrt(np.mean(v ** 2))), 3), "n": int(v.size)}


def _tracking_errors(frames: list) -> list[float]:
    """The UR10's tool as tracked against its TCP by the encoders at the tracker frame's arrival:
    the TCP interpolated between the arm's samples around it (both stamped on the host's
    monotonic clock)."""
    samples = sorted({(r.arms["ur10"]["sample_t"], tuple(r.arms["ur10"]["tcp_mm"])) for r in frames
                      if r.arms["ur10"]["sample_t"] is not None and r.arms["ur10"]["tcp_mm"] is not None})
    if len(samples) < 2:
        return []
    times = np.array([s[0] for s in samples])
    tcps = np.array([s[1] for s in samples])
    seen: set[float] = set()
    errors = []
    for row in frames:
        tracked = row.bodies.get("UR10")
        if tracked is None or row.world_t is None or row.world_t in seen:
            continue
        seen.add(row.world_t)
        k = int(np.searchsorted(times, row.world_t))
        if 0 < k < len(times) and times[k] - times[k - 1] < 0.1:
            w = (row.world_t - times[k - 1]) / (times[k] - times[k - 1])
            errors.append(float(np.linalg.norm(np.array(tracked) - ((1.0 - w) * tcps[k - 1] + w * tcps[k]))))
    return errors


def summarise(results: list[BranchResult], rows: list, protocol: MagneticProtocol) -> dict:
    """Per trajectory: the branches' figures and Table 2's rows from the telemetry."""
    out: dict = {"trajectories": {}}
    for traj in protocol.trajectories:
        mine = [r for r in results if r.trajectory == traj]
        frames = [r for r in rows if len(r.label) > 1 and r.label[0] in ("home", "branch") and r.label[1] == traj
                  and "ur10" in r.arms]
        tracking, planner, joints = _tracking_errors(frames), [], []
        previous = None
        for row in frames:
            arm = row.arms["ur10"]
            if arm["state"] == "moving" and arm["qd"] is not None and arm["qd_cmd"] is not None:
                joints.append(float(np.linalg.norm(np.array(arm["qd_cmd"]) - np.array(arm["qd"]))))
            if previous is not None and previous.label == row.label and arm["state"] == "moving" \
                    and previous.arms["ur10"]["state"] == "moving" and previous.arms["ur10"]["v_e_mm_s"] is not None:
                # where the command of the sample before would have taken the TCP, by the next sample
                dt = (arm["sample_t"] or 0.0) - (previous.arms["ur10"]["sample_t"] or 0.0)
                if 0.0 < dt < 0.1:
                    before = previous.arms["ur10"]
                    expected = np.array(before["tcp_mm"]) + np.array(before["v_e_mm_s"]) * dt
                    planner.append(float(np.linalg.norm(np.array(arm["tcp_mm"]) - expected)))
            if previous is None or arm["sample_t"] != previous.arms["ur10"]["sample_t"]:
                previous = row
        out["trajectories"][traj] = {
            "branches": len(mine), "refused": sum(r.refused is not None for r in mine),
            "in_branch": sum(bool(r.in_branch) for r in mine),
            "coil_error_mm": _stats([r.coil_error_mm for r in mine]),
            "angle_error_deg": _stats([r.angle_error_deg for r in mine]),
            "current_a": _stats([abs(r.current_a) for r in mine if r.current_a is not None]),
            "field_at_tip_mt": _stats([r.field_at_tip_mt for r in mine]),
            "insertion_error_pct": _stats([r.insertion_error_pct for r in mine]),
            "min_clearance_mm": min((r.min_clearance_mm for r in mine if r.min_clearance_mm is not None),
                                    default=None),
            "tracking_mm": _stats(tracking), "planner_mm": _stats(planner), "joint_velocity_rad_s": _stats(joints),
            "frames": len(frames)}
    return out


__all__ = ["MOCKUP", "PAPER_TABLE2", "BranchResult", "MagneticExperiment", "MagneticProtocol", "summarise"]
