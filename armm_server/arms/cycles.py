"""Every control cycle of an arm, from its loop to the daemon's recorder, through a ring in shared memory.

A recording keeps each robot state and the command answered to it (500 a second per arm), with
the planner's terms of that step. The loop runs in a process of its own; sending each cycle over
its pipe would wake the daemon's event loop 1000 times a second. Instead the loop appends a fixed
row to a ring of shared memory (:class:`CycleRing`, one writer: the loop; one reader: the
daemon's recorder, which drains it a few times a second) — and only while a recording asks for
it (the ring's ``enabled`` word), so an arm nobody records pays a read of one word a cycle.

The writer stores the row, then the count (x86-64 keeps stores in order: see shm.py); the reader
copies the rows between its count and the writer's, then reads the count again and drops any row
the writer may have overwritten meanwhile. A reader that falls a whole ring behind loses the
oldest rows: they are counted (``lost``), never read torn.
"""

from __future__ import annotations

from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import TYPE_CHECKING

import numpy as np

from ..arm import TRACKING_STATES, ArmState

if TYPE_CHECKING:
    from drivers.base import ArmSample

    from ..arm import Arm

STATES = tuple(ArmState)

# int64 columns, then float64 columns, of one cycle. The first rows are what the cycle did; the
# last (from "planned" and "qd_prev_rad_s" on) what its planner call was given beyond the robot's
# state, so that armm-replay (services/rerun.py) can give a planner the same inputs offline.
INT_FIELDS = ("arrival_ns", "cycle", "state", "tracking", "qp_ok", "rows", "active_rows", "world_stamp_ns",
              "planned", "honours_rows", "other_stamp_ns", "other_honours_rows")
FLOAT_FIELDS = (("device_time_s", 1), ("q_rad", 6), ("qd_rad_s", 6), ("qd_cmd_rad_s", 6), ("v_a_m_s", 3),
                ("v_r_m_s", 3), ("v_e_m_s", 3), ("omega_rad_s", 3), ("position_error_m", 1),
                ("angle_error_rad", 1), ("min_distance_m", 1), ("qp_time_s", 1), ("step_s", 1), ("period_s", 1),
                ("hand_distance_m", 1),
                ("qd_prev_rad_s", 6), ("qd_plan_rad_s", 6), ("step_dt_s", 1), ("hold_s", 1), ("slowing_s", 1),
                ("latency_s", 1), ("target_position_m", 3), ("target_rotation", 9), ("target_max_speed_m_s", 1))
N_INT = len(INT_FIELDS)
N_FLOAT = sum(n for _, n in FLOAT_FIELDS)
_HEADER = 16  # uint64 written count, uint64 enabled


def _float_slices() -> dict[str, slice]:
    out, at = {}, 0
    for name, n in FLOAT_FIELDS:
        out[name] = slice(at, at + n)
        at += n
    return out


FLOAT_SLICES = _float_slices()
_AT = {name: (sl.start if sl.stop - sl.start == 1 else sl) for name, sl in FLOAT_SLICES.items()}


@dataclass
class Cycles:
    """Rows drained from a ring: ``ints`` (n × N_INT) and ``floats`` (n × N_FLOAT)."""

    ints: np.ndarray
    floats: np.ndarray
    lost: int = 0

    def __len__(self) -> int:
        return len(self.ints)

    def column(self, name: str) -> np.ndarray:
        if name in INT_FIELDS:
            return self.ints[:, INT_FIELDS.index(name)]
        return self.floats[:, FLOAT_SLICES[name]]


class CycleRing:
    """``capacity`` cycles in shared memory. The creator (the daemon) owns and unlinks it."""

    def __init__(self, name: str | None = None, capacity: int = 8192, create: bool = True) -> None:
        self.capacity = capacity
        size = _HEADER + capacity * 8 * (N_INT + N_FLOAT)
        self.created = create
        self.shm = shared_memory.SharedMemory(name=name, create=create, size=size)
        buf = self.shm.buf
        self._header = np.ndarray((2,), dtype=np.uint64, buffer=buf, offset=0)
        self._ints = np.ndarray((capacity, N_INT), dtype=np.int64, buffer=buf, offset=_HEADER)
        self._floats = np.ndarray((capacity, N_FLOAT), dtype=np.float64, buffer=buf,
                                  offset=_HEADER + capacity * 8 * N_INT)
        if create:
            self._header[:] = 0
        self._read = int(self._header[0])  # the reader's count
        self.lost = 0

    @property
    def name(self) -> str:
        return self.shm.name

    # ---- the writer (the arm's loop) ------------------------------------------------------------

    @property
    def enabled(self) -> bool:
        return bool(self._header[1])

    def set_enabled(self, on: bool) -> None:
        """The reader says whether it records (the writer skips its rows otherwise)."""
        if on and not self.enabled:
            self._read = int(self._header[0])  # from now on, not the rows of an earlier recording
        self._header[1] = 1 if on else 0

    def append(self, ints: tuple[int, ...], floats: np.ndarray) -> None:
        count = int(self._header[0])
        i = count % self.capacity
        self._ints[i] = ints
        self._floats[i] = floats
        self._header[0] = count + 1  # after the row: a reader never takes a half-written one

    def append_cycle(self, arm: Arm, sample: ArmSample) -> None:
        """One cycle of ``arm`` (after its command went out), if a recording asks for it."""
        if not self._header[1]:
            return
        f = np.full(N_FLOAT, np.nan)
        f[_AT["device_time_s"]] = sample.device_time_s
        f[_AT["q_rad"]] = sample.q
        f[_AT["qd_rad_s"]] = sample.qd
        f[_AT["qd_cmd_rad_s"]] = arm.qd_command
        step = arm.last_result
        planned = arm.planned
        qp_ok, rows, active = 1, 0, 0
        if step is not None and planned:  # the result of this cycle's call
            f[_AT["v_a_m_s"]], f[_AT["v_r_m_s"]], f[_AT["v_e_m_s"]] = step.v_a, step.v_r, step.v_e
            f[_AT["omega_rad_s"]], f[_AT["qd_plan_rad_s"]] = step.omega, step.qd
            f[_AT["position_error_m"]], f[_AT["angle_error_rad"]] = step.position_error, step.angle_error
            f[_AT["min_distance_m"]], f[_AT["qp_time_s"]] = step.min_distance, step.qp_time_s
            qp_ok, rows, active = int(step.qp_ok), step.rows, step.active_rows
            f[_AT["qd_prev_rad_s"]] = arm.qd_prev
            f[_AT["step_dt_s"]], f[_AT["latency_s"]] = arm.step_dt, arm.plan_latency_s
            cycle = arm.cycle
            f[_AT["hold_s"]], f[_AT["slowing_s"]] = cycle.hold, cycle.slowing
            target = arm.target
            if target is not None:
                f[_AT["target_position_m"]], f[_AT["target_rotation"]] = target.p_g, target.R_g.ravel()
                if target.max_speed is not None:
                    f[_AT["target_max_speed_m_s"]] = target.max_speed
        stats = arm.stats
        f[_AT["step_s"]], f[_AT["period_s"]] = stats.last_step_ns * 1e-9, stats.last_period_ns * 1e-9
        f[_AT["hand_distance_m"]] = arm.hand_distance
        other_stamp, other_rows = arm.other_seen
        self.append((sample.arrival_ns, stats.cycles, STATES.index(arm.state), int(arm.state in TRACKING_STATES),
                     qp_ok, rows, active, arm.world_stamp_ns, planned, int(arm.honours_rows), other_stamp,
                     int(other_rows)), f)

    # ---- the reader (the daemon's recorder) -----------------------------------------------------

    def drain(self) -> Cycles:
        """The rows written since the last drain (at most a ring's worth; older ones are lost)."""
        written = int(self._header[0])
        start = max(self._read, written - self.capacity)
        lost = start - self._read
        idx = np.arange(start, written) % self.capacity
        ints, floats = self._ints[idx].copy(), self._floats[idx].copy()
        after = int(self._header[0])  # rows the writer overwrote while they were copied
        torn = max(0, after - self.capacity - start)
        if torn:
            ints, floats = ints[torn:], floats[torn:]
            lost += torn
        self._read = written
        self.lost += lost
        return Cycles(ints, floats, lost)

    def close(self) -> None:
        del self._header, self._ints, self._floats
        self.shm.close()
        if self.created:
            self.shm.unlink()



def state_name(code: int) -> str:
    return str(STATES[code])
