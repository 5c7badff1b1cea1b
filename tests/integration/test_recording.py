"""Recording the daemon with its simulated room to MCAP, read back with the mcap package and
Foxglove's messages decoded by Google's protobuf runtime from the schemas in the file."""

from __future__ import annotations

import asyncio
import json

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from armm_server.config import ArmmConfig
from tests.conftest import client_for, served_daemon, until

DOWN = [3.14159265, 0, 0]


def protobuf_class(schema):
    """The message class of a protobuf schema recorded in MCAP (a FileDescriptorSet)."""
    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for proto in files.file:
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def read_all(path):
    out: dict[str, list] = {}
    schemas = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages():
            schemas[channel.topic] = (schema, channel)
            out.setdefault(channel.topic, []).append(message)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    return out, schemas, summary, metadata, attachments


async def test_a_recording_keeps_every_cycle_frame_event_and_command_and_opens_as_foxglove_expects(
        config: ArmmConfig) -> None:
    async with served_daemon(config) as (address, daemon):
        system = daemon.system
        await until(lambda: all(a.link()["state"] == "connected" for a in system.arms.values()), 15.0)
        async with client_for(address, config) as client:
            assert (await client.post("/api/v1/control")).status_code == 200
            started = await client.post("/api/v1/recordings", json={"name": "run-1"})
            assert started.status_code == 201, started.text
            assert started.json()["running"] and started.json()["topics"] == [
                "arms", "catheter", "commands", "events", "scene", "tracker"]
            again = await client.post("/api/v1/recordings", json={"name": "run-2"})
            assert again.status_code == 409 and "run-1" in again.json()["detail"]
            moved = await client.post("/api/v1/arms/ur10/target", json={"position_mm": [-300, 280, 420],
                                                                         "rotvec_rad": DOWN})
            assert moved.status_code == 202
            refused = await client.post("/api/v1/arms/ur5/target", json={"position_mm": [5000, 0, 0],
                                                                          "rotvec_rad": DOWN})
            assert refused.status_code == 422
            made = await client.post("/api/v1/objects", json={"label": "TRAY", "body": "UR5", "kind": "static",
                                                               "dims_mm": [100, 100, 100]})
            assert made.status_code == 201, made.text
            await until(lambda: str(system.arms["ur10"].state) in ("moving", "reached"), 5.0)
            await asyncio.sleep(2.0)
            live = (await client.get("/api/v1/recordings/run-1")).json()
            assert live["running"] and live["messages"] > 0
            stopped = await client.delete("/api/v1/recordings/run-1")
            assert stopped.status_code == 200, stopped.text
            done = stopped.json()
            assert not done["running"] and done["dropped"] == 0 and done["error"] is None
            assert (await client.delete("/api/v1/recordings/run-1")).status_code == 409  # not running
            assert (await client.delete("/api/v1/recordings/nothing")).status_code == 404
            listed = (await client.get("/api/v1/recordings")).json()
            assert [r["name"] for r in listed] == ["run-1"] and listed[0]["messages"] == done["messages"]
            assert listed[0]["bytes"] == done["bytes"] > 0 and listed[0]["duration_s"] > 2.0
    messages, schemas, summary, metadata, attachments = read_all(done["files"][0]["path"])
    assert {"/tracker/frames", "/world", "/tf", "/scene", "/arms/ur10/cycles", "/arms/ur5/cycles", "/catheter",
            "/events", "/commands"} <= set(messages)
    assert summary.statistics.message_count == done["messages"]
    # every control cycle of each arm, in order, none missing (the loop's own cycle count)
    for arm in ("ur10", "ur5"):
        cycles = [json.loads(m.data) for m in messages[f"/arms/{arm}/cycles"]]
        numbers = np.array([c["cycle"] for c in cycles])
        assert len(cycles) > 500 and np.all(np.diff(numbers) == 1), np.unique(np.diff(numbers))
        assert np.all(np.diff([c["arrival_ns"] for c in cycles]) > 0)
        assert len(cycles[-1]["q_rad"]) == 6 and len(cycles[-1]["qd_cmd_rad_s"]) == 6
    moving = [json.loads(m.data) for m in messages["/arms/ur10/cycles"]]
    planned = [c for c in moving if c["tracking"]]
    assert planned and planned[0]["v_a_m_s"] is not None and planned[0]["state"] in ("moving", "reached")
    assert any(np.linalg.norm(c["qd_cmd_rad_s"]) > 0.01 for c in planned)  # it moved
    # every tracker frame once, in {O}; /world in {G}
    frames = [json.loads(m.data) for m in messages["/tracker/frames"]]
    assert len(frames) > 100 and len({f["frame_number"] for f in frames}) == len(frames)
    assert {b["name"] for b in frames[-1]["bodies"]} >= {"UR10", "UR5"}
    # Foxglove's well-known messages, decoded from the schemas the file carries
    schema, channel = schemas["/tf"]
    assert schema.name == "foxglove.FrameTransforms" and channel.message_encoding == "protobuf"
    tf = protobuf_class(schema).FromString(messages["/tf"][-1].data)
    children = {t.child_frame_id: t for t in tf.transforms}
    assert {"UR10", "UR5", "ur10/tcp", "ur5/tcp"} <= set(children) and tf.transforms[0].parent_frame_id == "world"
    world = json.loads(messages["/world"][-1].data)
    ur5 = next(b for b in world["bodies"] if b["name"] == "UR5")
    t = children["UR5"].translation
    assert max(abs(t.x - ur5["position_m"][0]), abs(t.y - ur5["position_m"][1]), abs(t.z - ur5["position_m"][2])) < 0.01
    schema, _ = schemas["/scene"]
    scene = protobuf_class(schema).FromString(messages["/scene"][-1].data)
    ids = {e.id for e in scene.entities}
    assert {"arm/ur10", "arm/ur5", "object/TRAY"} <= ids
    arm = next(e for e in scene.entities if e.id == "arm/ur10")
    assert len(arm.cylinders) >= 6 and arm.frame_id == "world"
    # the API's commands and the events, as they happened
    commands = [json.loads(m.data) for m in messages["/commands"]]
    assert any(c["route"] == "/api/v1/arms/ur10/target" and c["status"] == 202 for c in commands)
    assert any(c["route"] == "/api/v1/arms/ur5/target" and c["status"] == 422 for c in commands)
    events = [json.loads(m.data) for m in messages["/events"]]
    assert any("ur10" in e["message"] and "moving" in e["message"] for e in events)
    # what the file says of itself: the configuration, the registration in force, the camera rig
    assert ArmmConfig.model_validate_json(attachments["config.json"]).arms.keys() == config.arms.keys()
    assert json.loads(attachments["camera_rig.json"]) == []  # the suites' tracker has no cameras
    assert np.array(json.loads(metadata["armm.registration"]["T_O_G"])).shape == (4, 4)
    assert metadata["armm.recording"]["name"] == "run-1"


async def test_recording_refusals_name_the_field(config: ArmmConfig) -> None:
    async with served_daemon(config) as (address, _daemon), client_for(address, config) as client:
        bad = await client.post("/api/v1/recordings", json={"name": "../etc"})
        assert bad.status_code == 422 and bad.json()["field"] == "name"
        bad = await client.post("/api/v1/recordings", json={"name": "x", "topics": ["video"]})
        assert bad.status_code == 422 and bad.json()["field"] == "topics" and "video" in bad.json()["detail"]
        assert (await client.get("/api/v1/recordings/none")).status_code == 404
        assert (await client.get("/api/v1/recordings")).json() == []


async def test_a_recorded_tracker_replays_into_a_daemon(config: ArmmConfig,
                                                                                tmp_path) -> None:
    """A moving body recorded, then a daemon whose tracker is that recording: the body moves
    where it was recorded."""
    from tests.conftest import config_with

    async with served_daemon(config) as (address, daemon), client_for(address, config) as client:
        body = {"name": "OBS", "position_mm": [0, 400, 300],
                "motion": {"kind": "sine", "axis": [1, 0, 0], "amplitude_mm": 50, "period_s": 2}}
        assert (await client.post("/api/v1/sim/bodies", json=body)).status_code == 201
        await until(lambda: "OBS" in daemon.system.tracking.world.value.bodies, 10.0)
        started = await client.post("/api/v1/recordings", json={"name": "obs", "topics": ["tracker"]})
        assert started.status_code == 201
        await asyncio.sleep(2.0)
        done = (await client.delete("/api/v1/recordings/obs")).json()
    path = done["files"][0]["path"]
    messages, *_ = read_all(path)
    assert set(messages) == {"/tracker/frames", "/world", "/tf"}  # the tracker's topics only
    recorded = [json.loads(m.data) for m in messages["/tracker/frames"]]
    xs = [next(b for b in f["bodies"] if b["name"] == "OBS")["position_m"][0] for f in recorded
          if any(b["name"] == "OBS" for b in f["bodies"])]
    assert max(xs) - min(xs) > 0.05  # it moved while it was recorded

    # played in a loop (a daemon starts slower than a 2 s recording plays at ×2 on a loaded host);
    # the end of a recording without the loop: tests/unit/test_replay.py
    replay = config_with(tracking={"driver": {"kind": "replay", "file": path, "speed": 2.0, "loop": True}},
                         simulation={"tracker": None})
    async with served_daemon(replay) as (_address, daemon):
        tracking, tracker = daemon.system.tracking, daemon.system.tracker
        await until(lambda: "OBS" in tracking.world.value.bodies, 10.0)
        seen: list[float] = []
        deadline = asyncio.get_running_loop().time() + 2.0
        while asyncio.get_running_loop().time() < deadline:
            world = tracking.world.value
            if "OBS" in world.bodies and world.bodies["OBS"].valid:
                seen.append(float(world.bodies["OBS"].position[0]))
            await asyncio.sleep(0.01)
        assert tracker.link.state == "connected" and tracker.passes >= 1
        assert tracker.played >= len(recorded) // 2
        assert min(seen) >= min(xs) - 1e-6 and max(seen) <= max(xs) + 1e-6 and max(seen) - min(seen) > 0.04
