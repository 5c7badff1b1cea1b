"""What every arm's step reads of the rest of the room, in shared memory behind a generation counter.

Each arm's control loop runs in a process of its own (armm_server/arms/process.py). Every cycle it
needs the tracked obstacles (and which are lost), the tracker frame's stamp, and the other arm's
parts where they are now. Sending those over a pipe would pickle a few kB 500 times a second per
arm and wake the daemon's event loop for each; instead the writer of each piece (the daemon for the
world, each arm process for its own parts) keeps it in a fixed block of shared memory, and the
reader copies it out when its generation has moved.

Each block is a seqlock (drivers/seqlock.py): a reader never blocks the writer and never keeps a
torn snapshot (tests/unit/test_shm.py checks it under concurrent writes from another process). One
writer per block.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from drivers.seqlock import SeqlockBlock
from planner.cycle import KEY, NO_ROWS, ROW, box_row, sphere_row


@dataclass(frozen=True)
class WorldLayout:
    """Sizes of the world block: how many obstacles, how many bytes of names."""

    capacity: int = 64
    names_bytes: int = 8192


@dataclass(frozen=True, slots=True)
class ObstacleRecord:
    """One obstacle in numbers, as the daemon's object registry builds it: what the world block
    carries (as the step's row, planner/cycle.py) and what a recording keeps."""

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
        """The step's row of this obstacle (its key is set by whoever lists the rows)."""
        if self.is_sphere:
            return sphere_row(self.center, float(self.half_extents[0]), self.velocity, self.is_hand, lost=self.lost)
        return box_row(self.center, self.rotation, self.half_extents, self.velocity, lost=self.lost)


def rows_from_records(records: Iterable[ObstacleRecord], arm: str | None = None) -> tuple[np.ndarray, tuple[str, ...]]:
    """Records → the step's obstacle rows (keyed one by one) and their names; for ``arm``, without
    what it carries."""
    kept = [r for r in records if arm is None or r.carried_by != arm]
    rows = np.array([r.values() for r in kept]).reshape(-1, ROW)
    rows[:, KEY] = np.arange(len(rows))
    return rows, tuple(r.name for r in kept)


class WorldWriter:
    """The daemon's end of the world block: written once per tracker frame (or registry change)."""

    def __init__(self, layout: WorldLayout = WorldLayout(), name: str | None = None, create: bool = True) -> None:
        self.layout = layout
        self._names_at = 32  # after the ints: count, names version, stamp_ns, names length
        self._records_at = self._names_at + layout.names_bytes
        size = self._records_at + 8 * ROW * layout.capacity
        self.block = SeqlockBlock(name, size, create=create)
        self._ints = np.ndarray((4,), dtype=np.int64, buffer=self.block.buf, offset=0)
        self._records = np.ndarray((layout.capacity, ROW), dtype=np.float64, buffer=self.block.buf,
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


class _BlockReader:
    """A reader's counters are its block's (drivers/seqlock.py counts them)."""

    block: SeqlockBlock

    @property
    def torn_retries(self) -> int:
        return self.block.torn_retries

    @property
    def stale_reads(self) -> int:
        return self.block.stale_reads


class WorldReader(_BlockReader):
    """An arm process's end of the world block: the step's rows of the latest frame (and their
    names), copied out only when the generation moved. What ``arm`` carries (an object registered
    ``carried_by`` it) is left out of its rows."""

    def __init__(self, name: str, layout: WorldLayout = WorldLayout(), arm: str | None = None) -> None:
        self.layout = layout
        self.arm = arm
        names_at = 32
        records_at = names_at + layout.names_bytes
        self.block = SeqlockBlock(name, records_at + 8 * ROW * layout.capacity, create=False)
        self._names_at = names_at
        self._ints = np.ndarray((4,), dtype=np.int64, buffer=self.block.buf, offset=0)
        self._records = np.ndarray((layout.capacity, ROW), dtype=np.float64, buffer=self.block.buf,
                                   offset=records_at)
        self._copy = np.zeros((layout.capacity, ROW))
        self._generation = -1
        self._names_version = -1
        self._kept: np.ndarray = np.zeros(0, dtype=np.int64)  # the rows of the block this arm takes
        self.rows = NO_ROWS
        self.names: tuple[str, ...] = ()
        self.stamp_ns = 0

    def read(self) -> tuple[np.ndarray, tuple[str, ...], int]:
        """(rows, names, stamp of the tracker frame): the same arrays until the world changes."""
        g = self.block.generation
        if g != self._generation:
            self._refresh()
        return self.rows, self.names, self.stamp_ns

    def _copy_out(self) -> tuple[int, int, int, bytes | None]:
        """One attempt: the counts and stamp, the rows into the scratch copy, the names if new."""
        count, names_version, stamp_ns, names_length = self._ints.tolist()
        count = min(max(count, 0), self.layout.capacity)
        np.copyto(self._copy[:count], self._records[:count])
        names_raw = None
        if names_version != self._names_version:
            names_raw = bytes(self.block.buf[self._names_at:self._names_at + max(0, min(
                names_length, self.layout.names_bytes))])
        return count, names_version, stamp_ns, names_raw

    def _refresh(self) -> None:
        read = self.block.read(self._copy_out)
        if read is None:  # the writer stayed busy: keep the last consistent snapshot, try next cycle
            return
        g1, (count, names_version, stamp_ns, names_raw) = read
        if names_raw is not None:
            decoded = json.loads(names_raw) if names_raw else {"names": [], "carried_by": {}}
            carried = {n for n, c in decoded["carried_by"].items() if c == self.arm}
            kept = [i for i, n in enumerate(decoded["names"]) if n not in carried]
            self._kept = np.array(kept, dtype=np.int64)
            self.names = tuple(decoded["names"][i] for i in kept)
            self._names_version = names_version
        kept = self._kept[self._kept < count]
        rows = self._copy[kept]  # a new array: the previous snapshot stays as it was
        rows[:, KEY] = np.arange(len(rows))
        self.rows = rows
        if len(kept) != len(self.names):
            self.names = self.names[:len(kept)]
        self.stamp_ns = stamp_ns
        self._generation = g1

    def close(self) -> None:
        self._ints = self._records = None  # type: ignore[assignment]
        self.block.close()


# ---- one arm's parts, for the other arm ---------------------------------------------------------

_PART = 15  # rotation (9, row-major), position (3), velocity of the centre (3)
_ARM_HEADER = 4  # int64: placed (0/1), honours_rows (0/1), stamp_ns, parts


class ArmGeometryWriter:
    """An arm process publishes its parts each cycle, where its step placed them (the step's
    ``parts``: rotation and centre) and how fast their centres move.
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

    def write(self, placements: np.ndarray, velocities: np.ndarray, honours_rows: bool, stamp_ns: int) -> int:
        g = self.block.begin_write()
        self._values[:, 0:12] = placements
        self._values[:, 12:15] = velocities
        self._ints[0] = 1
        self._ints[1] = int(honours_rows)
        self._ints[2] = stamp_ns
        return self.block.end_write(g)

    def close(self) -> None:
        self._ints = self._values = None  # type: ignore[assignment]
        self.block.close()


class ArmGeometryReader(_BlockReader):
    """The other arm's parts as seen by this arm's process: the values it last published
    (``values``: parts × 15, rotation, centre, velocity), copied out when it published again."""

    def __init__(self, name: str, parts: int) -> None:
        self.block = SeqlockBlock(name, 8 * (_ARM_HEADER + _PART * parts), create=False)
        self._ints = np.ndarray((_ARM_HEADER,), dtype=np.int64, buffer=self.block.buf, offset=0)
        self._values = np.ndarray((parts, _PART), dtype=np.float64, buffer=self.block.buf, offset=8 * _ARM_HEADER)
        self.values = np.zeros((parts, _PART))
        self._scratch = np.zeros((parts, _PART))  # a copy in progress: ``values`` stays whole until it checks out
        self._generation = -1
        self.placed = False
        self.honours_rows = False
        self.stamp_ns = 0

    def _copy_out(self) -> list[int]:
        np.copyto(self._scratch, self._values)
        return self._ints.tolist()

    def read(self) -> bool:
        """Refresh ``values`` if the other arm published since; True when it has ever placed its parts."""
        if self.block.generation == self._generation:
            return self.placed
        read = self.block.read(self._copy_out)
        if read is None:
            return self.placed
        self._generation, (placed, honours, stamp_ns, _parts) = read
        self.values, self._scratch = self._scratch, self.values
        self.placed, self.honours_rows, self.stamp_ns = bool(placed), bool(honours), stamp_ns
        return self.placed

    def close(self) -> None:
        self._ints = self._values = None  # type: ignore[assignment]
        self.block.close()
