"""asyncio clients of a UR controller: RTDE (port 30004), the dashboard server (29999) and the
secondary interface (30002) that takes a URScript program.

The RTDE client does the v2 handshake (protocol version, controller version, output recipe at
the controller's rate, input recipes, start) and then reads every data package as it comes: a
client that stops reading gets dropped by the controller. Setup replies are matched to their
request by type; text messages in between are logged, not taken for a reply.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
from collections.abc import Callable

from drivers.ur import rtde

log = logging.getLogger("armm.drivers.ur")


class URConnectionError(ConnectionError):
    """The controller refused, answered nonsense, or did not answer in time."""


async def _close(writer: asyncio.StreamWriter | None) -> None:
    if writer is not None:
        writer.close()
        with contextlib.suppress(Exception):
            await writer.wait_closed()


def _nodelay(writer: asyncio.StreamWriter) -> None:
    sock = writer.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


class RTDEClient:
    def __init__(self, host: str, port: int = 30004, timeout_s: float = 2.0) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._packets = rtde.PacketReader()
        self._queued: list[tuple[int, bytes]] = []
        self.output: rtde.Recipe | None = None
        self.inputs: dict[int, rtde.Recipe] = {}
        self.version: tuple[int, int, int, int] | None = None
        self.messages: list[tuple[str, str, int]] = []  # text messages from the controller

    async def connect(self) -> None:
        try:
            self._reader, self._writer = await asyncio.wait_for(
                asyncio.open_connection(self.host, self.port), self.timeout_s)
        except (OSError, TimeoutError) as exc:
            raise URConnectionError(f"RTDE {self.host}:{self.port}: {exc or type(exc).__name__}") from exc
        _nodelay(self._writer)

    async def close(self, pause_timeout_s: float = 0.2) -> None:
        """Pause the stream, then close: a socket closed with the controller's packages unread
        would be reset, not closed. Call it with no other reader of the stream left."""
        try:
            if self._writer is not None and self.output is not None and not self._writer.is_closing():
                timeout, self.timeout_s = self.timeout_s, pause_timeout_s
                try:
                    with contextlib.suppress(URConnectionError, ConnectionError, rtde.ProtocolError):
                        await self._request(rtde.packet(rtde.CONTROL_PACKAGE_PAUSE), rtde.CONTROL_PACKAGE_PAUSE)
                finally:
                    self.timeout_s = timeout
        finally:  # cancelled or not, the socket is closed
            await _close(self._writer)
            self._writer = self._reader = None

    # ---- setup ---------------------------------------------------------------------------------

    async def handshake(self, outputs: list[str], frequency_hz: float | None, inputs: list[list[str]]) -> None:
        """V2, controller version, one output recipe (at the controller's rate by default), the
        input recipes, start."""
        reply = await self._request(rtde.request_protocol_version(), rtde.REQUEST_PROTOCOL_VERSION)
        if not rtde.parse_accepted(reply):
            raise URConnectionError("controller refused RTDE protocol version 2")
        self.version = rtde.parse_controller_version(
            await self._request(rtde.packet(rtde.GET_URCONTROL_VERSION), rtde.GET_URCONTROL_VERSION))
        if frequency_hz is None:
            frequency_hz = 500.0 if self.version[0] >= 5 else 125.0
        recipe_id, types = rtde.parse_setup_reply(await self._request(
            rtde.setup_outputs(outputs, frequency_hz), rtde.CONTROL_PACKAGE_SETUP_OUTPUTS))
        self.output = self._recipe("output", recipe_id, outputs, types)
        for names in inputs:
            recipe_id, types = rtde.parse_setup_reply(await self._request(
                rtde.setup_inputs(names), rtde.CONTROL_PACKAGE_SETUP_INPUTS))
            self.inputs[recipe_id] = self._recipe("input", recipe_id, names, types)
        if not rtde.parse_accepted(await self._request(rtde.packet(rtde.CONTROL_PACKAGE_START),
                                                       rtde.CONTROL_PACKAGE_START)):
            raise URConnectionError("controller refused to start the RTDE stream")

    @staticmethod
    def _recipe(what: str, recipe_id: int, names: list[str], types: list[str]) -> rtde.Recipe:
        refused = [f"{n}: {t}" for n, t in zip(names, types, strict=False) if t in (rtde.NOT_FOUND, rtde.IN_USE)]
        if refused or recipe_id == 0 or len(types) != len(names):
            raise URConnectionError(f"{what} recipe refused ({', '.join(refused) or 'no recipe id'})")
        return rtde.Recipe(recipe_id, tuple(names), tuple(types))

    async def _request(self, data: bytes, kind: int) -> bytes:
        self._send(data)
        try:
            async with asyncio.timeout(self.timeout_s):
                while True:
                    for reply_kind, payload in await self._read_packets():
                        if reply_kind == kind:
                            return payload
                        if reply_kind == rtde.TEXT_MESSAGE:
                            self._note(payload)
        except TimeoutError:
            raise URConnectionError(f"no reply to RTDE request {chr(kind)!r} within {self.timeout_s:g} s") from None

    # ---- streaming -----------------------------------------------------------------------------

    async def receive(self) -> list[dict[str, object]]:
        """Every output data package that has arrived (waits for at least one), oldest first."""
        assert self.output is not None, "handshake first"
        out: list[dict[str, object]] = []
        while not out:
            for kind, payload in await self._read_packets():
                if kind == rtde.DATA_PACKAGE and rtde.recipe_id_of(payload) == self.output.recipe_id:
                    out.append(self.output.unpack(payload))
                elif kind == rtde.TEXT_MESSAGE:
                    self._note(payload)
        return out

    async def receive_flat(self) -> list[tuple]:
        """:meth:`receive` with each package as its flat tuple of values (rtde.Recipe.unpack_flat)."""
        output = self.output
        assert output is not None, "handshake first"
        out: list[tuple] = []
        while not out:
            for kind, payload in await self._read_packets():
                if kind == rtde.DATA_PACKAGE and payload and payload[0] == output.recipe_id:
                    out.append(output.unpack_flat(payload))
                elif kind == rtde.TEXT_MESSAGE:
                    self._note(payload)
        return out

    async def stream(self, on_states: Callable[[list[tuple]], None]) -> None:
        """Hand each batch of output packages that arrives (their flat values, oldest first) to
        ``on_states``, straight from the transport's callback: no task wakes up per package (at
        500 Hz, two task switches a state were a good part of an arm process's CPU). Runs until
        the link breaks (URConnectionError), a package does not parse (rtde.ProtocolError) or
        ``on_states`` raises (that exception), or until cancelled; then the stream reader takes
        the socket back (close() pauses the stream through it)."""
        assert self.output is not None and self._reader is not None and self._writer is not None, "handshake first"
        transport = self._writer.transport
        done: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        original = transport.get_protocol()
        stream = _StateStream(self, on_states, done, original)
        # what the stream reader already holds goes first (no public way to take it: its buffer)
        buffered = getattr(self._reader, "_buffer", None)
        if buffered:
            pending = bytes(buffered)
            buffered.clear()
            stream.data_received(pending)
        transport.set_protocol(stream)
        try:
            await done
        finally:
            if not transport.is_closing():
                transport.set_protocol(original)

    def send(self, recipe: rtde.Recipe, values: dict[str, object]) -> None:
        """Write one input data package (never waits; the transport buffers)."""
        self._send(recipe.pack(values))

    def send_raw(self, package: bytes) -> None:
        """Write one packed package (rtde.Recipe.pack_values)."""
        self._send(package)

    def _send(self, data: bytes) -> None:
        if self._writer is None or self._writer.transport.is_closing():
            raise URConnectionError(f"RTDE {self.host}: not connected")
        self._writer.write(data)

    async def _read_packets(self) -> list[tuple[int, bytes]]:
        if self._queued:
            queued, self._queued = self._queued, []
            return queued
        assert self._reader is not None
        data = await self._reader.read(65536)
        if not data:
            raise URConnectionError(f"RTDE {self.host}: connection closed by the controller")
        return self._packets.feed(data)

    def _note(self, payload: bytes) -> None:
        with contextlib.suppress(rtde.ProtocolError):
            message = rtde.parse_text_message(payload)
            self.messages.append(message)
            log.info("RTDE %s says [%s] %s", self.host, message[1], message[0])


class _StateStream(asyncio.Protocol):
    """The RTDE socket's protocol while :meth:`RTDEClient.stream` runs."""

    def __init__(self, client: RTDEClient, on_states: Callable[[list[tuple]], None], done: asyncio.Future,
                 original: asyncio.BaseProtocol) -> None:
        self.client, self.on_states, self.done, self.original = client, on_states, done, original
        assert client.output is not None
        self.output = client.output

    def data_received(self, data: bytes) -> None:
        if self.done.done():
            return
        client, output = self.client, self.output
        try:
            states = []
            for kind, payload in client._packets.feed(data):
                if kind == rtde.DATA_PACKAGE and payload and payload[0] == output.recipe_id:
                    states.append(output.unpack_flat(payload))
                elif kind == rtde.TEXT_MESSAGE:
                    client._note(payload)
            if states:
                self.on_states(states)
        except Exception as exc:  # a package that does not parse, or what the receiver refused
            if not self.done.done():
                self.done.set_exception(exc)

    def eof_received(self) -> bool:
        return False  # the transport closes, then connection_lost

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.done.done():
            self.done.set_exception(URConnectionError(
                f"RTDE {self.client.host}: connection {'lost: ' + str(exc) if exc else 'closed by the controller'}"))
        self.original.connection_lost(exc)  # the stream writer's close waits on its protocol hearing of it

    def pause_writing(self) -> None:
        self.original.pause_writing()

    def resume_writing(self) -> None:
        self.original.resume_writing()


class DashboardClient:
    """One ASCII line per request and per reply."""

    def __init__(self, host: str, port: int = 29999, timeout_s: float = 2.5) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def connect(self) -> str:
        try:
            self._reader, self._writer = await asyncio.wait_for(
                asyncio.open_connection(self.host, self.port), self.timeout_s)
            welcome = await asyncio.wait_for(self._reader.readline(), self.timeout_s)
        except (OSError, TimeoutError) as exc:
            raise URConnectionError(f"dashboard {self.host}:{self.port}: {exc or type(exc).__name__}") from exc
        if not welcome.startswith(b"Connected"):
            raise URConnectionError(f"dashboard {self.host}: unexpected welcome {welcome!r}")
        return welcome.decode().strip()

    async def command(self, line: str) -> str:
        if self._writer is None or self._reader is None:
            raise URConnectionError(f"dashboard {self.host}: not connected")
        self._writer.write(line.encode() + b"\n")
        try:
            reply = await asyncio.wait_for(self._reader.readline(), self.timeout_s)
        except TimeoutError:
            raise URConnectionError(f"dashboard {self.host}: no reply to {line!r}") from None
        if not reply:
            raise URConnectionError(f"dashboard {self.host}: connection closed")
        return reply.decode(errors="replace").strip()

    async def robot_mode(self) -> str:
        reply = await self.command("robotmode")
        return reply.partition(":")[2].strip()

    async def safety_status(self) -> str:
        reply = await self.command("safetymode")
        return reply.partition(":")[2].strip()

    async def power_up(self, timeout_s: float = 30.0) -> None:
        """Power on, wait for IDLE, release the brakes, wait for RUNNING (URCL's sequence)."""
        mode = await self.robot_mode()
        if mode == "RUNNING":
            return
        if mode in ("POWER_OFF", "DISCONNECTED", "CONFIRM_SAFETY", "BOOTING"):
            await self._expect("power on", "Powering on")
            await self._wait_mode({"IDLE", "RUNNING"}, timeout_s)
        await self._expect("brake release", "Brake releasing")
        await self._wait_mode({"RUNNING"}, timeout_s)

    async def unlock_protective_stop(self) -> None:
        await self._expect("unlock protective stop", "Protective stop releasing")

    async def _expect(self, line: str, reply_start: str) -> None:
        reply = await self.command(line)
        if not reply.startswith(reply_start):
            raise URConnectionError(f"dashboard {self.host}: {line!r} answered {reply!r}")

    async def _wait_mode(self, modes: set[str], timeout_s: float) -> None:
        deadline = asyncio.get_running_loop().time() + timeout_s
        while (mode := await self.robot_mode()) not in modes:
            if asyncio.get_running_loop().time() > deadline:
                raise URConnectionError(f"dashboard {self.host}: robot mode {mode}, waited for {sorted(modes)}")
            await asyncio.sleep(0.05)

    async def close(self) -> None:
        await _close(self._writer)
        self._writer = self._reader = None


async def send_program(host: str, port: int, program: str, timeout_s: float = 2.0) -> None:
    """Send a URScript program to the secondary interface (it starts at once)."""
    try:
        _, writer = await asyncio.wait_for(asyncio.open_connection(host, port), timeout_s)
    except (OSError, TimeoutError) as exc:
        raise URConnectionError(f"secondary interface {host}:{port}: {exc or type(exc).__name__}") from exc
    try:
        writer.write(program.encode())
        await asyncio.wait_for(writer.drain(), timeout_s)
    finally:
        await _close(writer)
