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
    inputs_from_records,
)
from planner.arm_geometry import coil_tool, ur_capsules
from planner.distance import ArmCollisionModel, nearest
from planner.kinematics import ArmKinematics


def records(k: float) -> list[ObstacleRecord]:
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return [
        ObstacleRecord("BOX", False, False, False, np.array([0.1, 0.4, 0.3]) + k, rot,
                       np.array([0.08, 0.03, 0.15]), np.array([0.0, 0.1, 0.0]) * k),
        ObstacleRecord("HAND", True, True, k > 2, np.array([0.3, -0.2, 0.4]), np.eye(3),
                       np.array([0.1, 0.0, 0.0]), np.array([k, 0.0, 0.0])),
    ]


def arm_model(q: np.ndarray) -> tuple[ArmKinematics, ArmCollisionModel]:
    base = np.eye(4)
    base[0, 3] = -0.65
    tool = np.eye(4)
    tool[2, 3] = 0.18
    kin = ArmKinematics("ur10", base, tool, np.full(6, -2 * np.pi), np.full(6, 2 * np.pi))
    flange = kin.model.frames[kin.model.getFrameId("flange")].placement.homogeneous
    model = ArmCollisionModel(ur_capsules("ur10"), coil_tool(0.06, 0.18), flange)
    kin.update(q)
    model.place(kin, time.monotonic_ns())
    return kin, model


def test_world_round_trip_matches_the_in_process_inputs() -> None:
    writer = WorldWriter()
    reader = WorldReader(writer.name)
    try:
        expected, expected_lost = inputs_from_records(records(3.0))
        writer.write(records(3.0), 123_456_789_012_345)
        got, lost, stamp = reader.read()
        assert stamp == 123_456_789_012_345
        assert lost == expected_lost == {"BOX": False, "HAND": True}
        assert [o.name for o in got] == ["BOX", "HAND"]
        _, model = arm_model(np.array([3.1416, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]))
        for a, b in zip(got, expected, strict=True):
            assert (a.is_hand, a.group) == (b.is_hand, b.group)
            np.testing.assert_allclose(a.centroid, b.centroid)
            np.testing.assert_allclose(a.velocity, b.velocity)
            assert a.z_max == pytest.approx(b.z_max)
            assert a.bound_radius == pytest.approx(b.bound_radius)
            for part in model.parts:  # the same geometry where it matters: the distances to the arm
                assert nearest(part, a.geometry, a.name).distance == pytest.approx(
                    nearest(part, b.geometry, b.name).distance, abs=1e-9)
        np.testing.assert_allclose(got.centers, expected.centers)
    finally:
        reader.close()
        writer.close()


def test_world_reader_rebuilds_only_what_changed() -> None:
    writer = WorldWriter()
    reader = WorldReader(writer.name)
    try:
        writer.write(records(1.0), 1)
        first, _, _ = reader.read()
        assert reader.read()[0] is first  # no new generation: the same set, nothing rebuilt
        writer.write(records(1.0), 2)
        second, _, stamp = reader.read()
        assert stamp == 2 and second is not first
        assert second.by_name["BOX"] is first.by_name["BOX"]  # unchanged record, the same input
        writer.write(records(1.0)[:1], 3)  # the hand deleted: the names change
        third, lost, _ = reader.read()
        assert [o.name for o in third] == ["BOX"] and lost == {"BOX": False}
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
            obstacles, lost, stamp = reader.read()
            k = float(stamp)
            if stamp == 0:
                continue
            box, hand = obstacles.by_name["BOX"], obstacles.by_name["HAND"]
            # every field of one snapshot comes from the same write k
            np.testing.assert_array_equal(box.centroid, np.array([0.1, 0.4, 0.3]) + k)
            np.testing.assert_array_equal(box.velocity, np.array([0.0, 0.1, 0.0]) * k)
            np.testing.assert_array_equal(hand.velocity, [k, 0.0, 0.0])
            assert lost["HAND"] == (k > 2)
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


def _write_arm_fast(name: str, seconds: float) -> None:
    """Another process publishing an arm whose every number is the write's count."""
    _, model = arm_model(np.zeros(6))
    writer = ArmGeometryWriter(len(model.parts), name=name, create=False)
    end = time.monotonic() + seconds
    k = 0
    while time.monotonic() < end:
        k += 1
        model.placements[:, :3, :3] = np.eye(3) * k  # what place() leaves for the writer
        model.placements[:, :3, 3] = float(k)
        model.velocities = np.full((len(model.parts), 3), float(k))
        writer.write(model, honours_rows=bool(k % 2), stamp_ns=k)
        time.sleep(0)
    writer.close()


def test_arm_geometry_round_trip_and_no_torn_read() -> None:
    q = np.array([3.1416, -1.2, 1.4, -1.5708, -1.5708, 0.3])
    kin, model = arm_model(q)
    kin.update(q + 0.01)
    model.place(kin, time.monotonic_ns() + 2_000_000)
    _, replica = arm_model(np.zeros(6))
    writer = ArmGeometryWriter(len(model.parts))
    reader = ArmGeometryReader(writer.name, replica)
    try:
        assert reader.read() is False  # nothing placed yet
        writer.write(model, honours_rows=True, stamp_ns=42)
        assert reader.read() is True and reader.honours_rows and reader.stamp_ns == 42
        for a, b in zip(replica.parts, model.parts, strict=True):
            np.testing.assert_allclose(a.pose.homogeneous, b.pose.homogeneous, atol=1e-12)
        np.testing.assert_allclose(replica.velocities, model.velocities)
        assert np.abs(replica.velocities).max() > 0  # the writer's model did move
        centers = replica.centers
        assert reader.read() is True and replica.centers is centers  # unchanged: not replaced
    finally:
        reader.close()
        writer.close()

    _, other = arm_model(np.zeros(6))
    owner = ArmGeometryWriter(len(other.parts))
    reader = ArmGeometryReader(owner.name, other)
    process = multiprocessing.get_context("spawn").Process(target=_write_arm_fast, args=(owner.name, 1.5))
    process.start()
    try:
        consistent = 0
        deadline = time.monotonic() + 20.0
        while process.is_alive() and time.monotonic() < deadline:
            if not reader.read():
                continue
            k = float(reader.stamp_ns)
            for part in other.parts:
                np.testing.assert_array_equal(part.pose.translation, [k, k, k])
                np.testing.assert_array_equal(part.pose.rotation, np.eye(3) * k)
            np.testing.assert_array_equal(other.velocities, k)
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
    from armm_server.services.rerun import world_obstacles
    from armm_server.tracking import BodyState, WorldModel

    def body(name: str, at: list[float]) -> BodyState:
        return BodyState(name, np.array(at), np.eye(3), True, False, np.zeros(3), _time.monotonic_ns(), 0.0)

    world = WorldModel(_time.monotonic_ns(), 1, 0.0, {"MOCKUP": body("MOCKUP", [0.26, 0.1, 0.37]),
                                                      "BOX": body("BOX", [-0.3, 0.2, 0.2])})
    registry = ObjectRegistry("HAND")
    registry.register("MOCKUP", "MOCKUP", np.array([0.02, 0.2, 0.12]), True, world, carried_by="ur5")
    registry.register("BOX", "BOX", np.array([0.1, 0.1, 0.1]), False, world)
    assert [o.name for o in registry.inputs(world, "ur10")[0]] == ["MOCKUP", "BOX"]
    ur5, lost = registry.inputs(world, "ur5")
    assert [o.name for o in ur5] == ["BOX"] and lost == {"BOX": False}
    assert registry.inputs(world, "ur5")[0] is ur5  # kept for the frame, not rebuilt each cycle
    records = registry.records(world)
    assert [r.carried_by for r in records] == ["ur5", None]
    writer = WorldWriter()
    readers = {arm: WorldReader(writer.name, arm=arm) for arm in ("ur10", "ur5")}
    try:
        writer.write(records, 5)
        assert [o.name for o in readers["ur10"].read()[0]] == ["MOCKUP", "BOX"]
        assert [o.name for o in readers["ur5"].read()[0]] == ["BOX"]
        assert readers["ur5"].read()[1] == {"BOX": False}
        writer.write(records[1:], 6)  # the mockup deregistered: nothing left out any more
        assert [o.name for o in readers["ur5"].read()[0]] == ["BOX"]
    finally:
        for reader in readers.values():
            reader.close()
        writer.close()
    payload = planner_world_payload((5, records))
    assert [o.name for o in world_obstacles(payload, "ur5")[1]] == ["BOX"]
    assert [o.name for o in world_obstacles(payload, "ur10")[1]] == ["MOCKUP", "BOX"]
