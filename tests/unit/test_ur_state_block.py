"""The shared-memory state block a UR controller process writes every tick and the simulated
world reads: whole records only, under concurrent writes from another process."""

from __future__ import annotations

import subprocess
import sys
import time

from simulators.ur_process import StateBlock

STATS = {"ticks": 0, "packets_out": 0, "packets_in": 0, "overruns": 0}


def _write_for(name: str, seconds: float) -> None:
    block = StateBlock(name, create=False)
    deadline = time.monotonic() + seconds
    k = 0
    while time.monotonic() < deadline:
        k += 1
        value = float(k)
        block.write(value, [value] * 6, [-value] * 6, k % 2 == 0, {**STATS, "ticks": k})
    block.close()


def test_a_reader_never_sees_a_torn_record_under_concurrent_writes() -> None:
    block = StateBlock()
    try:
        # a process of its own, started as the simulation starts a UR controller's
        writer = subprocess.Popen([sys.executable, "-c", "from tests.unit.test_ur_state_block import _write_for; "
                                   f"_write_for({block.name!r}, 1.5)"])
        seen, newest = 0, 0.0
        give_up = time.monotonic() + 10.0
        while writer.poll() is None and time.monotonic() < give_up:
            record = block.read()
            t, q, qd, ticks = record[0], record[1:7], record[7:13], record[14]
            if t == 0.0:
                continue
            assert all(v == t for v in q) and all(v == -t for v in qd) and ticks == t
            assert t >= newest  # never an older record than one already read
            newest = t
            seen += 1
        assert writer.wait(5) == 0 and seen > 100 and newest > 1000
    finally:
        block.close()
