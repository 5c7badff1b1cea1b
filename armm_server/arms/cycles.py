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

# int64 columns, then float64 columns, of one cycle
INT_FIELDS = ("arrival_ns", "cycle", "state", "tracking", "qp_ok", "rows", "active_rows", "world_stamp_ns")
FLOAT_FIELDS = (("device_time_s", 1), ("q_rad", 6), ("qd_rad_s", 6), ("qd_cmd_rad_s", 6), ("v_a_m_s", 3),
                ("v_r_m_s", 3), ("v_e_m_s", 3), ("omega_rad_s", 3), ("position_error_m", 1),
                ("angle_error_rad", 1), ("min_distance_m", 1), ("qp_time_s", 1), ("step_s", 1), ("period_s", 1),
                ("hand_distance_m", 1))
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
        f = np.empty(N_FLOAT)
        f[0] = sample.device_time_s
        f[1:7] = sample.q
        f[7:13] = sample.qd
        f[13:19] = arm.qd_command
        step = arm.last_result
        tracking = arm.state in TRACKING_STATES
        if step is not None and tracking:
            f[19:22], f[22:25], f[25:28], f[28:31] = step.v_a, step.v_r, step.v_e, step.omega
            f[31], f[32], f[33], f[34] = step.position_error, step.angle_error, step.min_distance, step.qp_time_s
            qp_ok, rows, active = int(step.qp_ok), step.rows, step.active_rows
        else:
            f[19:35] = np.nan
            qp_ok, rows, active = 1, 0, 0
        stats = arm.stats
        f[35], f[36], f[37] = stats.last_step_ns * 1e-9, stats.last_period_ns * 1e-9, arm.hand_distance
        self.append((sample.arrival_ns, stats.cycles, STATES.index(arm.state), int(tracking), qp_ok, rows, active,
                     arm.world_stamp_ns), f)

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
