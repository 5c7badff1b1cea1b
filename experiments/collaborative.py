"""Experiment 2 of the paper: collaborative control with a clinician (``armm-experiment 2``).

A needle on the UR10 marks targets over the gel phantom's vessel (the needle's base is the
tracked body of the UR10's tool, its tip derived from it); for each, the UR5 places the
ultrasound probe on the phantom's surface over the target, its image plane across the vessel,
once the UR10 has left the probe's way; the CID feeds the catheter until its tip shows in the
image near the target; the tip found in the image is compared with the target and, on the
simulated hardware, with where the simulation truly has it. During one target a hand enters the
workspace: both arms must go to emergency standby, and resume once it has left.

Everything goes through the daemon's public API (experiments/client.py). On the simulated
hardware the experiment also sets the room up through ``/api/v1/sim``: the phantom (a body
``PHANTOM``) placed under the probe, and the hand (a body ``HAND`` moving in, registered as the
hand). On real hardware the phantom is a tracked body of the same name and the hand a real one:
``--no-hand`` skips the intrusion, which a person then makes by hand.

The phantom's frame (as simulators/ultrasound.py and the lab's phantom share it): the block
spans ``size_mm`` centred in x and y, z from its bottom (0) to its top surface; the vessel runs
along x at (y, z) = ``tube_center_mm``. Targets are points of the vessel's axis at
``targets_x_mm``.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from planner.se3 import matrix_to_rotvec, rotvec_to_matrix, transform_from_rotvec

from .client import ApiRefused, Daemon

PHANTOM = "PHANTOM"
HAND = "HAND"
HAND_SPEED_MM_S = 600.0  # the simulated hand's approach
HAND_WAITS_S = 3.0  # the simulated hand holds still this long (it is registered meanwhile), then comes in
HAND_START_MM = 1000.0  # how far from the phantom it starts: beyond every separation distance, inside the room


@dataclass(frozen=True)
class Protocol:
    size_mm: tuple[float, float, float] = (120.0, 80.0, 60.0)
    tube_center_mm: tuple[float, float] = (0.0, 40.0)
    entry_mm: float = 20.0  # inserted length at which the tip reaches the vessel's mouth (the block's −x face)
    tip_length_mm: float = 5.0
    targets_x_mm: tuple[float, ...] = (-30.0, -15.0, 0.0, 15.0, 30.0)
    hover_mm: float = 20.0  # the needle's tip this far above the surface when it marks
    park_offset_mm: tuple[float, float, float] = (250.0, 0.0, 150.0)  # the probe's way out, from its start ({G})
    insert_speed_mm_s: float = 10.0
    search_step_mm: float = 1.0  # fed this much at a time once near the target, until the tip shows
    search_span_mm: float = 10.0  # the span around the expected length the feed looks for it in
    reached_mm: float = 2.0  # the tip found within this of the target: reached
    hand_target: int | None = 1  # the target during which the hand comes in (None: no hand)


@dataclass
class TargetResult:
    index: int
    target_mm: list[float]
    marked_mm: list[float]
    probe_commanded_mm: list[float]
    needle_tcp_mm: list[float] = field(default_factory=list)  # the UR10's TCP by its joints when it marked
    needle_tracked_mm: list[float] = field(default_factory=list)  # its tool's base, as tracked
    probe_reached_mm: list[float] = field(default_factory=list)
    probe_error_mm: float | None = None
    probe_angle_error_deg: float | None = None
    insertion_mm: float | None = None
    expected_insertion_mm: float | None = None
    found: bool = False
    tip_mm: list[float] | None = None
    tip_score: float | None = None
    truth_mm: list[float] | None = None
    detection_error_mm: float | None = None
    target_error_mm: float | None = None
    reached: bool = False
    image: str | None = None
    standby_episodes: list[dict] = field(default_factory=list)
    seconds: float = 0.0


def pose_matrix(position_mm: list[float], rotvec_rad: list[float]) -> np.ndarray:
    return transform_from_rotvec(np.asarray(position_mm, dtype=float), np.asarray(rotvec_rad, dtype=float))


def rotvec(R: np.ndarray) -> list[float]:
    return matrix_to_rotvec(R).tolist()


class CollaborativeExperiment:
    """Runs the experiment against ``daemon``; ``progress(done, total, what)`` as it goes;
    ``should_stop()`` raises to end it early (Ctrl-C, an estop seen)."""

    def __init__(self, daemon: Daemon, protocol: Protocol, out_dir, simulated: bool,
                 progress: Callable[[int, int, str], None], should_stop: Callable[[], None]) -> None:
        self.d = daemon
        self.p = protocol
        self.out = out_dir
        self.simulated = simulated
        self.progress = progress
        self.should_stop = should_stop
        self.results: list[TargetResult] = []
        self.episodes: list[dict] = []
        self.phantom_pose: np.ndarray | None = None
        self.home: dict[str, dict] = {}

    # ---- the room ----------------------------------------------------------------------------------

    def set_up(self) -> None:
        """The arms' starting poses; on the simulated hardware the phantom under the probe."""
        for arm in ("ur10", "ur5"):
            self.home[arm] = self.d.arm(arm)["tcp"]
        if self.simulated:
            tcp = self.home["ur5"]
            R_tcp = rotvec_to_matrix(tcp["rotvec_rad"])
            x_axis, z_axis = R_tcp[:, 1], -R_tcp[:, 2]  # the vessel along the probe's y, the block under the beam
            R = np.column_stack([x_axis, np.cross(z_axis, x_axis), z_axis])
            origin = np.array(tcp["position_mm"]) - self.p.size_mm[2] * z_axis
            bodies = {b["name"] for b in self.d.get("/api/v1/sim/bodies")}
            if PHANTOM not in bodies:
                self.d.post("/api/v1/sim/bodies", {"name": PHANTOM, "position_mm": origin.tolist(),
                                                   "rotvec_rad": rotvec(R)})
        deadline = time.monotonic() + 10.0
        while True:
            bodies = {b["name"]: b for b in self.d.get("/api/v1/world")["bodies"]}
            body = bodies.get(PHANTOM)
            if body is not None and body["valid"]:
                self.phantom_pose = pose_matrix(body["position_mm"], body["rotvec_rad"])
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f"the phantom (tracked body {PHANTOM}) is not tracked")
            time.sleep(0.1)

    def in_phantom(self, point_mm: np.ndarray) -> np.ndarray:
        assert self.phantom_pose is not None
        return (self.phantom_pose @ np.append(point_mm, 1.0))[:3]

    def target_point(self, x_mm: float) -> np.ndarray:
        y, z = self.p.tube_center_mm
        return self.in_phantom(np.array([x_mm, y, z]))

    def surface_point(self, x_mm: float) -> np.ndarray:
        return self.in_phantom(np.array([x_mm, self.p.tube_center_mm[0], self.p.size_mm[2]]))

    # ---- one target ------------------------------------------------------------------------------

    def run(self) -> None:
        total = len(self.p.targets_x_mm)
        for i, x in enumerate(self.p.targets_x_mm):
            self.progress(i, total, f"target {i + 1} of {total}")
            self.results.append(self.one_target(i, x))
        self.progress(total, total, "done")

    def one_target(self, i: int, x_mm: float) -> TargetResult:
        started = time.monotonic()
        assert self.phantom_pose is not None
        R_ph = self.phantom_pose[:3, :3]
        down = -R_ph[:, 2]
        target = self.target_point(x_mm)
        surface = self.surface_point(x_mm)
        # 1. the probe out of the needle's way
        ur5_home = self.home["ur5"]
        self.d.move("ur5", (np.array(ur5_home["position_mm"]) + np.array(self.p.park_offset_mm)).tolist(),
                    ur5_home["rotvec_rad"], should_stop=self.should_stop)
        # 2. the needle marks the target: its tip hovering over the surface, pointing down
        R_needle = np.column_stack([-R_ph[:, 1], -R_ph[:, 0], down])  # z down, x across the vessel
        needle_tip = surface - self.p.hover_mm * down
        needle_view = self.d.move("ur10", needle_tip.tolist(), rotvec(R_needle), should_stop=self.should_stop)
        base = self._tracked_still("UR10")  # the needle's base, as the tracker sees it: the tip derived from it
        marked_tip = base[:3, 3] + self.p.hover_mm * base[:3, 2]  # along the needle to the surface
        marked = marked_tip + (self.p.size_mm[2] - self.p.tube_center_mm[1]) * down  # the vessel under it
        # 3. the needle away, out of the probe's safety sphere
        ur10_home = self.home["ur10"]
        self.d.move("ur10", ur10_home["position_mm"], ur10_home["rotvec_rad"], should_stop=self.should_stop)
        # 4. the probe on the surface over the marked target, its image plane across the vessel
        probe_at = marked_tip.copy()
        R_probe = np.column_stack([R_ph[:, 1], R_ph[:, 0], down])  # x across the vessel, y along it: the plane across
        result = TargetResult(i, target.round(3).tolist(), marked.round(3).tolist(), probe_at.round(3).tolist(),
                              needle_tcp_mm=needle_view["tcp"]["position_mm"],
                              needle_tracked_mm=base[:3, 3].round(3).tolist())
        if self.p.hand_target == i:
            self._with_hand(lambda: self.d.move("ur5", probe_at.tolist(), rotvec(R_probe), timeout_s=60.0,
                                                should_stop=self.should_stop), result)
        else:
            self.d.move("ur5", probe_at.tolist(), rotvec(R_probe), should_stop=self.should_stop)
        reached = self.d.arm("ur5")["tcp"]
        result.probe_reached_mm = reached["position_mm"]
        result.probe_error_mm = round(float(np.linalg.norm(np.array(reached["position_mm"]) - probe_at)), 3)
        R_reached = rotvec_to_matrix(reached["rotvec_rad"])
        result.probe_angle_error_deg = round(math.degrees(float(np.linalg.norm(rotvec(R_reached @ R_probe.T)))), 3)
        # 5. the catheter fed to the target, until its tip shows in the image: its front at the plane
        along = x_mm + 0.5 * self.p.size_mm[0]
        result.expected_insertion_mm = round(self.p.entry_mm + along, 3)
        self._feed_until_seen(result, marked)
        result.seconds = round(time.monotonic() - started, 2)
        return result

    def _tracked(self, name: str) -> np.ndarray:
        body = {b["name"]: b for b in self.d.get("/api/v1/world")["bodies"]}.get(name)
        if body is None or not body["valid"]:
            raise RuntimeError(f"tracked body {name} is not seen")
        return pose_matrix(body["position_mm"], body["rotvec_rad"])

    def _tracked_still(self, name: str, within_mm: float = 0.3, timeout_s: float = 3.0) -> np.ndarray:
        """The body's pose once two readings 0.2 s apart agree (the tracker has caught up with an
        arm that just stopped: its frames come a few tens of ms behind the joints)."""
        deadline = time.monotonic() + timeout_s
        previous = self._tracked(name)
        while True:
            time.sleep(0.2)
            now = self._tracked(name)
            if np.linalg.norm(now[:3, 3] - previous[:3, 3]) <= within_mm or time.monotonic() > deadline:
                return now
            previous = now

    def _insertion(self) -> float:
        return float(self.d.get("/api/v1/catheter")["insertion_length_mm"])

    def _feed_to(self, length_mm: float) -> None:
        self.d.feed_to(length_mm, self.p.insert_speed_mm_s, self.should_stop)

    def _feed_until_seen(self, result: TargetResult, marked: np.ndarray) -> None:
        assert result.expected_insertion_mm is not None
        length = result.expected_insertion_mm - self.p.search_span_mm / 2
        end = result.expected_insertion_mm + self.p.search_span_mm / 2
        self._feed_to(length)
        while True:
            time.sleep(0.3)  # a few frames of the tip at rest
            tip = self.d.get("/api/v1/ultrasound/tip")
            if tip["found"]:
                break
            if length >= end:
                break
            length = min(end, length + self.p.search_step_mm)
            self._feed_to(length)
        result.insertion_mm = round(self._insertion(), 3)
        result.found = bool(tip["found"])
        result.tip_score = tip["score"]
        if tip["found"]:
            result.tip_mm = tip["position_mm"]
            result.target_error_mm = round(float(np.linalg.norm(np.array(tip["position_mm"]) - marked)), 3)
            result.reached = result.target_error_mm <= self.p.reached_mm
        if self.simulated:
            truth = self.d.get("/api/v1/sim/ultrasound")
            if truth["tip_mm"] is not None:
                crossing = _plane_crossing(truth)
                result.truth_mm = crossing.round(3).tolist()
                if tip["found"]:
                    result.detection_error_mm = round(float(np.linalg.norm(np.array(tip["position_mm"]) - crossing)), 3)
        name = f"target-{result.index + 1}.png"
        (self.out / name).write_bytes(self.d.get("/api/v1/ultrasound/image", params={"annotate": "true"}))
        result.image = name

    # ---- the hand ----------------------------------------------------------------------------------

    def _with_hand(self, move: Callable[[], object], result: TargetResult) -> None:
        """The hand comes in while ``move`` runs: both arms to emergency standby, then (the hand
        gone) back to their targets; the episode timed from the daemon's own events."""
        _, seq = self.d.events_since(0)
        if self.simulated:
            assert self.phantom_pose is not None
            over = self.in_phantom(np.array([0.0, 0.0, self.p.size_mm[2] + 250.0]))
            start = over + np.array([0.0, -HAND_START_MM, 0.0])  # beyond the separation distance: it comes in
            placed = time.time()
            self.d.post("/api/v1/sim/bodies", {"name": HAND, "position_mm": start.tolist(), "motion": {
                "kind": "path", "waypoints_mm": [over.tolist()], "speed_mm_s": HAND_SPEED_MM_S,
                "start_after_s": HAND_WAITS_S}})  # still while it is registered as the hand, then in
            self.d.wait_tracked(HAND)
            self.d.post("/api/v1/objects", {"label": HAND, "body": HAND, "kind": "dynamic", "dims_mm": [100, 100, 100]})
        came = placed + HAND_WAITS_S if self.simulated else time.time()  # when it starts to come in
        entered: dict[str, dict] = {}
        deadline = time.monotonic() + 15.0
        while len(entered) < 2 and time.monotonic() < deadline:
            self.should_stop()
            events, seq = self.d.events_since(seq)
            for e in events:
                data = e.get("data") or {}
                if e["kind"] == "transition" and data.get("state") == "emergency_standby":
                    entered.setdefault(data.get("arm"), e)
            time.sleep(0.05)
        if self.simulated:
            self.d.delete(f"/api/v1/objects/{HAND}")
            self.d.delete(f"/api/v1/sim/bodies/{HAND}")
        left = time.time()
        resumed: dict[str, dict] = {}  # the arm's state once it left emergency standby, and when
        deadline = time.monotonic() + 15.0
        while len(resumed) < len(entered) and time.monotonic() < deadline:
            self.should_stop()
            for arm in entered:
                if arm not in resumed:
                    state = self.d.arm(arm)["state"]
                    if state != "emergency_standby":
                        resumed[arm] = {"wall_time_s": time.time(), "data": {"state": state}}
            time.sleep(0.05)
        for arm in ("ur10", "ur5"):
            e, r = entered.get(arm), resumed.get(arm)
            episode: dict = {"arm": arm, "entered": e is not None, "resumed": r is not None,
                             "reason": None if e is None else (e.get("data") or {}).get("reason", e["message"]),
                             "after_hand_came_s": None if e is None else round(e["wall_time_s"] - came, 3),
                             "resumed_after_hand_left_s": None if r is None else round(r["wall_time_s"] - left, 3),
                             "resumed_to": None if r is None else (r.get("data") or {}).get("state"),
                             "reaction_s": None, "hand_distance_mm": None, "separation_mm": None}
            match = None if e is None else re.search(r"hand (-?\d+) mm from the arm, inside (\d+) mm",
                                                      episode["reason"] or "")
            if match:
                distance, separation = float(match.group(1)), float(match.group(2))
                episode["hand_distance_mm"], episode["separation_mm"] = distance, separation
                # the hand came at HAND_SPEED: how long since it crossed the separation (unless it was
                # inside it before it moved: then there is no crossing to time)
                if self.simulated and episode["after_hand_came_s"] >= 0:
                    episode["reaction_s"] = round((separation - distance) / HAND_SPEED_MM_S, 4)
            result.standby_episodes.append(episode)
            self.episodes.append({"target": result.index + 1, **episode})
        move()

    # ---- the report's figures ----------------------------------------------------------------------

    def summary(self) -> dict:
        def stats(values: list[float]) -> dict | None:
            v = np.array([x for x in values if x is not None], dtype=float)
            if v.size == 0:
                return None
            return {"mean": round(float(v.mean()), 3), "rms": round(float(np.sqrt(np.mean(v ** 2))), 3),
                    "max": round(float(v.max()), 3), "n": int(v.size)}

        r = self.results
        return {"targets": len(r), "found": sum(x.found for x in r), "reached": sum(x.reached for x in r),
                "probe_error_mm": stats([x.probe_error_mm for x in r]),
                "probe_angle_error_deg": stats([x.probe_angle_error_deg for x in r]),
                "detection_error_mm": stats([x.detection_error_mm for x in r]),
                "target_error_mm": stats([x.target_error_mm for x in r]),
                "standby_episodes": len([e for e in self.episodes if e["entered"]]),
                "resumed": len([e for e in self.episodes if e["resumed"]])}


def _plane_crossing(truth: dict) -> np.ndarray:
    """Where the simulation's tip axis meets the image plane (the probe's x–z plane)."""
    probe = np.array(truth["probe_pose_mm"])
    tip, d = np.array(truth["tip_mm"]), np.array(truth["tip_direction"])
    normal, origin = probe[:3, 1], probe[:3, 3]
    return tip + float(normal @ (origin - tip)) / float(normal @ d) * d


__all__ = ["ApiRefused", "CollaborativeExperiment", "Protocol", "TargetResult"]
