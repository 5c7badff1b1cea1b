"""One writer, any number of readers, in shared memory behind a generation counter: the one seqlock
block of the project (the daemon's world and each arm's parts for the arm processes,
armm_server/arms/shm.py; each simulated UR controller's state for the simulation,
simulators/ur_process.py).

The writer makes the generation odd, writes, and makes it even again. A reader copies the payload
between two reads of the generation and keeps the copy only if both were the same even number. A
reader never blocks the writer (a real-time loop must never wait on another process), and never
keeps a torn copy. After a budget of tries (only a writer preempted mid-write keeps it out that
long) it makes do with the last whole copy it had.

The generation is one aligned 8-byte word, read and written through a numpy view: struct's
little-endian codes move it a byte at a time, and a reader caught between two bytes of an
increment could read an even number that was never written.

Ordering: numpy's stores land in program order on x86-64 (TSO), the machine the daemon runs on. On
a weakly ordered CPU (aarch64) the generation would need fences, which Python does not expose; the
reader there still rejects most torn copies but not all. Do not deploy on aarch64 without them.

Why not a library: a lock (multiprocessing's, or a futex) would let a reader hold up the writer,
and the readers here are a 500 Hz loop and a 120 Hz one on another process's data.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable
from multiprocessing import resource_tracker, shared_memory
from typing import TypeVar

import numpy as np

GENERATION_BYTES = 8  # one uint64 at the start of every block

# How long a reader keeps trying for a consistent copy before it makes do with the one it had: a
# write takes ≈ 10 µs, so only a writer preempted mid-write keeps a reader out this long.
READ_BUDGET_NS = 200_000

T = TypeVar("T")


class SeqlockBlock:
    """``size`` bytes of shared memory behind a generation counter. The creator owns it: it alone
    unlinks it, at :meth:`close`.

    ``shares_tracker``: an attaching process that shares the creator's resource tracker (a
    multiprocessing child) leaves the registration alone, since unregistering would drop the
    creator's and the tracker would then not unlink the block if the creator were killed. A process
    with a tracker of its own (a subprocess) unregisters, or its tracker would unlink the block under
    the creator when it exits."""

    def __init__(self, name: str | None, size: int, create: bool, shares_tracker: bool = True) -> None:
        self.size = size
        self.created = create
        self.shm = shared_memory.SharedMemory(name=name, create=create, size=GENERATION_BYTES + size)
        if not create and not shares_tracker:
            with contextlib.suppress(Exception):
                resource_tracker.unregister(self.shm._name, "shared_memory")  # type: ignore[attr-defined]
        self.generation_view = np.ndarray((1,), dtype=np.uint64, buffer=self.shm.buf, offset=0)
        self.buf = self.shm.buf[GENERATION_BYTES:GENERATION_BYTES + size]
        self.torn_retries = 0  # copies thrown away because the writer was busy: how often they collide
        self.stale_reads = 0  # reads that kept the last whole copy: the writer stayed busy too long

    @property
    def name(self) -> str:
        return self.shm.name

    @property
    def generation(self) -> int:
        return self.generation_view.item()

    # ---- the writer ------------------------------------------------------------------------------

    def begin_write(self) -> int:
        g = int(self.generation_view[0]) | 1  # odd: a write in progress
        self.generation_view[0] = g
        return g

    def end_write(self, g: int) -> int:
        self.generation_view[0] = g + 1
        return g + 1

    # ---- a reader --------------------------------------------------------------------------------

    def read(self, copy: Callable[[], T], budget_ns: int = READ_BUDGET_NS,
             yield_after: int | None = None) -> tuple[int, T] | None:
        """``copy()`` run until it saw one whole write: (its generation, what it returned); None
        when the writer stayed busy past ``budget_ns`` (counted in ``stale_reads``; keep the last
        copy). ``copy`` must copy *out* (into a buffer of its own, or a new object): a torn attempt
        is thrown away, and must not have overwritten what the caller kept. ``yield_after``: give
        the CPU away after that many tries (a reader at a lower priority than the writer, on the
        same core, would otherwise spin out its budget while the writer cannot finish)."""
        give_up = 0  # the clock is read only once a try has failed (the common read succeeds at once)
        attempt = 0
        while True:
            g1 = self.generation
            if not g1 & 1:
                value = copy()
                if self.generation == g1:
                    return g1, value
            self.torn_retries += 1
            attempt += 1
            now = time.perf_counter_ns()
            if not give_up:
                give_up = now + budget_ns
            elif now > give_up:
                self.stale_reads += 1
                return None
            if yield_after is not None and attempt > yield_after:
                os.sched_yield()

    def close(self) -> None:
        self.generation_view = None  # type: ignore[assignment]  # (a view pins the mapping open)
        self.buf.release()
        self.shm.close()
        if self.created:
            with contextlib.suppress(FileNotFoundError):
                self.shm.unlink()
