"""The ring that carries each arm's cycles to a recording: order, overrun, another process writing."""

from __future__ import annotations

import multiprocessing
import time

import numpy as np

from armm_server.arms.cycles import FLOAT_SLICES, INT_FIELDS, N_FLOAT, N_INT, CycleRing


def row(k: int) -> tuple[tuple[int, ...], np.ndarray]:
    return tuple(k * 10 + i for i in range(N_INT)), np.full(N_FLOAT, float(k))


def test_rows_come_out_in_order_once_and_only_while_enabled() -> None:
    ring = CycleRing(capacity=16)
    try:
        assert not ring.enabled
        ring.set_enabled(True)
        for k in range(10):
            ring.append(*row(k))
        out = ring.drain()
        assert len(out) == 10 and out.lost == 0
        assert out.column("arrival_ns").tolist() == [k * 10 for k in range(10)]
        assert out.column("cycle").tolist() == [k * 10 + 1 for k in range(10)]
        assert out.column("q_rad").shape == (10, 6) and np.all(out.column("q_rad")[3] == 3.0)
        assert len(ring.drain()) == 0  # each row once
        # the columns cover every float exactly once
        covered = sorted(i for sl in FLOAT_SLICES.values() for i in range(sl.start, sl.stop))
        assert covered == list(range(N_FLOAT)) and len(INT_FIELDS) == N_INT
    finally:
        ring.close()


def test_a_reader_a_whole_ring_behind_loses_the_oldest_rows_and_counts_them() -> None:
    ring = CycleRing(capacity=8)
    try:
        ring.set_enabled(True)
        for k in range(20):
            ring.append(*row(k))
        out = ring.drain()
        assert len(out) == 8 and out.lost == 12 and ring.lost == 12
        assert out.column("arrival_ns").tolist() == [k * 10 for k in range(12, 20)]
        ring.set_enabled(False)
        ring.append(*row(20))  # a writer that ignores the flag still cannot make the reader re-read
        ring.set_enabled(True)  # enabling again starts from now: nothing of before
        assert len(ring.drain()) == 0
    finally:
        ring.close()


def _write(name: str, count: int) -> None:
    ring = CycleRing(name, capacity=256, create=False)
    for k in range(count):
        ring.append(*row(k))
        if k % 50 == 0:
            time.sleep(0.001)
    ring.close()


def test_rows_written_by_another_process_while_read_are_whole_and_in_order() -> None:
    ring = CycleRing(capacity=256)
    try:
        ring.set_enabled(True)
        writer = multiprocessing.get_context("spawn").Process(target=_write, args=(ring.name, 20_000))
        writer.start()
        got, lost = [], 0
        while writer.is_alive() or len(got) + lost < 20_000:
            out = ring.drain()
            lost += out.lost
            got += out.column("arrival_ns").tolist()
            for ints, floats in zip(out.ints, out.floats, strict=True):  # never half of one row and half of another
                k = int(ints[0]) // 10
                assert ints.tolist() == list(row(k)[0]) and np.all(floats == k)
            if not writer.is_alive() and len(got) + lost >= 20_000:
                break
            time.sleep(0.0005)
        writer.join()
        assert got == sorted(got) and len(set(got)) == len(got)
        assert len(got) + lost == 20_000 and len(got) > 1000
    finally:
        ring.close()
