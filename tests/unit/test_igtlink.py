"""The OpenIGTLink server's messages and names, decoded with pyigtl's own parser; a slow client."""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import time

import numpy as np
import pyigtl

from armm_server.config import OpenIGTLinkConfig
from armm_server.events import EventLog
from armm_server.services.igtlink import OpenIGTLinkServer, device_name
from armm_server.tracking import BodyState, WorldModel
from drivers.latest import Latest
from planner.se3 import rotvec_to_matrix


def decode(data: bytes) -> list[pyigtl.MessageBase]:
    """Split a byte stream into messages, each checked and decoded by pyigtl."""
    out, offset, size = [], 0, pyigtl.MessageBase.IGTL_HEADER_SIZE
    while offset < len(data):
        header = pyigtl.MessageBase.parse_header(data[offset:offset + size])
        body = data[offset + size:offset + size + header["body_size"]]
        message = pyigtl.MessageBase.create_message(header["message_type"])
        message.unpack(header, body)
        out.append(message)
        offset += size + header["body_size"]
    assert offset == len(data)
    return out


def body(name: str, position, valid: bool = True) -> BodyState:
    return BodyState(name, np.array(position, dtype=float), rotvec_to_matrix(np.array([0.1, -0.2, 0.3])), valid,
                     not valid, np.zeros(3), time.monotonic_ns(), 1e-4)


def server(**changes) -> OpenIGTLinkServer:
    return OpenIGTLinkServer(OpenIGTLinkConfig(**changes), world=Latest(), arms={}, catheter_tip=lambda: None,
                             state=lambda: {"estop": False}, events=EventLog())


def test_names_are_plus_style_at_most_20_characters_and_never_shared() -> None:
    assert device_name("UR10", "Reference") == "UR10ToReference"
    assert device_name("probe holder #2", "Reference") == "probeholdToReference"  # 9 + 11 characters
    taken = {"probeholdToReference": "probe holder #2"}
    other = device_name("probe holder #3", "Reference", taken)
    assert other != "probeholdToReference" and len(other) <= 20 and other.endswith("ToReference")
    assert device_name("∅", "Ref") == "ToolToRef"


def test_a_frame_carries_the_bodies_seen_in_mm_and_the_state_when_due() -> None:
    s = server(state_rate_hz=1.0)
    seen, unseen = body("A", [0.1, -0.2, 0.3]), body("B", [0, 0, 0], False)
    world = WorldModel(time.monotonic_ns(), 7, 0.0, {"A": seen, "B": unseen})
    messages = decode(s.frame(world))
    names = [m.device_name for m in messages]
    assert names == ["AToReference", "ArmmState"]  # B is not seen this frame: not sent
    T = messages[0].matrix
    np.testing.assert_allclose(T[:3, 3], [100.0, -200.0, 300.0], atol=1e-4)
    np.testing.assert_allclose(T[:3, :3], world.bodies["A"].rotation, atol=1e-6)
    assert abs(messages[0].timestamp - time.time()) < 1.0
    assert json.loads(messages[1].string) == {"estop": False}
    again = [m.device_name for m in decode(s.frame(world))]
    assert again == ["AToReference"]  # the same state, not yet due again


async def test_a_client_that_does_not_read_misses_frames_and_the_others_do_not_wait() -> None:
    s = server(port=0, max_queued_bytes=4096)
    task = asyncio.create_task(s.run())
    try:
        while s.port is None:
            await asyncio.sleep(0.01)
        stalled = await asyncio.open_connection("127.0.0.1", s.port)  # never reads
        reading_reader, reading_writer = await asyncio.open_connection("127.0.0.1", s.port)
        while len(s.clients) < 2:
            await asyncio.sleep(0.01)
        for sock in (c.writer.get_extra_info("socket") for c in s.clients.values()):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        bodies = {f"B{k}": body(f"B{k}", [0.01 * k, 0, 0]) for k in range(40)}
        received = 0
        for frame in range(400):
            s.world.publish(WorldModel(time.monotonic_ns(), frame, 0.0, bodies))
            await asyncio.sleep(0)
            with contextlib.suppress(TimeoutError):
                received += len(await asyncio.wait_for(reading_reader.read(1 << 20), 0.001))
        assert s.stats.dropped > 0  # the stalled one missed frames …
        assert received > 100 * 40 * 106  # … the reading one kept up
        assert any(e.kind == "dropped" for e in s.events.recent())
        stalled[1].close()
        reading_writer.close()
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
