"""The RTDE wire format (protocol version 2), shared by the client driver and the UR simulator.

Every packet: ``uint16 size`` (whole packet, header included), ``uint8 type`` (an ASCII letter),
then the payload; everything big-endian. Setup replies name the type of each recipe field; data
packages carry a recipe id then the fields packed in recipe order. Pure functions and small
classes, no I/O: the client and the simulator each own their sockets.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

HEADER = struct.Struct(">HB")
PROTOCOL_VERSION = 2

REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
CONTROL_PACKAGE_START = ord("S")
CONTROL_PACKAGE_PAUSE = ord("P")

NOT_FOUND = "NOT_FOUND"
IN_USE = "IN_USE"

# RTDE type name → struct format of one value
TYPE_FORMATS = {
    "DOUBLE": "d", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "BOOL": "?",
    "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I",
}
_VECTOR_LENGTH = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}


class ProtocolError(Exception):
    """A packet that does not parse, or a reply that does not answer the request."""


def packet(kind: int, payload: bytes = b"") -> bytes:
    if len(payload) + HEADER.size > 0xFFFF:
        raise ProtocolError(f"payload of {len(payload)} bytes does not fit one RTDE packet")
    return HEADER.pack(len(payload) + HEADER.size, kind) + payload


class PacketReader:
    """Splits a byte stream into (type, payload) packets; feed it whatever the socket returned."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        if not self._buffer and len(data) >= HEADER.size:
            size, kind = HEADER.unpack_from(data)
            if size == len(data) and size >= HEADER.size:  # one whole packet, as a stream mostly reads
                return [(kind, data[HEADER.size:])]
        self._buffer += data
        out = []
        while len(self._buffer) >= HEADER.size:
            size, kind = HEADER.unpack_from(self._buffer)
            if size < HEADER.size:
                raise ProtocolError(f"packet size {size} is smaller than its header")
            if len(self._buffer) < size:
                break
            out.append((kind, bytes(self._buffer[HEADER.size:size])))
            del self._buffer[:size]
        return out


# ---- setup messages --------------------------------------------------------------------------

def request_protocol_version(version: int = PROTOCOL_VERSION) -> bytes:
    return packet(REQUEST_PROTOCOL_VERSION, struct.pack(">H", version))


def accepted(kind: int, ok: bool) -> bytes:
    """The one-byte answer to V, S and P."""
    return packet(kind, struct.pack(">B", 1 if ok else 0))


def parse_accepted(payload: bytes) -> bool:
    if len(payload) != 1:
        raise ProtocolError(f"expected a one-byte answer, got {len(payload)} bytes")
    return payload[0] == 1


def controller_version(major: int, minor: int, bugfix: int, build: int) -> bytes:
    return packet(GET_URCONTROL_VERSION, struct.pack(">IIII", major, minor, bugfix, build))


def parse_controller_version(payload: bytes) -> tuple[int, int, int, int]:
    if len(payload) != 16:
        raise ProtocolError(f"controller version is 16 bytes, got {len(payload)}")
    return struct.unpack(">IIII", payload)


def setup_outputs(names: list[str], frequency: float) -> bytes:
    return packet(CONTROL_PACKAGE_SETUP_OUTPUTS, struct.pack(">d", frequency) + ",".join(names).encode())


def parse_setup_outputs(payload: bytes) -> tuple[float, list[str]]:
    """(frequency, names). A trailing comma (ur_rtde sends one) makes no empty name."""
    if len(payload) < 8:
        raise ProtocolError("output setup without its frequency")
    (frequency,) = struct.unpack_from(">d", payload)
    return frequency, _names(payload[8:])


def setup_inputs(names: list[str]) -> bytes:
    return packet(CONTROL_PACKAGE_SETUP_INPUTS, ",".join(names).encode())


def parse_setup_inputs(payload: bytes) -> list[str]:
    return _names(payload)


def _names(raw: bytes) -> list[str]:
    return [n for n in raw.decode("ascii", errors="replace").split(",") if n]


def setup_reply(kind: int, recipe_id: int, types: list[str]) -> bytes:
    return packet(kind, struct.pack(">B", recipe_id) + ",".join(types).encode())


def parse_setup_reply(payload: bytes) -> tuple[int, list[str]]:
    if not payload:
        raise ProtocolError("empty setup reply")
    return payload[0], _names(payload[1:])


def text_message(message: str, source: str = "armm", level: int = 3) -> bytes:
    m, s = message.encode()[:255], source.encode()[:255]
    return packet(TEXT_MESSAGE, bytes([len(m)]) + m + bytes([len(s)]) + s + bytes([level]))


def parse_text_message(payload: bytes) -> tuple[str, str, int]:
    """(message, source, level) of a v2 text message."""
    try:
        n = payload[0]
        message = payload[1:1 + n].decode(errors="replace")
        k = payload[1 + n]
        source = payload[2 + n:2 + n + k].decode(errors="replace")
        return message, source, payload[2 + n + k]
    except IndexError:
        raise ProtocolError("truncated text message") from None


# ---- recipes and data packages ---------------------------------------------------------------

@dataclass(frozen=True)
class Recipe:
    """An agreed list of fields and their types, with the struct that packs one data package."""

    recipe_id: int
    names: tuple[str, ...]
    types: tuple[str, ...]

    def __post_init__(self) -> None:
        bad = [f"{n} ({t})" for n, t in zip(self.names, self.types, strict=True) if t not in TYPE_FORMATS]
        if bad:
            raise ProtocolError(f"recipe {self.recipe_id} has fields the controller refused: {', '.join(bad)}")
        formats = "".join(TYPE_FORMATS[t] for t in self.types)
        object.__setattr__(self, "_struct", struct.Struct(">B" + formats))
        # a whole DATA_PACKAGE (header, recipe id, the fields) in one struct, for the hot paths
        packet_struct = struct.Struct(">HBB" + formats)
        object.__setattr__(self, "_packet", packet_struct)
        object.__setattr__(self, "_packet_head", (packet_struct.size, DATA_PACKAGE, self.recipe_id))

    @property
    def size(self) -> int:
        return self._struct.size  # type: ignore[attr-defined]

    def pack(self, values: dict[str, object]) -> bytes:
        """A DATA_PACKAGE with ``values`` (every recipe field; vectors as sequences)."""
        flat: list[object] = [self.recipe_id]
        for name, kind in zip(self.names, self.types, strict=True):
            value = values[name]
            if kind in _VECTOR_LENGTH:
                items = list(value)  # type: ignore[call-overload]
                if len(items) != _VECTOR_LENGTH[kind]:
                    raise ProtocolError(f"{name} needs {_VECTOR_LENGTH[kind]} values, got {len(items)}")
                flat.extend(items)
            else:
                flat.append(value)
        return packet(DATA_PACKAGE, self._struct.pack(*flat))  # type: ignore[attr-defined]

    def pack_values(self, *flat: object) -> bytes:
        """A DATA_PACKAGE of the fields' values in recipe order, vectors flattened: :meth:`pack`
        without the names (every control cycle writes one)."""
        return self._packet.pack(*self._packet_head, *flat)  # type: ignore[attr-defined]

    def unpack_flat(self, payload: bytes) -> tuple:
        """The fields of a DATA_PACKAGE payload in recipe order, vectors flattened (recipe id
        first): :meth:`unpack` without the dict (every controller state is one)."""
        if len(payload) != self.size:
            raise ProtocolError(f"data package of {len(payload)} bytes for recipe {self.recipe_id} "
                                f"of {self.size}")
        flat = self._struct.unpack(payload)  # type: ignore[attr-defined]
        if flat[0] != self.recipe_id:
            raise ProtocolError(f"data package for recipe {flat[0]}, expected {self.recipe_id}")
        return flat

    def offsets(self) -> dict[str, int]:
        """Where each field starts in :meth:`unpack_flat`'s tuple."""
        out, at = {}, 1
        for name, kind in zip(self.names, self.types, strict=True):
            out[name] = at
            at += _VECTOR_LENGTH.get(kind, 1)
        return out

    def unpack(self, payload: bytes) -> dict[str, object]:
        """The fields of a DATA_PACKAGE payload (recipe id first); vectors as tuples."""
        flat = self.unpack_flat(payload)
        out: dict[str, object] = {}
        i = 1
        for name, kind in zip(self.names, self.types, strict=True):
            n = _VECTOR_LENGTH.get(kind)
            if n is None:
                out[name] = flat[i]
                i += 1
            else:
                out[name] = tuple(flat[i:i + n])
                i += n
        return out


def recipe_id_of(payload: bytes) -> int:
    if not payload:
        raise ProtocolError("empty data package")
    return payload[0]


# ---- the fields a controller knows -------------------------------------------------------------

def _registers() -> dict[str, str]:
    out = {}
    for i in range(48):
        for direction in ("input", "output"):
            out[f"{direction}_int_register_{i}"] = "INT32"
            out[f"{direction}_double_register_{i}"] = "DOUBLE"
    for direction in ("input", "output"):
        out[f"{direction}_bit_registers0_to_31"] = "UINT32"
        out[f"{direction}_bit_registers32_to_63"] = "UINT32"
        for i in range(64, 128):
            out[f"{direction}_bit_register_{i}"] = "BOOL"
    return out


OUTPUT_FIELDS: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": "VECTOR6D", "target_qd": "VECTOR6D", "target_qdd": "VECTOR6D",
    "target_current": "VECTOR6D", "target_moment": "VECTOR6D",
    "actual_q": "VECTOR6D", "actual_qd": "VECTOR6D", "actual_current": "VECTOR6D",
    "joint_control_output": "VECTOR6D", "actual_TCP_pose": "VECTOR6D", "actual_TCP_speed": "VECTOR6D",
    "actual_TCP_force": "VECTOR6D", "target_TCP_pose": "VECTOR6D", "target_TCP_speed": "VECTOR6D",
    "actual_digital_input_bits": "UINT64", "joint_temperatures": "VECTOR6D", "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32", "joint_mode": "VECTOR6INT32", "safety_mode": "INT32", "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D", "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE", "actual_main_voltage": "DOUBLE", "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE", "actual_joint_voltage": "VECTOR6D",
    "actual_digital_output_bits": "UINT64", "runtime_state": "UINT32", "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D", "robot_status_bits": "UINT32", "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32", "standard_analog_input0": "DOUBLE", "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE", "standard_analog_output1": "DOUBLE", "io_current": "DOUBLE",
    "tool_mode": "UINT32", "tool_analog_input_types": "UINT32", "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE", "tool_output_voltage": "INT32", "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE", "tcp_force_scalar": "DOUBLE", "payload": "DOUBLE", "payload_cog": "VECTOR3D",
    "script_control_line": "UINT32", "ft_raw_wrench": "VECTOR6D", "payload_inertia": "VECTOR6D",
    "actual_current_as_torque": "VECTOR6D", "tool_output_mode": "UINT8", "tool_digital_output0_mode": "UINT8",
    "tool_digital_output1_mode": "UINT8", "actual_robot_energy_consumed": "DOUBLE",
    "actual_robot_braking_energy_dissipated": "DOUBLE",
    **{k: v for k, v in _registers().items() if k.startswith("output")},
}

INPUT_FIELDS: dict[str, str] = {
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    **{k: v for k, v in _registers().items() if k.startswith("input")},
}

# robot_mode, safety_mode and runtime_state values (URCL datatypes.h)
ROBOT_MODE_POWER_OFF, ROBOT_MODE_POWER_ON, ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING = 3, 4, 5, 7
SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP = 1, 3
RUNTIME_STOPPED, RUNTIME_PLAYING = 1, 2
SAFETY_BIT_PROTECTIVE_STOP = 1 << 2
STATUS_BIT_POWER_ON, STATUS_BIT_PROGRAM_RUNNING = 1 << 0, 1 << 1
