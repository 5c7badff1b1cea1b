"""The NatNet codec against hand-computed bytes, and round trips for NatNet 3.1, 4.1 and 4.2."""

from __future__ import annotations

import struct

import pytest

from drivers.natnet import protocol as nn

VERSIONS = [(3, 1, 0, 0), (4, 1, 0, 0), (4, 2, 0, 0)]


def test_header_and_keepalive_bytes() -> None:
    assert nn.packet(nn.NAT_KEEPALIVE) == b"\x0a\x00\x00\x00"  # id 10, 0 payload bytes, little-endian
    assert nn.split(b"\x07\x00\x02\x00ab") == (7, b"ab")
    with pytest.raises(nn.NatNetError, match="announces"):
        nn.split(b"\x07\x00\x05\x00ab")


def test_connect_carries_the_wanted_version() -> None:
    data = nn.connect((4, 1, 0, 0))
    message_id, payload = nn.split(data)
    assert message_id == nn.NAT_CONNECT and len(payload) == 271 and payload[:4] == b"Ping"
    assert nn.requested_version(payload) == (4, 1, 0, 0)
    assert nn.requested_version(b"Ping\0") is None  # natnet 0.3.0's short form


def test_server_info_layout() -> None:
    info = nn.ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 1_000_000_000, 1511, False)
    _, payload = nn.split(info.pack())
    assert payload[:6] == b"Motive" and payload[6:256] == bytes(250)
    assert payload[256:264] == bytes([3, 1, 0, 0, 4, 1, 0, 0])
    assert struct.unpack_from("<QH?", payload, 264) == (1_000_000_000, 1511, False)
    assert nn.ServerInfo.unpack(payload) == info


@pytest.mark.parametrize("version", VERSIONS)
def test_model_definitions_round_trip(version) -> None:
    bodies = [nn.RigidBodyDescription("UR10", 1), nn.RigidBodyDescription("HAND", 7, markers=((0.1, 0.2, 0.3),))]
    _, payload = nn.split(nn.model_definitions(bodies, version))
    decoded = nn.parse_model_definitions(payload, version)
    assert [(b.name, b.body_id) for b in decoded] == [("UR10", 1), ("HAND", 7)]
    assert decoded[1].markers[0] == pytest.approx((0.1, 0.2, 0.3))


@pytest.mark.parametrize("version", VERSIONS)
def test_frame_of_data_round_trip(version) -> None:
    frame = nn.Frame(42, (nn.RigidBody(1, (0.5, -0.25, 1.0), (0.0, 0.0, 0.70710678, 0.70710678), 0.0002, True),
                          nn.RigidBody(7, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0, False)),
                     12.5, 100, 200, 300, True)
    _, payload = nn.split(nn.frame_of_data(frame, version))
    decoded = nn.parse_frame_of_data(payload, version)
    assert decoded.frame_number == 42 and decoded.timestamp == 12.5 and decoded.models_changed
    assert (decoded.stamp_camera_mid_exposure, decoded.stamp_data_received, decoded.stamp_transmit) == (100, 200, 300)
    one, two = decoded.rigid_bodies
    assert one.body_id == 1 and one.valid and one.position == pytest.approx((0.5, -0.25, 1.0))
    assert one.quaternion == pytest.approx((0.0, 0.0, 0.70710678, 0.70710678)) and one.mean_error == pytest.approx(2e-4)
    assert two.body_id == 7 and not two.valid


def test_frame_bytes_by_hand_for_4_1() -> None:
    frame = nn.Frame(3, (nn.RigidBody(5, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0), 0.0, True),), 1.0)
    _, payload = nn.split(nn.frame_of_data(frame, (4, 1, 0, 0)))
    assert payload[:4] == struct.pack("<i", 3)
    assert payload[4:20] == struct.pack("<iiii", 0, 0, 0, 0)  # marker sets, legacy markers: count and size
    assert payload[20:28] == struct.pack("<ii", 1, 38)  # one rigid body of 38 bytes
    assert payload[28:66] == struct.pack("<i3f4ffh", 5, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1)


def test_a_truncated_frame_is_an_error_not_garbage() -> None:
    frame = nn.Frame(1, (nn.RigidBody(1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),), 0.0)
    _, payload = nn.split(nn.frame_of_data(frame, (4, 1, 0, 0)))
    with pytest.raises(nn.NatNetError, match="truncated"):
        nn.parse_frame_of_data(payload[:40], (4, 1, 0, 0))
