"""Protocol 2.0 framing: the e-Manual vectors, CRC against a bitwise reference, stuffing."""

from __future__ import annotations

import numpy as np
import pytest
from dynamixel_sdk import PacketHandler

from services.servo_driver import dxl_protocol as dp

PING_1 = bytes.fromhex("FF FF FD 00 01 03 00 01 19 4E")
WRITE_GOAL_512_1 = bytes.fromhex("FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89")


def _crc_bitwise(data: bytes) -> int:
    crc = 0
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def test_manual_vectors_build() -> None:
    assert dp.build_instruction(1, dp.INST_PING) == PING_1
    params = bytes((0x74, 0x00)) + (512).to_bytes(4, "little")
    assert dp.build_instruction(1, dp.INST_WRITE, params) == WRITE_GOAL_512_1


def test_manual_vectors_crc_and_parse() -> None:
    assert dp.crc16(PING_1[:-2]) == 0x4E19
    assert dp.crc16(WRITE_GOAL_512_1[:-2]) == 0x89CA
    p = dp.parse_packet(WRITE_GOAL_512_1)
    assert (p.id, p.instruction, p.error) == (1, dp.INST_WRITE, None)
    assert p.params == bytes((0x74, 0, 0, 2, 0, 0))


def test_crc_matches_bitwise_and_sdk_on_random_data() -> None:
    rng = np.random.default_rng(11)
    sdk = PacketHandler(2.0)
    for _ in range(200):
        data = rng.integers(0, 256, int(rng.integers(0, 64))).astype(np.uint8).tobytes()
        assert dp.crc16(data) == _crc_bitwise(data) == sdk.updateCRC(0, list(data), len(data))


def test_status_packet_round_trip() -> None:
    frame = dp.build_status(7, dp.ERR_ACCESS | dp.ERR_ALERT, b"\x01\x02")
    p = dp.parse_packet(frame)
    assert p.is_status and p.id == 7 and p.error == 0x87 and p.params == b"\x01\x02"
    assert dp.error_text(0x87) == "access error, alert"
    assert dp.error_text(0) == ""


def test_stuffing_known_case() -> None:
    assert dp.stuff(b"\x03\xff\xff\xfd\x01") == b"\x03\xff\xff\xfd\xfd\x01"
    assert dp.unstuff(b"\x03\xff\xff\xfd\xfd\x01") == b"\x03\xff\xff\xfd\x01"
    assert dp.stuff(b"\xff\xff\xfd\xfd") == b"\xff\xff\xfd\xfd\xfd"
    with pytest.raises(dp.PacketError):
        dp.unstuff(b"\xff\xff\xfd\x01")


def _nasty_payload(rng: np.random.Generator) -> bytes:
    """Random bytes rich in FF and FD, so that FF FF FD occurs often."""
    n = int(rng.integers(0, 80))
    pool = np.array([0xFF, 0xFD, 0x00, 0x01, 0xFE], dtype=np.uint8)
    mix = np.where(rng.random(n) < 0.7, rng.choice(pool, n), rng.integers(0, 256, n))
    return mix.astype(np.uint8).tobytes()


def test_stuffing_round_trips_and_leaves_no_header() -> None:
    rng = np.random.default_rng(5)
    stuffed_some = 0
    for _ in range(500):
        body = _nasty_payload(rng)
        wire = dp.stuff(body)
        assert dp.unstuff(wire) == body
        stuffed_some += wire != body
        frame = dp.build_instruction(3, dp.INST_WRITE, body)
        assert dp.HEADER not in frame[4:]
        p = dp.parse_packet(frame)
        assert p.params == body and p.id == 3
    assert stuffed_some > 20


def test_stuffing_agrees_with_the_sdk() -> None:
    rng = np.random.default_rng(9)
    sdk = PacketHandler(2.0)
    for _ in range(200):
        body = bytes((dp.INST_WRITE,)) + _nasty_payload(rng)
        n = len(body) + 2
        pkt = [0xFF, 0xFF, 0xFD, 0x00, 1, n & 0xFF, n >> 8, *body, 0, 0]
        out = sdk.addStuffing(pkt)
        length = out[5] | out[6] << 8
        assert bytes(out[7 : 7 + length - 2]) == dp.stuff(body)


def test_parse_rejects_bad_frames() -> None:
    bad_crc = PING_1[:-1] + b"\x00"
    for frame in (bad_crc, PING_1[:-1], b"\x00" + PING_1[1:], PING_1[:5] + b"\x09" + PING_1[6:]):
        with pytest.raises(dp.PacketError):
            dp.parse_packet(frame)


def test_stream_splits_resyncs_and_reports_bad_crc() -> None:
    rng = np.random.default_rng(2)
    frames = [dp.build_instruction(i, dp.INST_WRITE, _nasty_payload(rng)) for i in range(1, 9)]
    corrupt = frames[3][:-1] + bytes(((frames[3][-1] ^ 1),))
    data = b"\x00\xff\x17" + b"".join(frames[:3]) + corrupt + b"".join(frames[4:])
    stream = dp.PacketStream()
    items: list[dp.Packet | dp.PacketError] = []
    cuts = sorted(rng.integers(0, len(data), 12).tolist())
    for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True):
        items.extend(stream.feed(data[a:b]))
    good = [i for i in items if isinstance(i, dp.Packet)]
    assert [p.id for p in good] == [1, 2, 3, 5, 6, 7, 8]
    assert any(isinstance(i, dp.PacketError) and "CRC" in str(i) for i in items)
    assert stream.pending == 0


def test_stream_drop_partial() -> None:
    stream = dp.PacketStream()
    assert stream.feed(PING_1[:6]) == []
    assert stream.pending == 6
    assert stream.drop_partial() == 6
    assert [p.id for p in stream.feed(PING_1) if isinstance(p, dp.Packet)] == [1]
