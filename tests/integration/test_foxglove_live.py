"""Foxglove live: the daemon's topics over the Foxglove WebSocket protocol, read by a client that
speaks the protocol itself (websockets: the JSON control messages, the binary message frames),
decoding Foxglove's messages with Google's protobuf runtime from the schemas advertised."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import time
from collections.abc import Callable

import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from armm_server.config import FoxgloveConfig
from armm_server.events import EventLog
from armm_server.services.foxglove_live import FoxgloveLive
from armm_server.services.recording_topics import EVENTS
from tests.conftest import config_with, lifespan_daemon, until
from tests.integration.test_api import DOWN

SUBPROTOCOL = "foxglove.sdk.v1"  # the SDK's name for the Foxglove WebSocket protocol (= foxglove.websocket.v1)
MESSAGE_DATA = 0x01


def protobuf_class(schema_name: str, schema_b64: str):
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for proto in files.file:
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class FoxgloveClient:
    """The client side of the protocol, as Foxglove's app speaks it."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.server_info: dict = {}
        self.channels: dict[str, dict] = {}
        self._subscription_topic: dict[int, str] = {}
        self._next_id = 1

    async def handshake(self, topics_expected: int) -> None:
        while len(self.channels) < topics_expected or not self.server_info:
            message = json.loads(await asyncio.wait_for(self.ws.recv(), 10))
            if message["op"] == "serverInfo":
                self.server_info = message
            elif message["op"] == "advertise":
                for channel in message["channels"]:
                    self.channels[channel["topic"]] = channel

    async def subscribe(self, *topics: str) -> dict[str, int]:
        ids = {}
        for topic in topics:
            ids[topic] = self._next_id
            self._subscription_topic[self._next_id] = topic
            self._next_id += 1
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": ids[t], "channelId": self.channels[t]["id"]} for t in topics]}))
        return ids

    async def unsubscribe(self, *ids: int) -> None:
        await self.ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": list(ids)}))

    async def messages(self, seconds: float, enough: Callable[[dict], bool] | None = None,
                       most_s: float = 30.0) -> dict[str, list[tuple[int, bytes]]]:
        """(log time ns, payload) per topic, for ``seconds`` — and on, up to ``most_s``, until
        ``enough(out)`` (what a test counts is then the stream's, not how busy the host was)."""
        out: dict[str, list[tuple[int, bytes]]] = {}
        started = time.monotonic()
        while (left := started + (most_s if enough is not None and not enough(out) else seconds)
               - time.monotonic()) > 0:
            try:
                frame = await asyncio.wait_for(self.ws.recv(), left)
            except TimeoutError:
                break
            if isinstance(frame, str) or frame[0] != MESSAGE_DATA:
                continue
            subscription, log_time = struct.unpack_from("<IQ", frame, 1)
            topic = self._subscription_topic.get(subscription)
            if topic is not None:
                out.setdefault(topic, []).append((log_time, bytes(frame[13:])))
        return out


async def test_a_client_speaking_the_protocol_sees_every_topic_live_and_costs_nothing_unsubscribed() -> None:
    config = config_with(foxglove={"enabled": True, "port": 0})
    async with lifespan_daemon(config) as (client, daemon):
        system, live = daemon.system, daemon.foxglove
        assert live is not None
        await until(lambda: live.port != 0, 15.0)
        await until(lambda: all(a.link()["state"] == "connected" for a in system.arms.values()), 15.0)
        rings = system.blocks.cycles
        assert not any(r.enabled for r in rings.values())  # nobody watching: the loops append nothing
        async with websockets.connect(f"ws://127.0.0.1:{live.port}", subprotocols=[SUBPROTOCOL],
                                      max_size=None) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            fox = FoxgloveClient(ws)
            expected = {"/tracker/frames", "/world", "/tf", "/arms/ur10/cycles", "/arms/ur5/cycles",
                        "/planner/world", "/scene", "/catheter", "/events"}
            await fox.handshake(len(expected))
            assert set(fox.channels) == expected  # the API's commands are not served unless configured
            assert fox.server_info["name"] == "armm"
            tf_channel = fox.channels["/tf"]
            assert tf_channel["encoding"] == "protobuf" and tf_channel["schemaName"] == "foxglove.FrameTransforms"
            assert fox.channels["/arms/ur10/cycles"]["encoding"] == "json"
            await fox.subscribe("/arms/ur10/cycles", "/tf", "/scene", "/events", "/catheter")
            await until(lambda: rings["ur10"].enabled, 5.0)
            assert not rings["ur5"].enabled  # only what a client takes
            moved = await client.post("/api/v1/arms/ur10/target", json={"position_mm": [-300, 280, 420],
                                                                         "rotvec_rad": DOWN})
            assert moved.status_code == 202
            got = await fox.messages(2.0, lambda out: len(out.get("/arms/ur10/cycles", ())) > 300
                                     and len(out.get("/tf", ())) > 100)
            now_ns = time.time_ns()
            cycles = [json.loads(p) for _, p in got["/arms/ur10/cycles"]]
            assert len(cycles) > 300, len(cycles)
            numbers = [c["cycle"] for c in cycles]
            assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))  # every cycle, in order
            assert any(c["state"] == "moving" for c in cycles)
            log_times = [t for t, _ in got["/arms/ur10/cycles"]]
            assert all(0 < now_ns - t < 10e9 for t in log_times)  # wall-clock ns, as in a recording
            FrameTransforms = protobuf_class("foxglove.FrameTransforms", tf_channel["schema"])
            tf = FrameTransforms.FromString(got["/tf"][-1][1])
            assert {"UR10", "ur10/tcp", "ur5/tcp"} <= {t.child_frame_id for t in tf.transforms}
            assert len(got["/tf"]) > 100  # at the tracker's rate
            SceneUpdate = protobuf_class("foxglove.SceneUpdate", fox.channels["/scene"]["schema"])
            scene = SceneUpdate.FromString(got["/scene"][-1][1])
            assert {"arm/ur10", "arm/ur5"} <= {e.id for e in scene.entities}
            events = [json.loads(p) for _, p in got["/events"]]
            assert any("ur10" in e["message"] and "moving" in e["message"] for e in events)
            assert got["/catheter"] and "state" in json.loads(got["/catheter"][-1][1])
            # unsubscribed from the cycles: the loop stops appending them
            await fox.unsubscribe(1)
            await until(lambda: not rings["ur10"].enabled, 5.0)
            assert "/arms/ur10/cycles" not in live.status()["subscribed"]
        await until(lambda: live.status()["clients"] == 0, 5.0)  # a client gone unsubscribes everything
        assert live.dropped == 0


async def test_an_address_in_use_is_an_error_event_not_a_crash() -> None:
    events = EventLog()
    first = FoxgloveLive(FoxgloveConfig(enabled=True, port=0), [EVENTS], events)
    first.start()
    try:
        second = FoxgloveLive(FoxgloveConfig(enabled=True, port=first.port), [EVENTS], events)
        task = asyncio.create_task(second.run())
        await asyncio.wait_for(task, 10)  # it gives up at once, and says why
        failed = [e for e in events.recent(50) if e.source == "foxglove" and e.level == "error"]
        assert failed and f":{first.port}" in failed[0].message
    finally:
        await first.stop()


@pytest.mark.parametrize("topics", [[], ["nonsense"]])
def test_the_topics_are_validated(topics: list[str]) -> None:
    with pytest.raises(ValueError, match="topics"):
        FoxgloveConfig(enabled=True, topics=topics)
