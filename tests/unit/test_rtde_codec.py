"""The RTDE codec against hand-computed bytes, and round trips of every message."""

from __future__ import annotations

import struct

import pytest

from drivers.ur import rtde


def test_request_protocol_version_bytes() -> None:
    # size 5 (3 header + 2), type 'V', version 2, all big-endian
    assert rtde.request_protocol_version() == b"\x00\x05V\x00\x02"
    assert rtde.accepted(rtde.REQUEST_PROTOCOL_VERSION, True) == b"\x00\x04V\x01"


def test_controller_version_bytes() -> None:
    data = rtde.controller_version(5, 11, 1, 108318)
    assert data[:3] == b"\x00\x13v"  # 3 + 16 bytes
    assert data[3:] == bytes.fromhex("00000005" "0000000b" "00000001" "0001a71e")
    assert rtde.parse_controller_version(data[3:]) == (5, 11, 1, 108318)


def test_setup_outputs_bytes_and_a_trailing_comma() -> None:
    data = rtde.setup_outputs(["timestamp", "actual_q"], 125.0)
    assert data[:3] == struct.pack(">HB", 3 + 8 + len("timestamp,actual_q"), ord("O"))
    assert data[3:11] == bytes.fromhex("405f400000000000")  # 125.0 as a big-endian double
    assert data[11:] == b"timestamp,actual_q"
    assert rtde.parse_setup_outputs(data[3:]) == (125.0, ["timestamp", "actual_q"])
    # ur_rtde ends its list with a comma: no empty name comes of it
    assert rtde.parse_setup_outputs(data[3:] + b",")[1] == ["timestamp", "actual_q"]


def test_setup_reply_round_trip() -> None:
    data = rtde.setup_reply(rtde.CONTROL_PACKAGE_SETUP_INPUTS, 3, ["INT32", "DOUBLE"])
    assert data == b"\x00\x10I\x03INT32,DOUBLE"
    assert rtde.parse_setup_reply(data[3:]) == (3, ["INT32", "DOUBLE"])


def test_data_package_bytes_and_round_trip() -> None:
    recipe = rtde.Recipe(1, ("timestamp", "actual_q", "robot_mode", "safety_status_bits"),
                         ("DOUBLE", "VECTOR6D", "INT32", "UINT32"))
    values = {"timestamp": 1.5, "actual_q": [0.0, -1.0, 2.0, 0.5, -0.25, 3.0], "robot_mode": 7,
              "safety_status_bits": 4}
    data = recipe.pack(values)
    assert data[:3] == struct.pack(">HB", 3 + 1 + 8 + 48 + 4 + 4, ord("U"))
    assert data[3] == 1
    assert data[4:12] == struct.pack(">d", 1.5)
    assert data[-8:] == b"\x00\x00\x00\x07\x00\x00\x00\x04"
    decoded = recipe.unpack(data[3:])
    assert decoded == {**values, "actual_q": tuple(values["actual_q"])}


def test_the_flat_package_is_the_named_one() -> None:
    """The control loop's fast paths (pack_values, unpack_flat, offsets) against pack and unpack."""
    recipe = rtde.Recipe(4, ("timestamp", "actual_q", "robot_mode", "safety_status_bits"),
                         ("DOUBLE", "VECTOR6D", "INT32", "UINT32"))
    values = {"timestamp": 2.25, "actual_q": [0.5, -1.0, 2.0, 0.25, -0.75, 3.0], "robot_mode": 7,
              "safety_status_bits": 6}
    assert recipe.pack_values(2.25, 0.5, -1.0, 2.0, 0.25, -0.75, 3.0, 7, 6) == recipe.pack(values)
    flat = recipe.unpack_flat(recipe.pack(values)[3:])
    at = recipe.offsets()
    assert flat[0] == 4 and at == {"timestamp": 1, "actual_q": 2, "robot_mode": 8, "safety_status_bits": 9}
    assert flat[at["actual_q"]:at["actual_q"] + 6] == tuple(values["actual_q"]) and flat[at["robot_mode"]] == 7
    with pytest.raises(rtde.ProtocolError, match="for recipe 4, expected 5"):
        rtde.Recipe(5, recipe.names, recipe.types).unpack_flat(recipe.pack(values)[3:])


def test_a_data_package_of_the_wrong_size_or_recipe_is_refused() -> None:
    recipe = rtde.Recipe(2, ("input_int_register_0",), ("INT32",))
    with pytest.raises(rtde.ProtocolError, match="bytes"):
        recipe.unpack(b"\x02\x00\x00")
    with pytest.raises(rtde.ProtocolError, match="recipe 3"):
        recipe.unpack(b"\x03\x00\x00\x00\x09")
    with pytest.raises(rtde.ProtocolError, match="6 values"):
        rtde.Recipe(1, ("actual_q",), ("VECTOR6D",)).pack({"actual_q": [1.0, 2.0]})


def test_a_refused_field_makes_no_recipe() -> None:
    with pytest.raises(rtde.ProtocolError, match="not_a_field"):
        rtde.Recipe(1, ("timestamp", "not_a_field"), ("DOUBLE", rtde.NOT_FOUND))


def test_the_packet_reader_splits_and_joins_at_any_boundary() -> None:
    stream = (rtde.request_protocol_version() + rtde.controller_version(3, 15, 7, 1)
              + rtde.text_message("hello", "tester", 2))
    for cut in range(1, len(stream)):
        reader = rtde.PacketReader()
        packets = reader.feed(stream[:cut]) + reader.feed(stream[cut:])
        assert [kind for kind, _ in packets] == [ord("V"), ord("v"), ord("M")]
        assert rtde.parse_text_message(packets[2][1]) == ("hello", "tester", 2)
    with pytest.raises(rtde.ProtocolError):
        rtde.PacketReader().feed(b"\x00\x01U")
    # one whole packet a read (the stream's usual case) takes a short way: the same packets
    reader = rtde.PacketReader()
    one = rtde.controller_version(5, 11, 0, 3)
    assert reader.feed(one) == [(ord("v"), one[3:])]
    assert reader.feed(one[:5]) == [] and reader.feed(one[5:] + one) == [(ord("v"), one[3:])] * 2


def test_every_known_field_has_a_packable_type() -> None:
    for table in (rtde.OUTPUT_FIELDS, rtde.INPUT_FIELDS):
        for name, kind in table.items():
            assert kind in rtde.TYPE_FORMATS, name
    assert rtde.OUTPUT_FIELDS["output_int_register_0"] == "INT32"
    assert rtde.INPUT_FIELDS["input_double_register_47"] == "DOUBLE"
