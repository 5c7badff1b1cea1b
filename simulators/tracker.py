"""An optical tracker on the wire: a NatNet server (Motive's streaming protocol) over UDP.

Clients send CONNECT to the command port and get SERVERINFO; REQUEST_MODELDEF gets the rigid
bodies' names and ids; REQUEST gets a RESPONSE (0). Frames of data go out at the tracker's rate to
every unicast client that sent anything in the last 5 s — to the address its CONNECT and KEEPALIVE
packets came from (protocols.md §2.3: that is where both public clients listen) — and, by config,
to the multicast group on the data port. A body that appears or disappears sets the frame's
"tracked models changed" flag, so clients ask for the model definitions again.

The bodies come from a source callable (the simulated room measured with noise, in the tracker's
frame {O}); NatNet 4.1 by default, or the version a client's CONNECT asks for (3.x, 4.x).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable

import numpy as np

from drivers.base import BodySample
from drivers.natnet import protocol as nn
from planner.se3 import matrix_to_quat_wxyz
from simulators.clock import paced

log = logging.getLogger("armm.sim.tracker")

CLIENT_TIMEOUT_S = 5.0


class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, server: NatNetSimulator) -> None:
        self.server = server

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.server.received(data, addr)


class NatNetSimulator:
    def __init__(self, source: Callable[[float], tuple[BodySample, ...]], host: str = "127.0.0.1",
                 command_port: int = 1510, data_port: int = 1511, rate_hz: float = 120.0,
                 version: tuple[int, int, int, int] = (4, 1, 0, 0), multicast_group: str | None = None,
                 latency_s: float = 0.0,
                 on_failure: Callable[[Exception, int], None] | None = None) -> None:
        self.source = source
        # a frame the source cannot build is skipped, never the end of the stream: ``on_failure``
        # (the error, how many frames in a row failed) may remove what breaks it
        self.on_failure = on_failure
        self._failures = 0
        self.latency_s = latency_s  # the source's frames are this old: stamped with their exposure time
        self.host, self.command_port, self.data_port = host, command_port, data_port
        self.rate_hz = rate_hz
        self.version = version
        self.multicast_group = multicast_group
        self.clients: dict[tuple[str, int], tuple[float, tuple[int, ...]]] = {}  # addr → (last seen, version)
        self.ids: dict[str, int] = {}
        self.frame_number = 0
        self._names: tuple[str, ...] = ()
        self._transport: asyncio.DatagramTransport | None = None
        self._multicast: asyncio.DatagramTransport | None = None
        self._t0 = time.monotonic()
        self.stats = {"ticks": 0, "overruns": 0, "frames_out": 0, "requests": 0, "failed_frames": 0}
        self.paused = False  # tests: stop streaming (as a cable pulled) without closing the socket

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(lambda: _Endpoint(self),
                                                                 local_addr=(self.host, self.command_port))
        if self.multicast_group is not None:
            import socket

            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.host))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            self._multicast, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, sock=sock)

    async def stop(self) -> None:
        for transport in (self._transport, self._multicast):
            if transport is not None:
                transport.close()
        self._transport = self._multicast = None

    async def run(self) -> None:
        await self.start()
        try:
            await self.tick_forever()
        finally:
            await self.stop()

    async def tick_forever(self) -> None:
        await paced(1.0 / self.rate_hz, self.tick, overrun=self._overrun)

    def _overrun(self) -> None:
        self.stats["overruns"] += 1

    # ---- streaming -----------------------------------------------------------------------------

    def now(self) -> float:
        return time.monotonic() - self._t0

    def tick(self) -> None:
        self.stats["ticks"] += 1
        t = self.now()
        try:
            samples = self.source(t)
        except Exception as exc:  # one bad body must not end the tracker (and every arm with it)
            self.stats["failed_frames"] += 1
            self._failures += 1
            if self._failures == 1:
                log.error("simulated tracker: a frame failed (%s: %s); frames are skipped until it recovers",
                          type(exc).__name__, exc)
            if self.on_failure is not None:
                self.on_failure(exc, self._failures)
            return
        if self._failures:
            log.info("simulated tracker: frames again after %d failed", self._failures)
            self._failures = 0
        names = tuple(s.name for s in samples)
        changed = names != self._names
        if changed:
            for name in names:
                self.ids.setdefault(name, len(self.ids) + 1)
            self._names = names
        self.frame_number += 1
        if self.paused:
            return
        exposure = t - self.latency_s
        ticks = int(exposure * 1e9)
        bodies = tuple(_rigid_body(self.ids[s.name], s) for s in samples)
        frame = nn.Frame(self.frame_number, bodies, exposure, ticks, ticks, ticks, changed)
        encoded: dict[tuple[int, ...], bytes] = {}
        for addr, (seen, version) in list(self.clients.items()):
            if t - seen > CLIENT_TIMEOUT_S:
                del self.clients[addr]  # it stopped sending keepalives (natnet never says disconnect)
                continue
            if self._multicast is not None:
                continue  # Motive multicasting sends frames to the group only, never to each client
            data = encoded.get(version)
            if data is None:
                data = encoded[version] = nn.frame_of_data(frame, version)
            self._send(data, addr)
        if self._multicast is not None and self.multicast_group is not None:
            self._multicast.sendto(encoded.get(self.version) or nn.frame_of_data(frame, self.version),
                                   (self.multicast_group, self.data_port))
            self.stats["frames_out"] += 1

    def _send(self, data: bytes, addr: tuple[str, int]) -> None:
        if self._transport is not None:
            self._transport.sendto(data, addr)
            self.stats["frames_out"] += 1

    # ---- commands ------------------------------------------------------------------------------

    def received(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            message_id, payload = nn.split(data)
        except nn.NatNetError:
            return
        self.stats["requests"] += 1
        known = self.clients.get(addr)
        version = known[1] if known else self.version
        if message_id == nn.NAT_CONNECT:
            version = nn.requested_version(payload) or self.version
            self.clients[addr] = (self.now(), version)
            info = nn.ServerInfo("Motive", (3, 1, 0, 0), version, 1_000_000_000, self.data_port,
                                 self.multicast_group is not None)
            self._send(info.pack(), addr)
            log.info("NatNet client %s:%d connected (NatNet %s)", *addr, ".".join(map(str, version[:2])))
            return
        self.clients[addr] = (self.now(), version)
        if message_id == nn.NAT_REQUEST_MODELDEF:
            bodies = [nn.RigidBodyDescription(name, self.ids[name]) for name in self._names]
            self._send(nn.model_definitions(bodies, version), addr)
        elif message_id == nn.NAT_REQUEST:
            self._send(nn.response(0), addr)
        elif message_id == nn.NAT_DISCONNECT:
            self.clients.pop(addr, None)
        elif message_id not in (nn.NAT_KEEPALIVE, nn.NAT_REQUEST_FRAMEOFDATA):
            self._send(nn.packet(nn.NAT_UNRECOGNIZED_REQUEST), addr)


def _rigid_body(body_id: int, sample: BodySample) -> nn.RigidBody:
    w, x, y, z = matrix_to_quat_wxyz(np.asarray(sample.rotation))
    p = np.asarray(sample.position, dtype=float)
    return nn.RigidBody(body_id, (float(p[0]), float(p[1]), float(p[2])), (float(x), float(y), float(z), float(w)),
                        float(sample.mean_error), bool(sample.valid))
