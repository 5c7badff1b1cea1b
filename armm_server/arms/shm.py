"""What every arm's step reads of the rest of the room, in shared memory behind a generation counter.

Each arm's control loop runs in a process of its own (armm_server/arms/process.py). Every cycle it
needs the tracked obstacles (and which are lost), the tracker frame's stamp, and the other arm's
parts where they are now. Sending those over a pipe would pickle a few kB 500 times a second per
arm and wake the daemon's event loop for each; instead the writer of each piece (the daemon for the
world, each arm process for its own parts) keeps it in a fixed block of shared memory, and the
reader copies it out when its generation has moved.

The block is a *seqlock*: the writer makes the generation odd, writes, makes it even again; a
reader copies the payload between two reads of the generation and keeps the copy only if both
were the same even number. A reader never blocks the writer (a real-time loop must never wait on
the daemon), and never keeps a torn snapshot (tests/unit/test_shm.py checks it under concurrent
writes from another process). One writer per block.

Ordering: numpy's stores land in program order on x86-64 (TSO), the machine the daemon runs on;
on a weakly ordered CPU (aarch64) the generation would need fences, which Python does not expose;
the reader there still rejects most torn copies but not all — do not deploy on aarch64 without them.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from dataclasses import dataclass
from multiprocessing import shared_memory

import coal
import numpy as np
import pinocchio as pin

from planner.avoidance import ObstacleInput, ObstacleSet, box_input, sphere_input
from planner.distance import ArmCollisionModel, Shape

_GENERATION = 8  # bytes: one uint64 at the start of every block


# How long a reader keeps trying for a consistent copy before it makes do with the one it had: a
# write takes ≈ 10 µs, so only a writer preempted mid-write keeps a reader out this long.
READ_BUDGET_NS = 200_000


class SeqlockBlock:
    """``size`` bytes of shared memory behind a generation counter. The creator owns (unlinks) it."""

    def __init__(self, name: str | None, size: int, create: bool) -> None:
        self.size = size
        self.created = create
        # The creator (the daemon) unlinks the block. An attaching arm process is the daemon's child
        # and shares its resource tracker, where the name is already registered once: it leaves the
        # registration alone (unregistering would drop the daemon's), so a block is never unlinked
        # under a live daemon and is unlinked by the tracker if the daemon is killed.
        self.shm = shared_memory.SharedMemory(name=name, create=create, size=_GENERATION + size)
        self.generation_view = np.ndarray((1,), dtype=np.uint64, buffer=self.shm.buf, offset=0)
        self.buf = self.shm.buf[_GENERATION:_GENERATION + size]

    @property
    def name(self) -> str:
        return self.shm.name

    @property
    def generation(self) -> int:
        return int(self.generation_view[0])

    def begin_write(self) -> int:
        g = int(self.generation_view[0]) | 1  # odd: a write in progress
        self.generation_view[0] = g
        return g

    def end_write(self, g: int) -> int:
        self.generation_view[0] = g + 1
        return g + 1

    def close(self) -> None:
        self.generation_view = None  # type: ignore[assignment]
        self.buf.release()
        self.shm.close()
        if self.created:
            self.shm.unlink()


@dataclass(frozen=True)
class WorldLayout:
    """Sizes of the world block: how many obstacles, how many bytes of names."""

    capacity: int = 64
    names_bytes: int = 8192


# One obstacle record (float64): kind, is_hand, lost, centre (3), rotation (9, row-major),
# half extents or (radius, 0, 0) (3), z_max, velocity (3), bound radius; one spare.
_RECORD = 24
_BOX, _SPHERE = 0.0, 1.0


@dataclass(frozen=True, slots=True)
class ObstacleRecord:
    """One obstacle in numbers: what the world block carries and what its reader turns back into
    the planner's :class:`ObstacleInput`. Built by the daemon's object registry."""

    name: str
    is_sphere: bool
    is_hand: bool
    lost: bool
    center: np.ndarray
    rotation: np.ndarray
    half_extents: np.ndarray  # for a sphere: (radius, 0, 0)
    velocity: np.ndarray
    carried_by: str | None = None  # the arm holding it: not an obstacle to that arm

    def values(self) -> np.ndarray:
        out = np.zeros(_RECORD)
        out[0] = _SPHERE if self.is_sphere else _BOX
        out[1] = float(self.is_hand)
        out[2] = float(self.lost)
        out[3:6] = self.center
        out[6:15] = np.asarray(self.rotation, dtype=float).ravel()
        out[15:18] = self.half_extents
        out[19:22] = self.velocity
        return out


def input_from_record(name: str, values: np.ndarray, box: coal.Box | None = None) -> ObstacleInput:
    """The planner's input for one record (the same construction as the daemon's own registry)."""
    center = values[3:6].copy()
    velocity = values[19:22].copy()
    if values[0] == _SPHERE:
        return sphere_input(name, center, float(values[15]), velocity, is_hand=bool(values[1]))
    rotation = values[6:15].reshape(3, 3).copy()
    half = values[15:18].copy()
    if box is None:
        return box_input(name, center, rotation, half, velocity)
    z_max = float(center[2] + np.abs(rotation[2]) @ half)
    return ObstacleInput(name, Shape(box, pin.SE3(rotation, center)), center, z_max, velocity,
                         float(np.linalg.norm(half)))


def inputs_from_records(records: Iterable[ObstacleRecord]) -> tuple[ObstacleSet, dict[str, bool]]:
    """Records → the step's ObstacleSet and the lost flags (in-process use; no shared memory)."""
    inputs, lost = [], {}
    for r in records:
        inputs.append(input_from_record(r.name, r.values()))
        lost[r.name] = r.lost
    return ObstacleSet(inputs), lost


class WorldWriter:
    """The daemon's end of the world block: written once per tracker frame (or registry change)."""

    def __init__(self, layout: WorldLayout = WorldLayout(), name: str | None = None, create: bool = True) -> None:
        self.layout = layout
        self._names_at = 32  # after the ints: count, names version, stamp_ns, names length
        self._records_at = self._names_at + layout.names_bytes
        size = self._records_at + 8 * _RECORD * layout.capacity
        self.block = SeqlockBlock(name, size, create=create)
        self._ints = np.ndarray((4,), dtype=np.int64, buffer=self.block.buf, offset=0)
        self._records = np.ndarray((layout.capacity, _RECORD), dtype=np.float64, buffer=self.block.buf,
                                   offset=self._records_at)
        self._names: tuple[tuple[str, str | None], ...] | None = None
        self._names_version = int(self._ints[1]) + 1  # an attached writer moves on from what is there
        self.writes = 0

    @property
    def name(self) -> str:
        return self.block.name

    def write(self, records: list[ObstacleRecord], stamp_ns: int) -> int:
        if len(records) > self.layout.capacity:
            raise ValueError(f"{len(records)} obstacles: the shared world holds {self.layout.capacity}")
        names = tuple((r.name, r.carried_by) for r in records)
        encoded = None
        if names != self._names:
            encoded = json.dumps({"names": [n for n, _ in names],
                                  "carried_by": {n: c for n, c in names if c is not None}}).encode()
            if len(encoded) > self.layout.names_bytes:
                raise ValueError(f"obstacle names take {len(encoded)} bytes: the shared world holds "
                                 f"{self.layout.names_bytes}")
        g = self.block.begin_write()
        if encoded is not None:
            self._names, self._names_version = names, self._names_version + 1
            self.block.buf[self._names_at:self._names_at + len(encoded)] = encoded
            self._ints[3] = len(encoded)
        for i, r in enumerate(records):
            self._records[i] = r.values()
        self._ints[0] = len(records)
        self._ints[1] = self._names_version
        self._ints[2] = stamp_ns
        self.writes += 1
        return self.block.end_write(g)

    def close(self) -> None:
        self._ints = self._records = None  # type: ignore[assignment]
        self.block.close()


class WorldReader:
    """An arm process's end of the world block: the ObstacleSet of the latest frame, rebuilt only
    when the generation moved; an unchanged record (a static box) keeps its input. What ``arm``
    carries (an object registered ``carried_by`` it) is left out of its set."""

    def __init__(self, name: str, layout: WorldLayout = WorldLayout(), arm: str | None = None) -> None:
        self.layout = layout
        self.arm = arm
        self._carried: set[str] = set()
        names_at = 32
        records_at = names_at + layout.names_bytes
        self.block = SeqlockBlock(name, records_at + 8 * _RECORD * layout.capacity, create=False)
        self._names_at = names_at
        self._ints = np.ndarray((4,), dtype=np.int64, buffer=self.block.buf, offset=0)
        self._records = np.ndarray((layout.capacity, _RECORD), dtype=np.float64, buffer=self.block.buf,
                                   offset=records_at)
        self._copy = np.zeros((layout.capacity, _RECORD))
        self._generation = -1
        self._names_version = -1
        self._names: list[str] = []
        self._by_name: dict[str, tuple[bytes, ObstacleInput]] = {}
        self._boxes: dict[str, tuple[bytes, coal.Box]] = {}
        self.obstacles = ObstacleSet([])
        self.lost: dict[str, bool] = {}
        self.stamp_ns = 0
        self.torn_retries = 0  # copies thrown away because the writer was busy: how often they collide
        self.stale_reads = 0  # cycles that kept the previous snapshot: the writer stayed busy too long

    def read(self) -> tuple[ObstacleSet, dict[str, bool], int]:
        g = self.block.generation
        if g != self._generation:
            self._refresh()
        return self.obstacles, self.lost, self.stamp_ns

    def _refresh(self) -> None:
        give_up = time.perf_counter_ns() + READ_BUDGET_NS
        while True:
            if time.perf_counter_ns() > give_up:
                self.stale_reads += 1  # keep the last consistent snapshot; the next cycle tries again
                return
            g1 = self.block.generation
            if g1 & 1:
                self.torn_retries += 1
                continue
            count, names_version, stamp_ns, names_length = (int(v) for v in self._ints)
            count = min(max(count, 0), self.layout.capacity)
            np.copyto(self._copy[:count], self._records[:count])
            names_raw = None
            if names_version != self._names_version:
                names_raw = bytes(self.block.buf[self._names_at:self._names_at + max(0, min(
                    names_length, self.layout.names_bytes))])
            if self.block.generation != g1:
                self.torn_retries += 1
                continue
            break
        if names_raw is not None:
            decoded = json.loads(names_raw) if names_raw else {"names": [], "carried_by": {}}
            self._names = decoded["names"]
            self._carried = {n for n, c in decoded["carried_by"].items() if c == self.arm}
            self._names_version = names_version
        inputs, lost, kept = [], {}, {}
        for i, name in enumerate(self._names[:count]):
            if name in self._carried:
                continue
            values = self._copy[i]
            key = values.tobytes()
            cached = self._by_name.get(name)
            if cached is not None and cached[0] == key:
                o = cached[1]
            else:
                box = None
                if values[0] == _BOX:
                    half_key = values[15:18].tobytes()
                    known = self._boxes.get(name)
                    if known is None or known[0] != half_key:
                        known = self._boxes[name] = (half_key, coal.Box(*(2.0 * values[15:18]).tolist()))
                    box = known[1]
                o = input_from_record(name, values, box)
            kept[name] = (key, o)
            inputs.append(o)
            lost[name] = bool(values[2])
        self._by_name = kept
        self.obstacles = ObstacleSet(inputs)
        self.lost = lost
        self.stamp_ns = stamp_ns
        self._generation = g1

    def close(self) -> None:
        self._ints = self._records = None  # type: ignore[assignment]
        self.block.close()


# ---- one arm's parts, for the other arm ---------------------------------------------------------

_PART = 15  # rotation (9), position (3), velocity of the centre (3)
_ARM_HEADER = 4  # int64: placed (0/1), honours_rows (0/1), stamp_ns, parts


def geometry_values(model: ArmCollisionModel, out: np.ndarray) -> np.ndarray:
    """``out`` (parts × 15): each part's rotation, position and velocity as the last
    :meth:`ArmCollisionModel.place` left them — what the other arm's step takes them as."""
    placements = model.placements  # as the last place() left them: one copy for all parts
    out[:, 0:9] = placements[:, :3, :3].reshape(-1, 9)
    out[:, 9:12] = placements[:, :3, 3]
    out[:, 12:15] = model.velocities
    return out


def place_from_values(model: ArmCollisionModel, values: np.ndarray) -> None:
    """A replica of an arm's model takes the parts' poses and velocities of :func:`geometry_values`."""
    for i, part in enumerate(model.parts):
        part.pose = pin.SE3(values[i, 0:9].reshape(3, 3), values[i, 9:12])
    model.centers = values[:, 9:12].copy()  # a new array: the other-arm obstacle cache keys on it
    model.velocities = values[:, 12:15].copy()


class ArmGeometryWriter:
    """An arm process publishes its parts each cycle, after placing them from the robot's state
    (what :meth:`ArmCollisionModel.place` left in ``placements`` and ``velocities``).
    The daemon creates the block (``create=True``) so that it outlives a restarted arm process; the
    arm process attaches to it as its one writer."""

    def __init__(self, parts: int, name: str | None = None, create: bool = True) -> None:
        self.parts = parts
        self.block = SeqlockBlock(name, 8 * (_ARM_HEADER + _PART * parts), create=create)
        self._ints = np.ndarray((_ARM_HEADER,), dtype=np.int64, buffer=self.block.buf, offset=0)
        self._values = np.ndarray((parts, _PART), dtype=np.float64, buffer=self.block.buf, offset=8 * _ARM_HEADER)
        self._ints[3] = parts

    def clear(self) -> None:
        """Nothing placed (the arm process is gone): the other arm stops seeing stale parts move."""
        g = self.block.begin_write()
        self._ints[0] = 0
        self._values[:, 12:15] = 0.0
        self.block.end_write(g)

    @property
    def name(self) -> str:
        return self.block.name

    def write(self, model: ArmCollisionModel, honours_rows: bool, stamp_ns: int) -> int:
        g = self.block.begin_write()
        geometry_values(model, self._values)
        self._ints[0] = 1
        self._ints[1] = int(honours_rows)
        self._ints[2] = stamp_ns
        return self.block.end_write(g)

    def close(self) -> None:
        self._ints = self._values = None  # type: ignore[assignment]
        self.block.close()


class ArmGeometryReader:
    """The other arm's parts as seen by this arm's process: a replica of its collision model
    (built from the same configuration) whose parts take the published poses."""

    def __init__(self, name: str, model: ArmCollisionModel) -> None:
        self.model = model
        parts = len(model.parts)
        self.block = SeqlockBlock(name, 8 * (_ARM_HEADER + _PART * parts), create=False)
        self._ints = np.ndarray((_ARM_HEADER,), dtype=np.int64, buffer=self.block.buf, offset=0)
        self._values = np.ndarray((parts, _PART), dtype=np.float64, buffer=self.block.buf, offset=8 * _ARM_HEADER)
        self._copy = np.zeros((parts, _PART))
        self._generation = -1
        self.placed = False
        self.honours_rows = False
        self.stamp_ns = 0
        self.torn_retries = 0
        self.stale_reads = 0

    def read(self) -> bool:
        """Refresh the replica if the other arm published since; True when it has ever placed its parts."""
        if self.block.generation == self._generation:
            return self.placed
        give_up = time.perf_counter_ns() + READ_BUDGET_NS
        while True:
            if time.perf_counter_ns() > give_up:
                self.stale_reads += 1
                return self.placed
            g1 = self.block.generation
            if g1 & 1:
                self.torn_retries += 1
                continue
            placed, honours, stamp_ns, _parts = (int(v) for v in self._ints)
            np.copyto(self._copy, self._values)
            if self.block.generation == g1:
                break
            self.torn_retries += 1
        self._generation = g1
        self.placed, self.honours_rows, self.stamp_ns = bool(placed), bool(honours), stamp_ns
        if self.placed:
            place_from_values(self.model, self._copy)
        return self.placed

    def close(self) -> None:
        self._ints = self._values = None  # type: ignore[assignment]
        self.block.close()
