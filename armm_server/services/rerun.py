"""The planner re-run offline over a recording: where its commands differ from the recorded ones.

``armm-replay FILE`` is the regression check for a change to the planner. A recording with the
``arms`` topics keeps, for every control cycle of each arm, the input of its step (arms/cycles.py:
the robot's state, the phase, the target, the previous command, the cycle's times, the latency
the damper rows judge moving obstacles by, the turn memory, the other arm's parts it saw and
whether that arm kept its rows) and what the step answered; ``/planner/world`` keeps the objects
as the arms' steps saw them, at each change. This module builds each arm's step from a
configuration (the recorded one, or the one under test: ``planner.backend`` chooses the compiled
step or the Python reference), calls it on those inputs cycle by cycle, in each arm's order, and
compares its joint velocities with the recorded ones.

The inputs are rebuilt, not approximated: the objects from their records as an arm process's
reader turns them into rows; the other arm's parts placed from its own recorded states, in its
order, by the recorded configuration's step (so their velocities are the same finite
differences), and taken at the robot state the recorded cycle saw. A cycle is compared only once
everything it saw has been read (each arm's cycles reach the file in batches, later than the world
around them). With the recorded configuration and the same code, the commands agree to rounding;
what can differ at the start of a recording is what the recording did not see begin (the parts'
velocities of the first cycle), which the report counts as ``warm-up``.
"""

from __future__ import annotations

import json
import time
from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from planner.cycle import KEY, NO_PARTS, PLACE, RETREAT, TRACK, CycleInput, CycleOutput

from ..arm import Surroundings, arm_cycle, build_collision_model
from ..arms.cycles import unpack_turns
from ..arms.others import OtherArmParts
from ..arms.shm import ObstacleRecord, rows_from_records
from ..config import ArmmConfig

WORLD_TOPIC = "/planner/world"
WARM_UP_CYCLES = 50  # the first cycles of an arm, whose differences are reported apart (module docstring)
_KEPT_SNAPSHOTS = 4096  # per arm: its parts at its last 8 s of cycles (500 Hz), for the other arm's re-run
_KEPT_WORLDS = 1024


class RecordingUnreadable(Exception):
    """A file that is not a recording the re-run can use (no configuration, no cycles)."""


def cycles_topic(arm: str) -> str:
    return f"/arms/{arm}/cycles"


def recorded_config(files: Iterable[Path]) -> ArmmConfig:
    """The configuration the recording was made with (its ``config.json`` attachment)."""
    for path in files:
        with open(path, "rb") as stream:
            for attachment in make_reader(stream).iter_attachments():
                if attachment.name == "config.json":
                    return ArmmConfig.model_validate_json(attachment.data)
    raise RecordingUnreadable("no config.json attachment: not a recording of this daemon")


def with_overrides(config: ArmmConfig, overrides: Mapping[str, Any]) -> ArmmConfig:
    """``config`` with dotted keys set (``planner.attraction_speed_mm_s`` → 125), validated again."""
    data = json.loads(config.model_dump_json())
    for key, value in overrides.items():
        node = data
        *path, last = key.split(".")
        for part in path:
            if not isinstance(node, dict) or part not in node:
                raise KeyError(key)
            node = node[part]
        if not isinstance(node, dict) or last not in node:
            raise KeyError(key)
        node[last] = value
    return ArmmConfig.model_validate(data)


def _messages(files: list[Path], topics: list[str]) -> Iterator[tuple[str, int, dict]]:
    for path in files:
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
                yield channel.topic, message.log_time, json.loads(message.data)


def world_rows(payload: dict, arm: str | None = None) -> tuple[int, np.ndarray, tuple[str, ...]]:
    """A ``/planner/world`` message as the step's obstacle rows and their names (the arm process's
    construction); for ``arm``, without what it carries."""
    records = [ObstacleRecord(o["name"], o["is_sphere"], o["is_hand"], o["lost"], np.array(o["center_m"]),
                              np.array(o["rotation"]).reshape(3, 3), np.array(o["half_extents_m"]),
                              np.array(o["velocity_m_s"]), o.get("carried_by")) for o in payload["objects"]]
    rows, names = rows_from_records(records, arm)
    return payload["stamp_ns"], rows, names


def _vector(values: Any) -> np.ndarray | None:
    if values is None or any(v is None for v in values):
        return None
    return np.array(values, dtype=float)


@dataclass
class Stretch:
    """Consecutive compared cycles of one arm whose commands differ."""

    first_cycle: int
    from_s: float
    to_s: float
    cycles: int = 0
    max_difference_rad_s: float = 0.0
    states: set[str] = field(default_factory=set)
    first: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"first_cycle": self.first_cycle, "from_s": round(self.from_s, 4), "to_s": round(self.to_s, 4),
                "cycles": self.cycles, "max_difference_rad_s": self.max_difference_rad_s,
                "states": sorted(self.states), "first": self.first}


@dataclass
class ArmReport:
    cycles: int = 0
    planned: int = 0
    compared: int = 0
    differing: int = 0
    warm_up_differing: int = 0
    qp_mismatches: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    max_difference_rad_s: float = 0.0
    max_at_cycle: int | None = None
    stretches: list[Stretch] = field(default_factory=list)
    stretches_left_out: int = 0

    def skip(self, why: str) -> None:
        self.skipped[why] = self.skipped.get(why, 0) + 1

    def as_dict(self) -> dict:
        return {"cycles": self.cycles, "planned": self.planned, "compared": self.compared,
                "differing": self.differing, "warm_up_differing": self.warm_up_differing,
                "qp_mismatches": self.qp_mismatches, "skipped": dict(self.skipped),
                "max_difference_rad_s": self.max_difference_rad_s, "max_at_cycle": self.max_at_cycle,
                "stretches": [s.as_dict() for s in self.stretches], "stretches_left_out": self.stretches_left_out}


class _ArmRerun:
    """One arm: its step under test, and its parts as the other arm saw them."""

    def __init__(self, name: str, config: ArmmConfig, recorded: ArmmConfig) -> None:
        self.name = name
        self.stepper = arm_cycle(config.arms[name], config.planner)
        # what the other arm avoided: this arm as it was (the recorded configuration), placed from
        # every recorded state in order by the step the loop ran
        self._placing = arm_cycle(recorded.arms[name], recorded.planner)
        self._placed: tuple[np.ndarray, int] | None = None  # the last placement and its stamp
        self.snapshots: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # arrival → (placements, velocities)
        self._snapshot_order: deque[int] = deque()
        self.placed_up_to = 0  # arrival_ns of the last state placed
        self.parts_seen = OtherArmParts(name, build_collision_model(recorded.arms[name]))
        self.pending: deque[tuple[int, dict]] = deque()
        self.last_arrival = 0
        self.report = ArmReport()
        self._stretch: Stretch | None = None
        self._last_differing_cycle: int | None = None

    def place(self, cycle: dict) -> None:
        """This arm's parts at a recorded state, with their velocities as its loop computed them."""
        arrival = cycle["arrival_ns"]
        if arrival <= self.placed_up_to:
            return
        zeros = np.zeros(6)
        before, before_ns = self._placed if self._placed is not None else (NO_PARTS, 0)
        out = self._placing.step(CycleInput(PLACE, np.array(cycle["q_rad"]), zeros, arrival, 0.002, 0.1, 0.002,
                                            zeros, 0.0, parts_before=before, parts_before_ns=before_ns))
        self._placed = (out.parts, arrival)
        self.snapshots[arrival] = (out.parts, out.part_velocities)
        self._snapshot_order.append(arrival)
        if len(self._snapshot_order) > _KEPT_SNAPSHOTS:
            self.snapshots.pop(self._snapshot_order.popleft(), None)
        self.placed_up_to = arrival

    def parts_at(self, stamp_ns: int, honours_rows: bool) -> np.ndarray | None:
        """This arm's parts as the other arm's step took them: placed from the state of ``stamp_ns``."""
        snapshot = self.snapshots.get(stamp_ns)
        if snapshot is None:
            return None
        around = Surroundings()
        self.parts_seen.seen_by(around, snapshot[0], snapshot[1], honours_rows, stamp_ns)
        return around.others

    # ---- comparing ---------------------------------------------------------------------------------

    def compare(self, cycle: dict, t_s: float, result: CycleOutput, tolerance: float, max_stretches: int) -> None:
        r = self.report
        r.compared += 1
        recorded_qd = _vector(cycle["qd_plan_rad_s"])
        recorded_ok = bool(cycle["qp_ok"])
        if recorded_ok != result.qp_ok:
            r.qp_mismatches += 1
        if recorded_qd is None or not np.all(np.isfinite(result.qd)):
            difference = 0.0 if recorded_qd is None and not np.all(np.isfinite(result.qd)) else float("inf")
        else:
            difference = float(np.max(np.abs(result.qd - recorded_qd)))
        if difference > r.max_difference_rad_s:
            r.max_difference_rad_s, r.max_at_cycle = difference, cycle["cycle"]
        if difference <= tolerance and recorded_ok == result.qp_ok:
            return
        if r.compared <= WARM_UP_CYCLES:
            r.warm_up_differing += 1
            return
        r.differing += 1
        number = cycle["cycle"]
        stretch = self._stretch
        if stretch is None or self._last_differing_cycle is None or number > self._last_differing_cycle + 1:
            stretch = self._stretch = Stretch(number, t_s, t_s, first={
                "cycle": number, "t_s": round(t_s, 4), "state": cycle["state"],
                "recorded_qd_rad_s": None if recorded_qd is None else recorded_qd.tolist(),
                "replayed_qd_rad_s": result.qd.tolist(), "recorded_qp_ok": recorded_ok,
                "replayed_qp_ok": bool(result.qp_ok), "recorded_position_error_m": cycle["position_error_m"],
                "replayed_position_error_m": result.position_error})
            if len(r.stretches) < max_stretches:
                r.stretches.append(stretch)
            else:
                r.stretches_left_out += 1
        stretch.to_s = t_s
        stretch.cycles += 1
        stretch.max_difference_rad_s = max(stretch.max_difference_rad_s, difference)
        stretch.states.add(cycle["state"])
        self._last_differing_cycle = number


@dataclass
class Rerun:
    """The re-run of a recording's files (of one recording, in order) by ``config``'s planner."""

    files: list[Path]
    config: ArmmConfig
    recorded: ArmmConfig
    tolerance_rad_s: float = 1e-6
    arms: list[str] | None = None
    max_stretches: int = 20

    def run(self) -> dict:
        started = time.perf_counter()
        names = [a for a in self.recorded.arms if self.arms is None or a in self.arms]
        unknown = sorted(set(self.arms or []) - set(self.recorded.arms))
        if unknown:
            raise RecordingUnreadable(f"the recording has no arm {', '.join(unknown)} "
                                      f"(it has {', '.join(self.recorded.arms)})")
        arms = {name: _ArmRerun(name, self.config, self.recorded) for name in self.recorded.arms}
        topic_arm = {cycles_topic(name): name for name in arms}
        # (log ns, stamp, each arm's rows and names)
        worlds: deque[tuple[int, int, dict[str, tuple[np.ndarray, tuple[str, ...]]]]] = deque(maxlen=_KEPT_WORLDS)
        latest_world = [0]
        first_ns: int | None = None
        last_ns = 0
        cycles_seen = 0

        def ready(arm: _ArmRerun, cycle: dict) -> bool:
            stamp = cycle["world_stamp_ns"]
            if stamp and stamp > latest_world[0]:
                return False
            other = cycle["other_stamp_ns"]
            return not other or all(a.placed_up_to >= other for n, a in arms.items() if n != arm.name)

        def replan(arm: _ArmRerun, log_ns: int, cycle: dict) -> None:
            report = arm.report
            arrival = cycle["arrival_ns"]
            if arrival <= arm.last_arrival:
                report.skip("out of order")
                return
            arm.last_arrival = arrival
            phase = cycle["phase"]
            if phase not in (TRACK, RETREAT):
                return
            report.planned += 1
            read_by = log_ns + int((cycle["step_s"] or 0.0) * 1e9)
            rows = np.zeros((0, 25))
            if cycle["world_stamp_ns"]:
                seen = _world_at(worlds, cycle["world_stamp_ns"], read_by, arm.name)
                if seen is None:
                    report.skip("world not recorded")
                    return
                rows = seen[0]
            others = np.zeros((0, 25))
            other_stamp = cycle["other_stamp_ns"]
            if other_stamp:
                found = None
                for name, other in arms.items():
                    if name != arm.name:
                        found = other.parts_at(other_stamp, bool(cycle["other_honours_rows"]))
                        if found is not None:
                            break
                if found is None:
                    report.skip("other arm's state not recorded")
                    return
                others = found
                others[:, KEY] = len(rows)
            turns = unpack_turns([cycle["turns_0"], cycle["turns_1"], cycle["turns_2"]], cycle["turn_keys"])
            keys = len(rows) + (1 if len(others) else 0)
            if len(turns) != keys:  # (a recording keeps 96 keys' sides)
                turns = np.concatenate([turns, np.zeros(keys, dtype=np.int8)])[:keys]
            speed = cycle["target_max_speed_m_s"]
            inp = CycleInput(phase, np.array(cycle["q_rad"]), np.array(cycle["qd_rad_s"]), arrival,
                             cycle["step_dt_s"], cycle["hold_s"], cycle["slowing_s"], np.array(cycle["qd_prev_rad_s"]),
                             cycle["latency_s"], obstacles=rows, others=others, turns=turns)
            if phase == TRACK:
                inp.p_g = np.array(cycle["target_position_m"])
                inp.R_g = np.array(cycle["target_rotation"]).reshape(3, 3)
                inp.max_speed = float("nan") if speed is None else speed
            result = arm.stepper.step(inp)
            assert first_ns is not None
            arm.compare(cycle, (log_ns - first_ns) / 1e9, result, self.tolerance_rad_s, self.max_stretches)

        def drain(final: bool = False) -> None:
            for arm in arms.values():
                while arm.pending and (final or ready(arm, arm.pending[0][1])):
                    log_ns, cycle = arm.pending.popleft()
                    replan(arm, log_ns, cycle)

        topics = [WORLD_TOPIC, *topic_arm]
        for topic, log_ns, payload in _messages(self.files, topics):
            first_ns = log_ns if first_ns is None else min(first_ns, log_ns)
            last_ns = max(last_ns, log_ns)
            if topic == WORLD_TOPIC:
                stamp = payload["stamp_ns"]
                worlds.append((log_ns, stamp, {n: world_rows(payload, n)[1:] for n in arms}))
                latest_world[0] = max(latest_world[0], stamp)
            else:
                arm = arms[topic_arm[topic]]
                arm.report.cycles += 1
                cycles_seen += 1
                arm.place(payload)
                arm.pending.append((log_ns, payload))
            drain()
        drain(final=True)
        if not cycles_seen:
            raise RecordingUnreadable("no arm cycles in the recording (record the 'arms' topics)")
        seconds = time.perf_counter() - started
        recording_s = 0.0 if first_ns is None else (last_ns - first_ns) / 1e9
        reports = {name: arms[name].report for name in names}
        return {"files": [str(p) for p in self.files], "tolerance_rad_s": self.tolerance_rad_s,
                "recording_s": round(recording_s, 3), "seconds": round(seconds, 3),
                "speed_x_real_time": round(recording_s / seconds, 2) if seconds > 0 else None,
                "differing": sum(r.differing + r.qp_mismatches for r in reports.values()),
                "arms": {name: r.as_dict() for name, r in reports.items()}}


def _world_at(worlds: deque[tuple[int, int, dict[str, tuple[np.ndarray, tuple[str, ...]]]]], stamp: int,
              read_by_ns: int, arm: str) -> tuple[np.ndarray, tuple[str, ...]] | None:
    """The objects written with ``stamp`` that the step read: the last such write logged before
    the step ended (a change of the objects rewrites a frame's world), else the first."""
    found = None
    for log_ns, s, per_arm in reversed(worlds):
        if s == stamp:
            if log_ns <= read_by_ns:
                return per_arm[arm]
            found = per_arm[arm]
        elif s < stamp and found is not None:
            break
    return found
