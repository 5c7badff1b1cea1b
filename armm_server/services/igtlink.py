"""OpenIGTLink: the room's poses for 3D Slicer (OpenIGTLinkIF), as PLUS serves a tracker's.

The daemon listens (default port 18944) and every client gets, for each tracker frame, one
TRANSFORM per body seen in it, per arm's TCP and for the catheter tip while a deflection plan
predicts it, all in {G} in millimetres (Slicer's unit), named as PLUS names them:
``<Tool>To<Reference>`` (``UR10ToReference``, ``UR10TcpToReference``, ``CathTipToReference``),
at most 20 characters (the header's field). A body the tracker does not see this frame is not
sent (PLUS sends only valid transforms by default, and Slicer keeps the last one it had). A
STRING named ``ArmmState`` carries the state (estop, each arm's state and reason, the catheter's)
as JSON at ``openigtlink.state_rate_hz`` and whenever it changes.

The messages are pyigtl's (its ``pack()``: header, CRC-64, body); its server is not used: it
installs SIGTERM/SIGINT handlers (the daemon has its own) and polls sockets from threads. This
server is an ``asyncio`` one on the daemon's loop, built once per frame and written to every
client without waiting: a client that falls ``max_queued_bytes`` behind misses frames (counted,
an event once) instead of slowing the others or the loop. What a client sends is read and
dropped (Slicer sends nothing a tracker server must answer).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pyigtl

from drivers.latest import Latest
from planner.se3 import make_transform

if TYPE_CHECKING:
    from ..arms.handle import ArmHandle
    from ..config import OpenIGTLinkConfig
    from ..events import EventLog
    from ..tracking import WorldModel

COMPONENT = "openigtlink"
NAME_LIMIT = 20  # characters of an OpenIGTLink device name


def device_name(tool: str, reference: str, taken: Mapping[str, str] | None = None) -> str:
    """``<Tool>To<Reference>`` in at most 20 characters: the tool's name (letters and digits
    only) shortened as needed; a shortened name already taken by another tool ends in a digit."""
    suffix = f"To{reference}"
    clean = "".join(ch for ch in tool if ch.isalnum()) or "Tool"
    name = clean[: NAME_LIMIT - len(suffix)] + suffix
    if taken is not None and taken.get(name, tool) != tool:
        stem = clean[: NAME_LIMIT - len(suffix) - 1]
        for digit in "123456789":
            candidate = f"{stem}{digit}{suffix}"
            if taken.get(candidate, tool) == tool:
                return candidate
    return name


@dataclass
class _Client:
    writer: asyncio.StreamWriter
    peer: str
    sent: int = 0
    dropped: int = 0
    told_dropped: bool = False


@dataclass
class IGTLinkStats:
    frames: int = 0
    messages: int = 0
    clients_served: int = 0
    dropped: int = 0
    names: dict[str, str] = field(default_factory=dict)  # device name → what it is


class OpenIGTLinkServer:
    """Given the tracked world, the arms, the catheter tip's pose (4×4 in {G}, m, or None) and the
    state to send; ``run()`` serves until cancelled."""

    def __init__(self, config: OpenIGTLinkConfig, *, world: Latest[WorldModel], arms: Mapping[str, ArmHandle],
                 catheter_tip: Callable[[], np.ndarray | None], state: Callable[[], dict], events: EventLog) -> None:
        self.config = config
        self.world = world
        self.arms = arms
        self.catheter_tip = catheter_tip
        self.state = state
        self.events = events
        self.clients: dict[int, _Client] = {}
        self.stats = IGTLinkStats()
        self.port: int | None = None
        self._names: dict[str, str] = {}  # tool → device name, stable for the daemon's life
        self._last_state: str | None = None
        self._state_due = 0.0

    def status(self) -> dict:
        return {"enabled": True, "host": self.config.host, "port": self.port, "clients": len(self.clients),
                "frames": self.stats.frames, "messages": self.stats.messages, "dropped": self.stats.dropped,
                "devices": dict(self.stats.names)}

    def _name(self, tool: str, what: str) -> str:
        name = self._names.get(tool)
        if name is None:
            name = device_name(tool, self.config.reference, {v: k for k, v in self._names.items()})
            self._names[tool] = name
            self.stats.names[name] = what
        return name

    # ---- serving --------------------------------------------------------------------------------

    async def run(self) -> None:
        cfg = self.config
        try:
            server = await asyncio.start_server(self._serve_client, cfg.host, cfg.port)
        except OSError as error:
            self.events.emit(COMPONENT, "link", f"OpenIGTLink not served: cannot listen on {cfg.host}:{cfg.port} "
                             f"({error})", logging.ERROR)
            return
        self.port = server.sockets[0].getsockname()[1]
        self.events.emit(COMPONENT, "link", f"OpenIGTLink served on {cfg.host}:{self.port}")
        try:
            async with server:
                await self._broadcast()
        finally:
            for client in list(self.clients.values()):
                client.writer.close()
            self.clients.clear()

    async def _serve_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = "{}:{}".format(*writer.get_extra_info("peername")[:2])
        if len(self.clients) >= self.config.max_clients:
            self.events.emit(COMPONENT, "refusal", f"OpenIGTLink client {peer} refused: "
                             f"{self.config.max_clients} clients already", logging.WARNING)
            writer.close()
            return
        key = id(writer)
        self.clients[key] = _Client(writer, peer)
        self.stats.clients_served += 1
        self._last_state = None  # the newcomer gets the state at once
        self.events.emit(COMPONENT, "link", f"OpenIGTLink client {peer} connected")
        try:
            while await reader.read(65536):  # what a client sends is not for us: read and dropped
                pass
        except (ConnectionError, OSError):
            pass
        finally:
            client = self.clients.pop(key, None)
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()
            missed = f", {client.dropped} frames missed" if client and client.dropped else ""
            self.events.emit(COMPONENT, "link", f"OpenIGTLink client {peer} disconnected{missed}")

    async def _broadcast(self) -> None:
        version = self.world.version
        while True:
            version, world = await self.world.wait_newer(version)
            if not self.clients:
                continue
            data = self.frame(world)
            self.stats.frames += 1
            for client in list(self.clients.values()):
                self._send(client, data)

    def _send(self, client: _Client, data: bytes) -> None:
        transport = client.writer.transport
        if transport.is_closing():
            return
        if transport.get_write_buffer_size() > self.config.max_queued_bytes:
            client.dropped += 1
            self.stats.dropped += 1
            if not client.told_dropped:
                client.told_dropped = True
                self.events.emit(COMPONENT, "dropped", f"OpenIGTLink client {client.peer} is too slow: frames "
                                 "are skipped until it catches up", logging.WARNING)
            return
        client.told_dropped = False
        client.writer.write(data)
        client.sent += 1

    # ---- one frame's messages ---------------------------------------------------------------------

    def frame(self, world: WorldModel) -> bytes:
        """The messages for one tracker frame, packed: its bodies seen, the arms' TCPs, the tip,
        and the state when due or changed."""
        stamp = time.time() - max(0.0, (time.monotonic_ns() - world.stamp_ns) / 1e9)  # the frame's arrival
        packets: list[bytes] = []

        def add(tool: str, what: str, T: np.ndarray) -> None:
            if np.all(np.isfinite(T)):
                message = pyigtl.TransformMessage(T, timestamp=stamp, device_name=self._name(tool, what))
                packets.append(message.pack())

        for name, body in world.bodies.items():
            if body.valid:
                add(name, f"tracked body {name}", make_transform(body.position * 1e3, body.rotation))
        for name, arm in self.arms.items():
            if arm.sample is not None:
                tcp = arm.kin.tcp_pose()
                add(f"{name.upper()}Tcp", f"{name}'s TCP", make_transform(tcp[:3, 3] * 1e3, tcp[:3, :3]))
        tip = self.catheter_tip()
        if tip is not None:
            add("CathTip", "the catheter tip (predicted)", make_transform(tip[:3, 3] * 1e3, tip[:3, :3]))
        state = self._state_message(stamp)
        if state is not None:
            packets.append(state)
        self.stats.messages += len(packets)
        return b"".join(packets)

    def _state_message(self, stamp: float) -> bytes | None:
        text = json.dumps(self.state(), separators=(",", ":"), sort_keys=True)
        now = time.monotonic()
        if text == self._last_state and now < self._state_due:
            return None
        self._last_state = text
        self._state_due = now + 1.0 / self.config.state_rate_hz
        return pyigtl.StringMessage(text, timestamp=stamp, device_name="ArmmState").pack()

