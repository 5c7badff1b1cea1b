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

from planner.cycle import RETREAT, TRACK

from ..arm import TRACKING_STATES, ArmState

if TYPE_CHECKING:
    from drivers.base import ArmSample

    from ..arm import Arm

STATES = tuple(ArmState)

# int64 columns, then float64 columns, of one cycle: the step's input (planner/cycle.py's
# CycleInput: the robot's state, the cycle's times, the previous command, the latency, the target,
# the turn memory, and where its obstacles came from: the tracker frame whose objects /planner/world
# keeps, the other arm's robot state its parts were placed from), its output (the command and the
# terms behind it), and what the loop did with it — so that armm-replay (services/rerun.py) can call
# the same step over the same inputs offline.
INT_FIELDS = ("arrival_ns", "cycle", "state", "tracking", "phase", "qp_ok", "rows", "active_rows", "qp_iterations",
              "reached", "world_stamp_ns", "honours_rows", "other_stamp_ns", "other_honours_rows", "turn_keys",
              "turns_0", "turns_1", "turns_2")
FLOAT_FIELDS = (("device_time_s", 1), ("q_rad", 6), ("qd_rad_s", 6), ("qd_cmd_rad_s", 6),
                # the step's input beyond the robot's state
                ("qd_prev_rad_s", 6), ("step_dt_s", 1), ("hold_s", 1), ("slowing_s", 1), ("latency_s", 1),
                ("target_position_m", 3), ("target_rotation", 9), ("target_max_speed_m_s", 1),
                # its output
                ("qd_plan_rad_s", 6), ("v_a_m_s", 3), ("v_r_m_s", 3), ("v_e_m_s", 3), ("omega_rad_s", 3),
                ("position_error_m", 1), ("angle_error_rad", 1), ("min_distance_m", 1), ("hand_distance_m", 1),
                ("step_s", 1), ("period_s", 1))
N_INT = len(INT_FIELDS)
N_FLOAT = sum(n for _, n in FLOAT_FIELDS)
_HEADER = 16  # uint64 written count, uint64 enabled
TURN_WORDS = 3  # the turn memory, 2 bits a key (0 none, 1 left, 2 right), 32 keys a word


def pack_turns(turns: np.ndarray) -> tuple[int, ...]:
    """The turn memory (planner/cycle.py: +1 left, −1 right, 0) as TURN_WORDS int64 words."""
    words = [0] * TURN_WORDS
    for k, side in enumerate(turns.tolist()[:32 * TURN_WORDS]):
        if side:
            words[k // 32] |= (1 if side > 0 else 2) << (2 * (k % 32))
    return tuple(w - (1 << 64) if w >= 1 << 63 else w for w in words)


def unpack_turns(words: list[int], keys: int) -> np.ndarray:
    out = np.zeros(keys, dtype=np.int8)
    for k in range(min(keys, 32 * TURN_WORDS)):
        code = (words[k // 32] >> (2 * (k % 32))) & 3
        out[k] = 1 if code == 1 else (-1 if code == 2 else 0)
    return out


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
        inp, out = arm.input, arm.out
        f[_AT["device_time_s"]] = sample.device_time_s
        f[_AT["q_rad"]] = sample.q
        f[_AT["qd_rad_s"]] = sample.qd
        f[_AT["qd_cmd_rad_s"]] = arm.qd_command
        f[_AT["qd_prev_rad_s"]] = inp.qd_prev
        f[_AT["step_dt_s"]], f[_AT["hold_s"]], f[_AT["slowing_s"]] = inp.dt, inp.hold, inp.slowing
        f[_AT["latency_s"]] = inp.latency_s
        planned = inp.phase in (TRACK, RETREAT)
        if inp.phase == TRACK:
            f[_AT["target_position_m"]], f[_AT["target_rotation"]] = inp.p_g, inp.R_g.ravel()
            f[_AT["target_max_speed_m_s"]] = inp.max_speed
        if planned:  # the step's answer, where it computed one
            f[_AT["qd_plan_rad_s"]] = out.qd
            f[_AT["v_a_m_s"]], f[_AT["v_r_m_s"]], f[_AT["v_e_m_s"]] = out.v_a, out.v_r, out.v_e
            f[_AT["omega_rad_s"]] = out.omega
            f[_AT["position_error_m"]], f[_AT["angle_error_rad"]] = out.position_error, out.angle_error
        f[_AT["min_distance_m"]] = out.min_distance
        f[_AT["hand_distance_m"]] = out.hand_distance
        stats = arm.stats
        f[_AT["step_s"]], f[_AT["period_s"]] = stats.last_step_ns * 1e-9, stats.last_period_ns * 1e-9
        around = arm.surroundings
        self.append((sample.arrival_ns, stats.cycles, STATES.index(arm.state), int(arm.state in TRACKING_STATES),
                     inp.phase, int(out.qp_ok), out.rows, out.active_rows, out.qp_iterations, int(out.reached),
                     around.world_stamp_ns, int(arm.honours_rows),
                     around.other_stamp_ns if len(inp.others) else 0, int(around.other_honours_rows),
                     len(inp.turns), *pack_turns(inp.turns)), f)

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
