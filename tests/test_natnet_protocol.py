"""The NatNet codec (services.tracker_bridge.natnet_protocol): hand-written byte vectors,
seeded random round trips for NatNet 3.1 and 4.1, truncated and malformed packets."""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Callable
from typing import TypeVar

import numpy as np
import pytest

from services.tracker_bridge.natnet_protocol import (
    NAT_CONNECT,
    NAT_KEEPALIVE,
    NATNET_3_1,
    NATNET_4_1,
    AnalogDevice,
    Asset,
    Frame,
    LabeledMarker,
    MarkerSet,
    NatNetError,
    RigidBody,
    RigidBodyDescription,
    ServerInfo,
    Skeleton,
    Version,
    decode_connect,
    decode_frame,
    decode_frame_payload,
    decode_model_def,
    decode_packet,
    decode_server_info,
    encode_connect,
    encode_frame,
    encode_keepalive,
    encode_model_def,
    encode_packet,
    encode_server_info,
    frame_layout,
    motive_to_world_position,
    motive_to_world_quaternion,
    world_to_motive_position,
    world_to_motive_quaternion,
)
from shared.pose import matrix_from_quaternion

T = TypeVar("T")

# ---------------------------------------------------------------------------------------------
# hand-written vectors: bytes written from the layout in the module docstring, not by encoding.
# float32 LE: 1.0 = 0000803f, 2.0 = 00000040, -1.0 = 000080bf, 0.5 = 0000003f,
# 0.25 = 0000803e; float64 LE: 1.5 = 000000000000f83f, 2.0 = 0000000000000040.

VECTOR_3_1 = bytes.fromhex(
    "0700 8e00"  # NAT_FRAMEOFDATA, 142 payload bytes
    "05000000"  # frame number 5
    "00000000"  # marker sets: 0
    "00000000"  # legacy markers: 0
    "01000000"  # rigid bodies: 1
    "01000000"  # id 1
    "0000803f 00000040 000080bf"  # x y z = 1, 2, -1
    "00000000 00000000 00000000 0000803f"  # qx qy qz qw = 0, 0, 0, 1
    "0000003f"  # mean error 0.5
    "0100"  # params: tracking valid
    "00000000"  # skeletons: 0
    "01000000"  # labeled markers: 1
    "02000100"  # id = model 1 << 16 | marker 2
    "00000000 0000803f 00000000"  # x y z = 0, 1, 0
    "0000003f"  # size 0.5
    "0200"  # params 2 (point-cloud solved)
    "0000803e"  # residual 0.25
    "00000000"  # force plates: 0
    "00000000"  # devices: 0
    "00000000 00000000"  # timecode, timecode subframe
    "000000000000f83f"  # timestamp 1.5 s
    "6400000000000000"  # camera mid-exposure 100
    "c800000000000000"  # camera data received 200
    "2c01000000000000"  # transmit 300
    "0000"  # frame params
    "00000000"  # end of data
)
FRAME_3_1 = Frame(
    frame_number=5,
    rigid_bodies=(RigidBody(1, (1.0, 2.0, -1.0), (0.0, 0.0, 0.0, 1.0), 0.5, 1),),
    labeled_markers=(LabeledMarker(0x00010002, (0.0, 1.0, 0.0), 0.5, 2, 0.25),),
    timestamp=1.5,
    stamp_camera_mid_exposure=100,
    stamp_data_received=200,
    stamp_transmit=300,
)

VECTOR_4_1 = bytes.fromhex(
    "0700 b200"  # NAT_FRAMEOFDATA, 178 payload bytes
    "07000000"  # frame number 7
    "01000000 12000000"  # marker sets: 1, 18 bytes
    "6100"  # name "a"
    "01000000"  # 1 marker
    "0000803f 0000803f 0000803f"  # (1, 1, 1)
    "00000000 00000000"  # legacy markers: 0, 0 bytes
    "01000000 26000000"  # rigid bodies: 1, 38 bytes
    "02000000"  # id 2
    "0000003f 0000803e 00000040"  # x y z = 0.5, 0.25, 2
    "00000000 00000000 00000000 0000803f"  # identity
    "00000000"  # mean error 0
    "0000"  # params: tracking NOT valid
    "00000000 00000000"  # skeletons
    "00000000 00000000"  # assets
    "00000000 00000000"  # labeled markers
    "00000000 00000000"  # force plates
    "00000000 00000000"  # devices
    "01000000 02000000"  # timecode 1, subframe 2
    "0000000000000040"  # timestamp 2.0 s
    "e803000000000000"  # mid-exposure 1000
    "e903000000000000"  # data received 1001
    "ea03000000000000"  # transmit 1002
    "07000000 09000000"  # precision timestamp 7 s, fraction 9
    "0100"  # params: recording
    "00000000"  # end of data
)
FRAME_4_1 = Frame(
    frame_number=7,
    marker_sets=(MarkerSet("a", ((1.0, 1.0, 1.0),)),),
    rigid_bodies=(RigidBody(2, (0.5, 0.25, 2.0), (0.0, 0.0, 0.0, 1.0), 0.0, 0),),
    timecode=1,
    timecode_sub=2,
    timestamp=2.0,
    stamp_camera_mid_exposure=1000,
    stamp_data_received=1001,
    stamp_transmit=1002,
    precision_timestamp_secs=7,
    precision_timestamp_frac_secs=9,
    params=1,
)


@pytest.mark.parametrize(
    ("vector", "frame", "version"),
    [(VECTOR_3_1, FRAME_3_1, NATNET_3_1), (VECTOR_4_1, FRAME_4_1, NATNET_4_1)],
    ids=["3.1", "4.1"],
)
def test_hand_written_vector(vector: bytes, frame: Frame, version: Version) -> None:
    decoded = decode_frame(vector, version)
    assert decoded == frame
    assert encode_frame(frame, version) == vector
    rb = decoded.rigid_bodies[0]
    assert rb.valid == (version == NATNET_3_1)
    assert decoded.rigid_body(rb.id) is rb
    assert decoded.rigid_body(99) is None


def test_version_matters() -> None:
    """A 3.1 frame is not a 4.1 frame and vice versa (the strict end check)."""
    with pytest.raises(NatNetError):
        decode_frame(VECTOR_3_1, NATNET_4_1)
    with pytest.raises(NatNetError):
        decode_frame(VECTOR_4_1, NATNET_3_1)


# ---------------------------------------------------------------------------------------------
# seeded random round trips


def _f32(rng: random.Random, lo: float = -10.0, hi: float = 10.0) -> float:
    return float(struct.unpack("<f", struct.pack("<f", rng.uniform(lo, hi)))[0])


def _vec(rng: random.Random) -> tuple[float, float, float]:
    return (_f32(rng), _f32(rng), _f32(rng))


def _rb(rng: random.Random) -> RigidBody:
    q = (_f32(rng, -1, 1), _f32(rng, -1, 1), _f32(rng, -1, 1), _f32(rng, -1, 1))
    return RigidBody(
        rng.randint(-(2**31), 2**31 - 1), _vec(rng), q, _f32(rng, 0, 0.01), rng.randint(0, 0xFFFF)
    )


def _marker(rng: random.Random) -> LabeledMarker:
    return LabeledMarker(
        rng.randint(-(2**31), 2**31 - 1),
        _vec(rng),
        _f32(rng, 0, 0.05),
        rng.randint(0, 0xFFFF),
        _f32(rng, 0, 0.001),
    )


def _analog(rng: random.Random) -> AnalogDevice:
    channels = tuple(
        tuple(_f32(rng) for _ in range(rng.randint(0, 4))) for _ in range(rng.randint(0, 3))
    )
    return AnalogDevice(rng.randint(0, 100), channels)


def random_frame(rng: random.Random, version: Version) -> Frame:
    def few(make: Callable[[], T], most: int = 3) -> tuple[T, ...]:
        return tuple(make() for _ in range(rng.randint(0, most)))

    is_41 = frame_layout(version).assets

    def name() -> str:
        return "".join(rng.choice("abcXYZ_09 ") for _ in range(rng.randint(0, 12)))

    return Frame(
        frame_number=rng.randint(-(2**31), 2**31 - 1),
        marker_sets=few(lambda: MarkerSet(name(), few(lambda: _vec(rng), 5))),
        legacy_markers=few(lambda: _vec(rng)),
        rigid_bodies=few(lambda: _rb(rng), 4),
        skeletons=few(lambda: Skeleton(rng.randint(0, 9), few(lambda: _rb(rng))), 2),
        assets=few(
            lambda: Asset(rng.randint(0, 9), few(lambda: _rb(rng)), few(lambda: _marker(rng))), 2
        )
        if is_41
        else (),
        labeled_markers=few(lambda: _marker(rng), 6),
        force_plates=few(lambda: _analog(rng), 2),
        devices=few(lambda: _analog(rng), 2),
        timecode=rng.randint(0, 2**32 - 1),
        timecode_sub=rng.randint(0, 2**32 - 1),
        timestamp=rng.uniform(0, 1e5),
        stamp_camera_mid_exposure=rng.randint(0, 2**64 - 1),
        stamp_data_received=rng.randint(0, 2**64 - 1),
        stamp_transmit=rng.randint(0, 2**64 - 1),
        precision_timestamp_secs=rng.randint(0, 2**32 - 1) if is_41 else 0,
        precision_timestamp_frac_secs=rng.randint(0, 2**32 - 1) if is_41 else 0,
        params=rng.randint(0, 0xFFFF),
    )


@pytest.mark.parametrize("version", [NATNET_3_1, NATNET_4_1], ids=["3.1", "4.1"])
def test_random_round_trips(version: Version) -> None:
    rng = random.Random(20240611)
    for _ in range(200):
        frame = random_frame(rng, version)
        assert decode_frame(encode_frame(frame, version), version) == frame


@pytest.mark.parametrize("version", [Version(3, 0), Version(4, 0), Version(4, 2)])
def test_other_supported_versions(version: Version) -> None:
    rng = random.Random(7)
    frame = random_frame(rng, version)
    assert decode_frame(encode_frame(frame, version), version) == frame


@pytest.mark.parametrize("version", [Version(2, 9), Version(5, 0), Version(0, 0)])
def test_unsupported_versions(version: Version) -> None:
    with pytest.raises(NatNetError, match="not supported"):
        decode_frame(VECTOR_3_1, version)
    with pytest.raises(NatNetError, match="not supported"):
        encode_frame(FRAME_3_1, version)


def test_encoder_refuses_41_fields_in_31() -> None:
    with pytest.raises(NatNetError, match="assets"):
        encode_frame(Frame(1, assets=(Asset(1),)), NATNET_3_1)
    with pytest.raises(NatNetError, match="precision"):
        encode_frame(Frame(1, precision_timestamp_secs=3), NATNET_3_1)


# ---------------------------------------------------------------------------------------------
# truncated and malformed packets


@pytest.mark.parametrize("version", [NATNET_3_1, NATNET_4_1], ids=["3.1", "4.1"])
def test_truncated_frames_raise(version: Version) -> None:
    rng = random.Random(3)
    frame = random_frame(rng, version)
    while not (frame.marker_sets and frame.rigid_bodies and frame.labeled_markers):
        frame = random_frame(rng, version)
    packet = encode_frame(frame, version)
    payload = packet[4:]
    for cut in range(len(packet)):
        with pytest.raises(NatNetError, match="truncated"):
            decode_frame(packet[:cut], version)
    for cut in range(len(payload)):  # a consistent header over a short payload
        with pytest.raises(NatNetError):
            decode_frame(encode_packet(7, payload[:cut]), version)


def test_malformed_frames_raise() -> None:
    payload = bytearray(VECTOR_3_1[4:])
    with pytest.raises(NatNetError, match="after the end-of-data"):
        decode_frame_payload(bytes(payload) + b"\0", NATNET_3_1)
    bad = bytearray(payload)
    bad[12:16] = struct.pack("<i", -1)  # rigid body count
    with pytest.raises(NatNetError, match="count -1"):
        decode_frame_payload(bytes(bad), NATNET_3_1)
    bad = bytearray(payload)
    bad[12:16] = struct.pack("<i", 1000)
    with pytest.raises(NatNetError, match="truncated"):
        decode_frame_payload(bytes(bad), NATNET_3_1)
    with pytest.raises(NatNetError, match="expected NAT_FRAMEOFDATA"):
        decode_frame(encode_packet(NAT_KEEPALIVE, bytes(payload)), NATNET_3_1)


def test_malformed_41_section_sizes_raise() -> None:
    payload = bytearray(VECTOR_4_1[4:])
    bad = bytearray(payload)
    bad[8:12] = struct.pack("<i", 17)  # marker sets declare 17 bytes, hold 18
    with pytest.raises(NatNetError, match="marker sets"):
        decode_frame_payload(bytes(bad), NATNET_4_1)
    bad = bytearray(payload)
    bad[8:12] = struct.pack("<i", 1_000_000)
    with pytest.raises(NatNetError, match="truncated"):
        decode_frame_payload(bytes(bad), NATNET_4_1)
    bad = bytearray(payload)
    bad[42:46] = struct.pack("<i", 40)  # rigid bodies declare 40 bytes, hold 38
    with pytest.raises(NatNetError, match="rigid bodies"):
        decode_frame_payload(bytes(bad), NATNET_4_1)
    bad = bytearray(payload)
    bad[12:14] = b"ab"  # marker set name without its NUL
    bad[14:18] = b"cdef"
    with pytest.raises(NatNetError):
        decode_frame_payload(bytes(bad), NATNET_4_1)


def test_packet_header() -> None:
    with pytest.raises(NatNetError, match="header"):
        decode_packet(b"\x07")
    with pytest.raises(NatNetError, match="declares 5"):
        decode_packet(b"\x07\x00\x05\x00abc")
    # the SDK's requests carry one NUL more than declared: accepted
    assert decode_packet(encode_keepalive()) == (NAT_KEEPALIVE, b"")
    assert encode_keepalive() == bytes.fromhex("0a00000000")
    with pytest.raises(NatNetError, match="exceeds"):
        encode_packet(7, bytes(70000))


# ---------------------------------------------------------------------------------------------
# connect, server info, model definitions


def test_connect() -> None:
    packet = encode_connect(NATNET_4_1)
    assert len(packet) == 4 + 271
    assert packet[:4] == bytes.fromhex("0000 0f01")  # NAT_CONNECT, 271 bytes
    assert packet[4:8] == b"Ping"
    assert packet[4 + 264 : 4 + 270] == bytes([0, 4, 1, 0, 0, 0])
    assert packet[-1] == 0
    request = decode_connect(packet)
    assert request.app_name == "Ping"
    assert request.requested_version == NATNET_4_1
    legacy = decode_connect(encode_packet(NAT_CONNECT) + b"\0")
    assert legacy.requested_version is None


def test_server_info() -> None:
    info = ServerInfo(
        "Motive", Version(3, 1, 2, 0), NATNET_4_1, 10_000_000, 1511, True, "239.255.42.99"
    )
    packet = encode_server_info(info)
    assert len(packet) == 4 + 279
    assert packet[4 + 256 : 4 + 264] == bytes([3, 1, 2, 0, 4, 1, 0, 0])
    assert decode_server_info(packet) == info
    legacy = encode_packet(1, packet[4 : 4 + 264])
    assert decode_server_info(legacy) == ServerInfo("Motive", Version(3, 1, 2, 0), NATNET_4_1)
    with pytest.raises(NatNetError, match="truncated"):
        decode_server_info(encode_packet(1, packet[4:200]))
    with pytest.raises(NatNetError, match="truncated"):
        decode_server_info(encode_packet(1, packet[4:270]))


@pytest.mark.parametrize("version", [NATNET_3_1, Version(4, 0), NATNET_4_1, Version(4, 2)])
def test_model_def_round_trip(version: Version) -> None:
    names = version.major >= 4
    bodies = (
        RigidBodyDescription(1, "robot"),
        RigidBodyDescription(
            7,
            "box",
            parent_id=1,
            offset=(0.5, 0.0, -1.0),
            orientation=(0.0, 0.0, 0.0, 1.0),
            markers=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
            active_labels=(3, 4),
            marker_names=("m1", "m2") if names else (),
        ),
    )
    assert decode_model_def(encode_model_def(bodies, version), version) == bodies


def test_model_def_skips_other_datasets_in_41() -> None:
    packet = encode_model_def([RigidBodyDescription(2, "r")], NATNET_4_1)
    payload = bytearray(packet[4:])
    payload[0:4] = struct.pack("<i", 2)
    payload += struct.pack("<ii", 5, 3) + b"xyz"  # a camera description we do not parse
    assert decode_model_def(encode_packet(5, bytes(payload)), NATNET_4_1) == (
        RigidBodyDescription(2, "r"),
    )
    with pytest.raises(NatNetError):
        decode_model_def(encode_packet(5, bytes(payload[:-1])), NATNET_4_1)


# ---------------------------------------------------------------------------------------------
# Motive's Y-up axes


def test_yup_mapping_values() -> None:
    # world z (up) is Motive's y; world y is Motive's -z
    assert world_to_motive_position((1.0, 2.0, 3.0)) == (1.0, 3.0, -2.0)
    assert motive_to_world_position((1.0, 3.0, -2.0)) == (1.0, 2.0, 3.0)
    s = math.sqrt(0.5)
    yaw90_world = (0.0, 0.0, s, s)  # about world z
    assert world_to_motive_quaternion(yaw90_world) == (0.0, s, -0.0, s)  # about Motive y


def test_yup_mapping_is_a_proper_conjugation() -> None:
    """M_w = C M_m C^T with C = Rx(+90 deg), for positions and orientations alike."""
    c = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    assert np.linalg.det(c) == pytest.approx(1.0)
    rng = np.random.default_rng(1)
    for _ in range(50):
        p_m: list[float] = rng.normal(size=3).tolist()
        q = rng.normal(size=4)
        q_m: list[float] = (q / np.linalg.norm(q)).tolist()
        np.testing.assert_allclose(np.array(motive_to_world_position(p_m)), c @ p_m, atol=1e-12)
        m_w = matrix_from_quaternion(motive_to_world_quaternion(q_m))
        np.testing.assert_allclose(m_w, c @ matrix_from_quaternion(q_m) @ c.T, atol=1e-12)
        assert world_to_motive_quaternion(motive_to_world_quaternion(q_m)) == tuple(q_m)
        assert world_to_motive_position(motive_to_world_position(p_m)) == tuple(p_m)
