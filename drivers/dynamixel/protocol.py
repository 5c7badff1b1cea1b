"""Dynamixel Protocol 2.0 packets and the MX-64(2.0) control-table subset the CID uses.

Instruction: ``FF FF FD 00 | ID | LEN(2) | INST | PARAMS | CRC(2)``; status: the same with
``INST = 0x55`` then an error byte. LEN counts what follows it (instruction, parameters, CRC),
after byte stuffing (an ``FD`` after every ``FF FF FD`` inside instruction and parameters).
CRC-16/BUYPASS (polynomial 0x8005, init 0) over everything before it. Little-endian throughout.
The driver talks through dynamixel-sdk; this module is what the simulated servo speaks, and the
independent check of both.
"""

from __future__ import annotations

import struct

HEADER = b"\xff\xff\xfd\x00"
BROADCAST = 0xFE

PING, READ, WRITE, REBOOT, STATUS, SYNC_READ, SYNC_WRITE = 0x01, 0x02, 0x03, 0x08, 0x55, 0x82, 0x83
ERR_RESULT_FAIL, ERR_INSTRUCTION, ERR_CRC, ERR_DATA_RANGE, ERR_DATA_LENGTH, ERR_DATA_LIMIT, ERR_ACCESS = range(1, 8)
ALERT = 0x80

MODEL_MX64_2 = 311

# control table (address, size)
MODEL_NUMBER = (0, 2)
FIRMWARE = (6, 1)
ID = (7, 1)
OPERATING_MODE = (11, 1)
TORQUE_ENABLE = (64, 1)
HARDWARE_ERROR = (70, 1)
PROFILE_VELOCITY = (112, 4)
GOAL_POSITION = (116, 4)
MOVING = (122, 1)
PRESENT_CURRENT = (126, 2)
PRESENT_VELOCITY = (128, 4)
PRESENT_POSITION = (132, 4)
EEPROM_END = 64  # addresses below are writable only with torque off

EXTENDED_POSITION_MODE = 4
TICKS_PER_REV = 4096
RPM_PER_UNIT = 0.229
HW_OVERLOAD, HW_OVERHEATING, HW_ELECTRICAL_SHOCK = 1 << 5, 1 << 2, 1 << 4


def crc16(data: bytes) -> int:
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    out = bytearray()
    for i, byte in enumerate(body):
        out.append(byte)
        if byte == 0xFD and i >= 2 and body[i - 2] == 0xFF and body[i - 1] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if body[i] == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF \
                and i + 1 < len(body) and body[i + 1] == 0xFD:
            i += 1  # drop the stuffed FD
        i += 1
    return bytes(out)


def packet(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    body = stuff(bytes([instruction]) + params)
    head = HEADER + bytes([servo_id]) + struct.pack("<H", len(body) + 2)
    data = head + body
    return data + struct.pack("<H", crc16(data))


def status(servo_id: int, error: int, params: bytes = b"") -> bytes:
    return packet(servo_id, STATUS, bytes([error]) + params)


class PacketError(Exception):
    pass


class PacketReader:
    """Finds packets in a byte stream: resynchronises on the header, checks the CRC."""

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.crc_errors = 0

    def feed(self, data: bytes) -> list[tuple[int, int, bytes]]:
        """(id, instruction, unstuffed parameters) of each whole packet."""
        self._buffer += data
        out = []
        while True:
            start = self._buffer.find(HEADER)
            if start < 0:
                del self._buffer[:-3]
                return out
            del self._buffer[:start]
            if len(self._buffer) < 7:
                return out
            (length,) = struct.unpack_from("<H", self._buffer, 5)
            end = 7 + length
            if len(self._buffer) < end:
                return out
            raw = bytes(self._buffer[:end])
            del self._buffer[:end]
            if crc16(raw[:-2]) != struct.unpack_from("<H", raw, end - 2)[0]:
                self.crc_errors += 1
                continue
            body = unstuff(raw[7:-2])
            out.append((raw[4], body[0], body[1:]))
