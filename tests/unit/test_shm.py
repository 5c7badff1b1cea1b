"""The shared world and arm-geometry blocks: round trips against the daemon's own inputs, and no
torn snapshot while another process writes as fast as it can."""

from __future__ import annotations

import multiprocessing
import time

import numpy as np
import pytest

from armm_server.arms.shm import (
    ArmGeometryReader,
    ArmGeometryWriter,
    ObstacleRecord,
    WorldReader,
    WorldWriter,
    rows_from_records,
)
from planner.cycle import BOUND, CENTER, HAND, KEY, LOST, VELOCITY, Z_MAX, PythonCycle


def records(k: float) -> list[ObstacleRecord]:
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return [
        ObstacleRecord("BOX", False, False, False, np.array([0.1, 0.4, 0.3]) + k, rot,
                       np.array([0.08, 0.03, 0.15]), np.array([0.0, 0.1, 0.0]) * k),
        ObstacleRecord("HAND", True, True, k > 2, np.array([0.3, -0.2, 0.4]), np.eye(3),
                       np.array([0.1, 0.0, 0.0]), np.array([k, 0.0, 0.0])),
    ]


def test_world_round_trip_is_the_in_process_rows() -> None:
    writer = WorldWriter()
    reader = WorldReader(writer.name)
    try:
        expected, names = rows_from_records(records(3.0))
        writer.write(records(3.0), 123_456_789_012_345)
        got, got_names, stamp = reader.read()
        assert stamp == 123_456_789_012_345
        assert got_names == names == ("BOX", "HAND")
        np.testing.assert_array_equal(got, expected)
        assert got[:, LOST].tolist() == [0.0, 1.0] and got[:, HAND].tolist() == [0.0, 1.0]
        assert got[:, KEY].tolist() == [0.0, 1.0]  # each its own turn memory
        # the box's top from its turned axes, the hand's from its sphere
        assert got[0, Z_MAX] == pytest.approx(3.3 + 0.15) and got[1, Z_MAX] == pytest.approx(0.5)
        assert got[0, BOUND] == pytest.approx(np.linalg.norm([0.08, 0.03, 0.15]))
    finally:
        reader.close()
        writer.close()


def test_world_reader_copies_only_when_the_world_changed() -> None:
    writer = WorldWriter()
    reader = WorldReader(writer.name)
    try:
        writer.write(records(1.0), 1)
        first, _, _ = reader.read()
        assert reader.read()[0] is first  # no new generation: the same rows, nothing copied
        writer.write(records(1.0), 2)
        second, _, stamp = reader.read()
        assert stamp == 2 and second is not first
        writer.write(records(1.0)[:1], 3)  # the hand deleted: the names change
        third, names, _ = reader.read()
        assert names == ("BOX",) and len(third) == 1
        np.testing.assert_array_equal(first[:1], records(1.0)[0].values()[None, :])  # the old snapshot kept
        writer.write([], 4)
        assert len(reader.read()[0]) == 0
    finally:
        reader.close()
        writer.close()


def test_world_writer_refuses_more_than_it_holds() -> None:
    from armm_server.arms.shm import WorldLayout

    writer = WorldWriter(WorldLayout(capacity=1))
    try:
        with pytest.raises(ValueError, match="holds 1"):
            writer.write(records(0.0), 0)
    finally:
        writer.close()


def _write_world_fast(name: str, seconds: float) -> None:
    """Another process writing the block as fast as it can."""
    writer = WorldWriter(name=name, create=False)
    end = time.monotonic() + seconds
    k = 0
    while time.monotonic() < end:
        k += 1
        writer.write(records(float(k)), k)
        time.sleep(0)  # a few µs between writes, so that reads overlap writes but some get through
    writer.close()


def test_no_torn_world_snapshot_under_concurrent_writes() -> None:
    owner = WorldWriter()
    owner.write(records(0.0), 0)
    reader = WorldReader(owner.name)
    process = multiprocessing.get_context("spawn").Process(target=_write_world_fast, args=(owner.name, 1.5))
    process.start()
    try:
        seen: set[int] = set()
        deadline = time.monotonic() + 20.0
        while process.is_alive() and time.monotonic() < deadline:
            rows, names, stamp = reader.read()
            k = float(stamp)
            if stamp == 0:
                continue
            box, hand = rows[names.index("BOX")], rows[names.index("HAND")]
            # every field of one snapshot comes from the same write k
            np.testing.assert_array_equal(box[CENTER], np.array([0.1, 0.4, 0.3]) + k)
            np.testing.assert_array_equal(box[VELOCITY], np.array([0.0, 0.1, 0.0]) * k)
            np.testing.assert_array_equal(hand[VELOCITY], [k, 0.0, 0.0])
            assert bool(hand[LOST]) == (k > 2)
            seen.add(stamp)
        process.join(10)
        assert process.exitcode == 0
        assert len(seen) > 100  # the reader did read while the writer wrote
        assert reader.torn_retries > 0  # ... and some of its copies overlapped a write (and were thrown away)
    finally:
        if process.is_alive():
            process.kill()
        reader.close()
        owner.close()


PARTS = 9


def _write_arm_fast(name: str, seconds: float) -> None:
    """Another process publishing an arm whose every number is the write's count."""
    writer = ArmGeometryWriter(PARTS, name=name, create=False)
    end = time.monotonic() + seconds
    k = 0
    while time.monotonic() < end:
        k += 1
        placements = np.concatenate([np.tile((np.eye(3) * k).ravel(), (PARTS, 1)), np.full((PARTS, 3), float(k))],
                                    axis=1)
        writer.write(placements, np.full((PARTS, 3), float(k)), honours_rows=bool(k % 2), stamp_ns=k)
        time.sleep(0)
    writer.close()


def ur10_step() -> PythonCycle:
    from armm_server.arm import arm_description
    from armm_server.config import load_config
    from tests.conftest import CONFIG

    config = load_config(CONFIG)
    return PythonCycle(arm_description(config.arms["ur10"], config.planner))


def test_arm_geometry_round_trip_and_no_torn_read() -> None:
    from planner.cycle import PLACE, CycleInput

    q = np.array([3.1416, -1.2, 1.4, -1.5708, -1.5708, 0.3])
    placed = ur10_step().step(CycleInput(PLACE, q, np.zeros(6), 0, 0.002, 0.1, 0.002, np.zeros(6), 0.0)).parts
    velocities = np.random.default_rng(1).normal(size=(len(placed), 3))
    writer = ArmGeometryWriter(len(placed))
    reader = ArmGeometryReader(writer.name, len(placed))
    try:
        assert reader.read() is False  # nothing placed yet
        writer.write(placed, velocities, honours_rows=True, stamp_ns=42)
        assert reader.read() is True and reader.honours_rows and reader.stamp_ns == 42
        np.testing.assert_array_equal(reader.values[:, :12], placed)
        np.testing.assert_array_equal(reader.values[:, 12:], velocities)
        values = reader.values
        assert reader.read() is True and reader.values is values  # unchanged: not copied again
    finally:
        reader.close()
        writer.close()

    owner = ArmGeometryWriter(PARTS)
    reader = ArmGeometryReader(owner.name, PARTS)
    process = multiprocessing.get_context("spawn").Process(target=_write_arm_fast, args=(owner.name, 1.5))
    process.start()
    try:
        consistent = 0
        deadline = time.monotonic() + 20.0
        while process.is_alive() and time.monotonic() < deadline:
            if not reader.read():
                continue
            k = float(reader.stamp_ns)
            np.testing.assert_array_equal(reader.values[:, 9:], k)
            np.testing.assert_array_equal(reader.values[:, :9], np.tile((np.eye(3) * k).ravel(), (PARTS, 1)))
            assert reader.honours_rows == bool(int(k) % 2)
            consistent += 1
        process.join(10)
        assert process.exitcode == 0 and consistent > 100
    finally:
        if process.is_alive():
            process.kill()
        reader.close()
        owner.close()


def test_an_object_an_arm_carries_is_left_out_of_that_arm_s_world_only() -> None:
    """A mockup on the UR5's flange: the UR10 avoids it, the UR5 (its carrier) does not — through
    the shared block, the in-process registry and a recording's re-run alike."""
    import time as _time

    from armm_server.objects import ObjectRegistry
    from armm_server.services.recording_topics import planner_world_payload
    from armm_server.services.rerun import world_rows
    from armm_server.tracking import BodyState, WorldModel

    def body(name: str, at: list[float]) -> BodyState:
        return BodyState(name, np.array(at), np.eye(3), True, False, np.zeros(3), _time.monotonic_ns(), 0.0)

    world = WorldModel(_time.monotonic_ns(), 1, 0.0, {"MOCKUP": body("MOCKUP", [0.26, 0.1, 0.37]),
                                                      "BOX": body("BOX", [-0.3, 0.2, 0.2])})
    registry = ObjectRegistry("HAND")
    registry.register("MOCKUP", "MOCKUP", np.array([0.02, 0.2, 0.12]), True, world, carried_by="ur5")
    registry.register("BOX", "BOX", np.array([0.1, 0.1, 0.1]), False, world)
    assert registry.rows(world, "ur10")[1] == ("MOCKUP", "BOX")
    ur5, names = registry.rows(world, "ur5")
    assert names == ("BOX",) and ur5[:, LOST].tolist() == [0.0] and ur5[:, KEY].tolist() == [0.0]
    assert registry.rows(world, "ur5")[0] is ur5  # kept for the frame, not rebuilt each cycle
    records = registry.records(world)
    assert [r.carried_by for r in records] == ["ur5", None]
    writer = WorldWriter()
    readers = {arm: WorldReader(writer.name, arm=arm) for arm in ("ur10", "ur5")}
    try:
        writer.write(records, 5)
        assert readers["ur10"].read()[1] == ("MOCKUP", "BOX")
        got, names, _ = readers["ur5"].read()
        assert names == ("BOX",)
        np.testing.assert_array_equal(got, ur5)  # the in-process rows, through the block
        writer.write(records[1:], 6)  # the mockup deregistered: nothing left out any more
        assert readers["ur5"].read()[1] == ("BOX",)
    finally:
        for reader in readers.values():
            reader.close()
        writer.close()
    payload = planner_world_payload((5, records))
    assert world_rows(payload, "ur5")[2] == ("BOX",)
    assert world_rows(payload, "ur10")[2] == ("MOCKUP", "BOX")
    np.testing.assert_array_equal(world_rows(payload, "ur5")[1], ur5)


def test_a_reader_gives_up_on_a_write_that_never_ends_and_keeps_nothing_of_it() -> None:
    """The seqlock block's reader (drivers/seqlock.py): while a write is open it never copies and,
    past its budget, returns None (counted stale) instead of spinning; once the write ends it gets
    the written value with its generation."""
    from drivers.seqlock import SeqlockBlock

    block = SeqlockBlock(None, 8, create=True)
    try:
        view = np.ndarray((1,), dtype=np.float64, buffer=block.buf)
        copies: list[float] = []

        def copy() -> float:
            copies.append(float(view[0]))
            return float(view[0])

        g = block.begin_write()
        view[0] = 1.5
        assert block.read(copy, budget_ns=2_000_000, yield_after=1) is None
        assert copies == [] and block.stale_reads == 1 and block.torn_retries > 0
        generation = block.end_write(g)
        assert block.read(copy) == (generation, 1.5) and generation % 2 == 0
    finally:
        block.close()
