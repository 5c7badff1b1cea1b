"""The optical tracker driver: a NatNet client over UDP (unicast by default, multicast by config).

At connect: CONNECT to the server's command port (asking for the configured NatNet version), the
SERVERINFO reply (application, versions, clock), the model definitions (rigid-body names by id).
Then frames of data arrive on the command socket (unicast) or on the multicast group's data port,
each decoded into a :class:`drivers.base.TrackerFrame` in the tracker's frame {O} with the device's
own timestamp. A keepalive goes out every ``keepalive_s``; a frame that names an unknown body, or
says the tracked models changed, makes the driver ask for the model definitions again.

When frames stop for ``lost_after_s`` the link becomes ``lost`` and the driver keeps sending
CONNECT with each keepalive until frames come again. The daemon's tracking task separately marks
every body lost after its own silence limit, which is what stops arms near dynamic obstacles.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import struct
import time

import numpy as np

from drivers.base import BodySample, DriverContext, LinkHealth, LinkState, TrackerDriver, TrackerFrame
from drivers.config import NatNetTrackerDriverConfig
from drivers.latest import Latest, LatestReader
from drivers.natnet import protocol as nn
from planner.se3 import quat_wxyz_to_matrix

log = logging.getLogger("armm.drivers.natnet")


class NatNetConnectionError(ConnectionError):
    pass


class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, driver: NatNetTrackerDriver) -> None:
        self.driver = driver

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.driver._received(data)

    def error_received(self, exc: Exception) -> None:
        self.driver.link.last_error = str(exc)


class NatNetTrackerDriver(TrackerDriver):
    def __init__(self, config: NatNetTrackerDriverConfig, context: DriverContext | None = None) -> None:
        self.config = config
        self.link = LinkHealth()
        self.rate_hz = config.rate_hz
        self.version: tuple[int, ...] = (*(int(v) for v in config.natnet_version.split(".")), 0, 0)
        self.server_info: nn.ServerInfo | None = None
        self.names: dict[int, str] = {}
        self._frames: Latest[TrackerFrame] = Latest()
        self._reader = LatestReader(self._frames, self.link)
        self._command: asyncio.DatagramTransport | None = None
        self._data: asyncio.DatagramTransport | None = None
        self._info = asyncio.Event()
        self._models = asyncio.Event()
        self._task: asyncio.Task | None = None
        self._last_frame_s = 0.0
        self.decode_errors = 0
        self.stale_frames = 0
        self._last_frame_number = 0
        self.unknown_bodies = 0

    @property
    def _server(self) -> tuple[str, int]:
        return self.config.server, self.config.command_port

    async def connect(self) -> None:
        loop = asyncio.get_running_loop()
        self.link.set(LinkState.CONNECTING)
        self._command, _ = await loop.create_datagram_endpoint(lambda: _Endpoint(self),
                                                               local_addr=(self.config.local_ip, 0))
        if self.config.multicast:
            self._data, _ = await loop.create_datagram_endpoint(lambda: _Endpoint(self), sock=self._multicast_socket())
        self._send(nn.connect(self.version[:4]))  # type: ignore[arg-type]
        try:
            await asyncio.wait_for(self._info.wait(), self.config.timeout_s)
            self._send(nn.packet(nn.NAT_REQUEST_MODELDEF))
            await asyncio.wait_for(self._models.wait(), self.config.timeout_s)
        except TimeoutError:
            await self.close()
            raise NatNetConnectionError(f"no NatNet server answered at {self.config.server}:"
                                        f"{self.config.command_port} within {self.config.timeout_s:g} s") from None
        self._last_frame_s = time.monotonic()
        self.link.set(LinkState.CONNECTED)  # the server answered; frames follow at its rate
        self._task = asyncio.create_task(self._keepalive(), name="natnet:keepalive")

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        with contextlib.suppress(Exception):
            self._send(nn.packet(nn.NAT_DISCONNECT))
        for transport in (self._command, self._data):
            if transport is not None:
                transport.close()
        self._command = self._data = None
        self.link.set(LinkState.DISCONNECTED)

    async def next_frame(self) -> TrackerFrame:
        return await self._reader.next()

    def frame_waiting(self) -> bool:
        return self._reader.waiting()

    # ---- wire ----------------------------------------------------------------------------------

    def _send(self, data: bytes) -> None:
        if self._command is not None:
            self._command.sendto(data, self._server)
            self.link.sent += 1

    def _multicast_socket(self) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((self.config.multicast_group, self.config.data_port))
        membership = struct.pack("4s4s", socket.inet_aton(self.config.multicast_group),
                                 socket.inet_aton(self.config.local_ip))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
        return sock

    def _received(self, data: bytes) -> None:
        arrival = time.monotonic_ns()
        try:
            message_id, payload = nn.split(data)
            if message_id == nn.NAT_FRAMEOFDATA:
                self._frame(nn.parse_frame_of_data(payload, self.version), arrival)
            elif message_id == nn.NAT_SERVERINFO:
                self.server_info = nn.ServerInfo.unpack(payload)
                self.version = self.server_info.natnet_version
                self._info.set()
            elif message_id == nn.NAT_MODELDEF:
                self.names = {b.body_id: b.name for b in nn.parse_model_definitions(payload, self.version)}
                self._models.set()
        except (nn.NatNetError, struct.error) as exc:
            self.decode_errors += 1
            self.link.last_error = f"undecodable NatNet packet: {exc}"

    def _frame(self, frame: nn.Frame, arrival_ns: int) -> None:
        if 0 < frame.frame_number <= self._last_frame_number and self._last_frame_number - frame.frame_number < 1000:
            self.stale_frames += 1  # UDP reordered or duplicated it (or two paths deliver it): older than what we have
            return
        self._last_frame_number = frame.frame_number
        self.link.received += 1
        self._last_frame_s = time.monotonic()
        if self.link.state != LinkState.CONNECTED and self.link.set(LinkState.CONNECTED):
            log.info("NatNet frames from %s:%d", *self._server)
        bodies = []
        for body in frame.rigid_bodies:
            name = self.names.get(body.body_id)
            if name is None:
                self.unknown_bodies += 1
                continue
            qx, qy, qz, qw = body.quaternion
            bodies.append(BodySample(name, np.array(body.position), quat_wxyz_to_matrix(np.array([qw, qx, qy, qz])),
                                     body.valid, body.mean_error))
        if frame.models_changed or len(bodies) < len(frame.rigid_bodies):
            self._send(nn.packet(nn.NAT_REQUEST_MODELDEF))
        self._frames.publish(TrackerFrame(frame.frame_number, frame.timestamp, arrival_ns, tuple(bodies)))

    async def _keepalive(self) -> None:
        while True:
            await asyncio.sleep(self.config.keepalive_s)
            silent = time.monotonic() - self._last_frame_s
            if silent > self.config.lost_after_s:
                if self.link.set(LinkState.LOST, f"no NatNet frame for {silent:.1f} s"):
                    log.warning("NatNet frames from %s:%d stopped", *self._server)
                self._last_frame_number = 0  # a restarted Motive counts frames from 1 again
                self._send(nn.connect(self.version[:4]))  # type: ignore[arg-type]  # ask again
            else:
                self._send(nn.packet(nn.NAT_KEEPALIVE))
