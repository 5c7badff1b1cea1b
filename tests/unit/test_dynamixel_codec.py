"""Dynamixel Protocol 2.0 packets against the manual's bytes, CRC check value and byte stuffing."""

from __future__ import annotations

from drivers.dynamixel import protocol as dx


def test_crc_check_value_and_the_manuals_ping() -> None:
    assert dx.crc16(b"123456789") == 0xFEE8  # CRC-16/BUYPASS
    assert dx.packet(1, dx.PING) == bytes.fromhex("FFFFFD0001030001194E")


def test_a_read_packet_and_its_status() -> None:
    data = dx.packet(1, dx.READ, bytes([132, 0, 4, 0]))  # present position, 4 bytes
    assert data[:8] == bytes.fromhex("FFFFFD0001070002")
    reader = dx.PacketReader()
    assert reader.feed(data) == [(1, dx.READ, bytes([132, 0, 4, 0]))]
    reply = dx.status(1, 0, (4096).to_bytes(4, "little"))
    assert reader.feed(reply) == [(1, dx.STATUS, b"\x00" + (4096).to_bytes(4, "little"))]


def test_byte_stuffing_round_trips_and_length_counts_the_stuffed_bytes() -> None:
    params = bytes([0x10, 0x00, 0xFF, 0xFF, 0xFD, 0x01])
    data = dx.packet(2, dx.WRITE, params)
    assert b"\xff\xff\xfd\xfd" in data[7:]  # one FD added inside the parameters
    assert int.from_bytes(data[5:7], "little") == 1 + len(params) + 1 + 2
    assert dx.PacketReader().feed(data) == [(2, dx.WRITE, params)]
    assert dx.unstuff(dx.stuff(params)) == params


def test_the_reader_resynchronises_after_noise_and_drops_a_bad_crc() -> None:
    good = dx.packet(1, dx.PING)
    bad = bytearray(dx.packet(1, dx.READ, b"\x84\x00\x04\x00"))
    bad[-1] ^= 0xFF
    reader = dx.PacketReader()
    found = reader.feed(b"\x00\x13\xff" + bytes(bad) + good[:5]) + reader.feed(good[5:])
    assert found == [(1, dx.PING, b"")] and reader.crc_errors == 1
