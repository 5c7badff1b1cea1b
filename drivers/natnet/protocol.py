"""The NatNet wire format (Motive's streaming protocol, versions 3.x and 4.x), shared by the
tracker driver and the tracker simulator.

Every packet: ``uint16 message id``, ``uint16 payload bytes`` (header excluded), the payload; all
little-endian. Only what a rigid-body tracker needs is modelled in full: server info, model
definitions of rigid bodies, frames of data with rigid bodies (the other lists are encoded empty
and skipped when decoding, sizes included), requests, keepalives. From 4.1 on every list count
in a frame and every dataset in a model definition is followed by its size in bytes.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

HEADER = struct.Struct("<HH")
RIGID_BODY = struct.Struct("<i3f4ffh")  # id, position, quaternion (qx qy qz qw), mean error, params
DATASET_RIGID_BODY = 1
FRAME_PARAM_TRACKED_MODELS_CHANGED = 1 << 1
BODY_PARAM_TRACKING_VALID = 1 << 0


class NatNetError(Exception):
    """A packet that does not parse."""


def packet(message_id: int, payload: bytes = b"") -> bytes:
    if len(payload) > 0xFFFF:
        raise NatNetError(f"payload of {len(payload)} bytes does not fit one NatNet packet")
    return HEADER.pack(message_id, len(payload)) + payload


def split(data: bytes) -> tuple[int, bytes]:
    """(message id, payload) of one datagram."""
    if len(data) < HEADER.size:
        raise NatNetError(f"datagram of {len(data)} bytes has no header")
    message_id, size = HEADER.unpack_from(data)
    payload = data[HEADER.size:HEADER.size + size]
    if len(payload) != size:
        raise NatNetError(f"message {message_id} announces {size} bytes, carries {len(payload)}")
    return message_id, payload


def connect(version: tuple[int, int, int, int] = (4, 1, 0, 0)) -> bytes:
    """The official client's CONNECT: "Ping", zeros, the wanted NatNet version at offsets 265–268."""
    body = bytearray(270)
    body[:4] = b"Ping"
    body[265:269] = bytes(version)
    return packet(NAT_CONNECT, bytes(body) + b"\0")


def requested_version(payload: bytes) -> tuple[int, int, int, int] | None:
    """The NatNet version a CONNECT asks for (None for the short "Ping" form)."""
    if len(payload) >= 269 and any(payload[265:269]):
        return tuple(payload[265:269])  # type: ignore[return-value]
    return None


def _cstring(data: bytes, offset: int) -> tuple[str, int]:
    end = data.find(b"\0", offset)
    if end < 0:
        raise NatNetError("unterminated string")
    return data[offset:end].decode(errors="replace"), end + 1


# ---- server info -------------------------------------------------------------------------------

@dataclass(frozen=True)
class ServerInfo:
    application: str
    app_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    clock_frequency: int = 1_000_000_000  # high-resolution clock ticks per second (3.0+)
    data_port: int = 1511
    multicast: bool = False
    multicast_group: tuple[int, int, int, int] = (239, 255, 42, 99)

    def pack(self) -> bytes:
        name = self.application.encode()[:255].ljust(256, b"\0")
        body = name + bytes(self.app_version) + bytes(self.natnet_version)
        body += struct.pack("<QH?", self.clock_frequency, self.data_port, self.multicast) + bytes(self.multicast_group)
        return packet(NAT_SERVERINFO, body)

    @staticmethod
    def unpack(payload: bytes) -> ServerInfo:
        if len(payload) < 264:
            raise NatNetError(f"server info of {len(payload)} bytes (at least 264)")
        application = payload[:256].split(b"\0", 1)[0].decode(errors="replace")
        app_version = tuple(payload[256:260])
        natnet = tuple(payload[260:264])
        if len(payload) >= 264 + 15:
            frequency, port, multicast = struct.unpack_from("<QH?", payload, 264)
            group = tuple(payload[275:279])
            return ServerInfo(application, app_version, natnet, frequency, port, multicast, group)  # type: ignore[arg-type]
        return ServerInfo(application, app_version, natnet)  # type: ignore[arg-type]


def _sized(version: tuple[int, ...]) -> bool:
    return tuple(version[:2]) >= (4, 1)


# ---- model definitions ---------------------------------------------------------------------------

@dataclass(frozen=True)
class RigidBodyDescription:
    name: str
    body_id: int
    parent_id: int = -1
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    markers: tuple[tuple[float, float, float], ...] = ()


def model_definitions(bodies: list[RigidBodyDescription], version: tuple[int, ...]) -> bytes:
    out = [struct.pack("<i", len(bodies))]
    for body in bodies:
        data = body.name.encode() + b"\0" + struct.pack("<ii3f", body.body_id, body.parent_id, *body.offset)
        if tuple(version[:2]) >= (4, 2):
            data += struct.pack("<4f", 0.0, 0.0, 0.0, 1.0)
        data += struct.pack("<i", len(body.markers))
        data += b"".join(struct.pack("<3f", *m) for m in body.markers)
        data += b"".join(struct.pack("<i", 0) for _ in body.markers)
        if version[0] >= 4:
            data += b"".join(f"marker{k}".encode() + b"\0" for k in range(len(body.markers)))
        out.append(struct.pack("<i", DATASET_RIGID_BODY))
        if _sized(version):
            out.append(struct.pack("<i", len(data)))
        out.append(data)
    return packet(NAT_MODELDEF, b"".join(out))


def parse_model_definitions(payload: bytes, version: tuple[int, ...]) -> list[RigidBodyDescription]:
    """The rigid-body descriptions (other dataset types are skipped when their size is known)."""
    (count,) = struct.unpack_from("<i", payload)
    offset = 4
    bodies = []
    try:
        for _ in range(count):
            (kind,) = struct.unpack_from("<i", payload, offset)
            offset += 4
            size = None
            if _sized(version):
                (size,) = struct.unpack_from("<i", payload, offset)
                offset += 4
            start = offset
            if kind != DATASET_RIGID_BODY:
                if size is None:
                    raise NatNetError(f"cannot skip a model dataset of type {kind} before NatNet 4.1")
                offset = start + size
                continue
            name, offset = _cstring(payload, offset)
            body_id, parent, ox, oy, oz = struct.unpack_from("<ii3f", payload, offset)
            offset += 20
            if tuple(version[:2]) >= (4, 2):
                offset += 16
            (n,) = struct.unpack_from("<i", payload, offset)
            offset += 4
            markers = tuple(struct.unpack_from("<3f", payload, offset + 12 * k) for k in range(n))
            offset += 12 * n + 4 * n
            if version[0] >= 4:
                for _ in range(n):
                    _, offset = _cstring(payload, offset)
            if size is not None:
                offset = start + size
            bodies.append(RigidBodyDescription(name, body_id, parent, (ox, oy, oz), markers))  # type: ignore[arg-type]
    except struct.error as exc:
        raise NatNetError(f"truncated model definitions: {exc}") from None
    return bodies


# ---- frames of data ------------------------------------------------------------------------------

@dataclass(frozen=True)
class RigidBody:
    body_id: int
    position: tuple[float, float, float]  # m, in the tracker's frame
    quaternion: tuple[float, float, float, float]  # qx, qy, qz, qw
    mean_error: float = 0.0  # m
    valid: bool = True


@dataclass(frozen=True)
class Frame:
    frame_number: int
    rigid_bodies: tuple[RigidBody, ...]
    timestamp: float  # s, the server's clock
    stamp_camera_mid_exposure: int = 0  # high-resolution clock ticks
    stamp_data_received: int = 0
    stamp_transmit: int = 0
    models_changed: bool = False
    extra: dict = field(default_factory=dict, compare=False)


def frame_of_data(frame: Frame, version: tuple[int, ...]) -> bytes:
    sized = _sized(version)

    def block(count: int, data: bytes) -> bytes:
        return struct.pack("<i", count) + (struct.pack("<i", len(data)) if sized else b"") + data

    bodies = b"".join(RIGID_BODY.pack(b.body_id, *b.position, *b.quaternion, b.mean_error,
                                      BODY_PARAM_TRACKING_VALID if b.valid else 0) for b in frame.rigid_bodies)
    out = struct.pack("<i", frame.frame_number)
    out += block(0, b"")  # marker sets
    out += block(0, b"")  # legacy other markers
    out += block(len(frame.rigid_bodies), bodies)
    out += block(0, b"")  # skeletons
    if sized:
        out += block(0, b"")  # assets (4.1+)
    out += block(0, b"")  # labeled markers
    out += block(0, b"")  # force plates
    out += block(0, b"")  # devices
    out += struct.pack("<IId", 0, 0, frame.timestamp)
    out += struct.pack("<QQQ", frame.stamp_camera_mid_exposure, frame.stamp_data_received, frame.stamp_transmit)
    if version[0] >= 4:
        seconds = int(frame.timestamp)
        out += struct.pack("<II", seconds, int((frame.timestamp - seconds) * 2**32) & 0xFFFFFFFF)
    out += struct.pack("<h", FRAME_PARAM_TRACKED_MODELS_CHANGED if frame.models_changed else 0)
    return packet(NAT_FRAMEOFDATA, out)


def parse_frame_of_data(payload: bytes, version: tuple[int, ...]) -> Frame:
    """A frame's rigid bodies and stamps (marker sets, skeletons and the rest are skipped)."""
    sized = _sized(version)
    try:
        (frame_number,) = struct.unpack_from("<i", payload)
        offset = 4

        def count() -> tuple[int, int | None]:
            nonlocal offset
            (n,) = struct.unpack_from("<i", payload, offset)
            offset += 4
            size = None
            if sized:
                (size,) = struct.unpack_from("<i", payload, offset)
                offset += 4
            return n, size

        n, size = count()  # marker sets
        if size is not None:
            offset += size
        else:
            for _ in range(n):
                _, offset = _cstring(payload, offset)
                (m,) = struct.unpack_from("<i", payload, offset)
                offset += 4 + 12 * m
        n, size = count()  # legacy other markers
        offset += size if size is not None else 12 * n
        n, size = count()  # rigid bodies
        bodies = []
        for k in range(n):
            body_id, x, y, z, qx, qy, qz, qw, error, params = RIGID_BODY.unpack_from(
                payload, offset + k * RIGID_BODY.size)
            bodies.append(RigidBody(body_id, (x, y, z), (qx, qy, qz, qw), error,
                                    bool(params & BODY_PARAM_TRACKING_VALID)))
        offset += n * RIGID_BODY.size
        if not sized:  # 3.x: the remaining lists have no sizes; a rigid-body tracker sends them empty
            for _ in range(4):  # skeletons, labeled markers, force plates, devices
                (m,) = struct.unpack_from("<i", payload, offset)
                if m:
                    raise NatNetError("NatNet 3.x frames with skeletons, markers or devices are not decoded")
                offset += 4
        else:
            for _ in range(5):  # skeletons, assets, labeled markers, force plates, devices
                _, size = count()
                offset += size or 0
        _, _, timestamp = struct.unpack_from("<IId", payload, offset)
        offset += 16
        exposure, received, transmit = struct.unpack_from("<QQQ", payload, offset)
        offset += 24
        if version[0] >= 4:
            offset += 8
        (params,) = struct.unpack_from("<h", payload, offset)
    except struct.error as exc:
        raise NatNetError(f"truncated frame of data: {exc}") from None
    return Frame(frame_number, tuple(bodies), timestamp, exposure, received, transmit,
                 bool(params & FRAME_PARAM_TRACKED_MODELS_CHANGED))


def request(command: str) -> bytes:
    return packet(NAT_REQUEST, command.encode() + b"\0")


def response(value: int | str) -> bytes:
    if isinstance(value, int):
        return packet(NAT_RESPONSE, struct.pack("<i", value))
    return packet(NAT_RESPONSE, value.encode() + b"\0")
