"""The XM430 bus emulator on a pty: every instruction as raw bytes and through dynamixel-sdk,
the e-Manual's packet examples, the control table rules, the watchdog, the motion model and
the fault injection."""

from __future__ import annotations

import contextlib
import os
import select
import termios
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import pytest
from dynamixel_sdk import (
    COMM_RX_CORRUPT,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    GroupBulkRead,
    GroupBulkWrite,
    GroupSyncRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)

from services.servo_driver import dxl_protocol as dp
from services.servo_driver.dxl_units import to_signed, to_unsigned
from services.servo_driver.xm430_emulator import ROBOT_SERVOS, XM430Bus

# e-Manual, protocol 2.0 examples (ping / read Present Position of ID 1, write Goal Position)
PING_1 = bytes.fromhex("FF FF FD 00 01 03 00 01 19 4E")
PING_1_STATUS = bytes.fromhex("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D")  # 1030, fw 38
READ_POS_1 = bytes.fromhex("FF FF FD 00 01 07 00 02 84 00 04 00 1D 15")
READ_POS_1_STATUS = bytes.fromhex("FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0")  # 166
WRITE_GOAL_512_1 = bytes.fromhex("FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89")
WRITE_OK_STATUS_1 = dp.build_status(1, 0)


class FakeClock:
    """A clock the test moves by hand (s)."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class Raw:
    """The driver's end of the pty, byte by byte."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.fd)
        self.stream = dp.PacketStream()
        self.raw = bytearray()

    def send(self, frame: bytes) -> None:
        os.write(self.fd, frame)

    def recv(self, n: int = 1, timeout: float = 2.0) -> list[dp.Packet]:
        out: list[dp.Packet] = []
        end = time.monotonic() + timeout
        while len(out) < n:
            left = end - time.monotonic()
            if left <= 0:
                break
            r, _, _ = select.select([self.fd], [], [], left)
            if r:
                data = os.read(self.fd, 4096)
                self.raw.extend(data)
                out.extend(p for p in self.stream.feed(data) if isinstance(p, dp.Packet))
        return out

    def exchange(self, frame: bytes) -> bytes:
        """Send ``frame``, return the raw bytes of the one reply."""
        self.raw.clear()
        self.send(frame)
        assert len(self.recv(1)) == 1
        return bytes(self.raw)

    def no_reply(self, frame: bytes, probe_id: int) -> bool:
        """Send ``frame``, then a ping and a 2-byte read to ``probe_id``: True when the first
        two replies are the ping's and the read's, i.e. ``frame`` got none (the emulator
        answers in order)."""
        self.send(frame)
        self.send(dp.build_instruction(probe_id, dp.INST_PING))
        self.send(dp.build_instruction(probe_id, dp.INST_READ, bytes((0, 0, 2, 0))))
        got = self.recv(2)
        return [(p.id, len(p.params)) for p in got] == [(probe_id, 3), (probe_id, 2)]

    def close(self) -> None:
        os.close(self.fd)


@pytest.fixture
def bus() -> Iterator[XM430Bus]:
    with XM430Bus() as b:
        yield b


@pytest.fixture
def raw(bus: XM430Bus) -> Iterator[Raw]:
    r = Raw(bus.port)
    yield r
    r.close()


class Sdk:
    def __init__(self, path: str) -> None:
        self.port = PortHandler(path)
        assert self.port.openPort()
        assert self.port.setBaudRate(4_000_000)
        self.ph = PacketHandler(2.0)

    def close(self) -> None:
        self.port.closePort()


@pytest.fixture
def sdk(bus: XM430Bus) -> Iterator[Sdk]:
    s = Sdk(bus.port)
    yield s
    s.close()


# -- raw bytes --------------------------------------------------------------------------------


def test_manual_ping_and_read_examples_byte_for_byte() -> None:
    with XM430Bus({1: 1030}) as bus:
        bus.set_register(1, "firmware_version", 38)
        bus.set_present(1, position=166)
        r = Raw(bus.port)
        try:
            assert r.exchange(PING_1) == PING_1_STATUS
            assert r.exchange(READ_POS_1) == READ_POS_1_STATUS
            assert r.exchange(WRITE_GOAL_512_1) == WRITE_OK_STATUS_1
            assert bus.register(1, "goal_position") == 512
        finally:
            r.close()


def test_raw_instructions(bus: XM430Bus, raw: Raw) -> None:
    # write torque (64) on id 6, read it back
    raw.send(dp.build_instruction(6, dp.INST_WRITE, bytes((64, 0, 1))))
    (st,) = raw.recv()
    assert (st.id, st.error, st.params) == (6, 0, b"")
    raw.send(dp.build_instruction(6, dp.INST_READ, bytes((64, 0, 1, 0))))
    (st,) = raw.recv()
    assert st.params == b"\x01"
    # sync write Goal Position (116) to 6 and 1: no reply, then sync read them back in order
    data = bytes((116, 0, 4, 0, 6)) + (2100).to_bytes(4, "little") + bytes((1,))
    data += (1900).to_bytes(4, "little")
    assert raw.no_reply(dp.build_instruction(dp.BROADCAST_ID, dp.INST_SYNC_WRITE, data), 6)
    raw.send(dp.build_instruction(dp.BROADCAST_ID, dp.INST_SYNC_READ, bytes((116, 0, 4, 0, 1, 6))))
    a, b = raw.recv(2)
    assert (a.id, int.from_bytes(a.params, "little")) == (1, 1900)
    assert (b.id, int.from_bytes(b.params, "little")) == (6, 2100)
    # bulk read: id 4 model number (0, 2 bytes), id 3 operating mode (11, 1 byte)
    raw.send(
        dp.build_instruction(
            dp.BROADCAST_ID, dp.INST_BULK_READ, bytes((4, 0, 0, 2, 0, 3, 11, 0, 1, 0))
        )
    )
    a, b = raw.recv(2)
    assert (a.id, int.from_bytes(a.params, "little")) == (4, 1030)
    assert (b.id, b.params) == (3, b"\x03")
    # bulk write: LED (65) of 4 and 3, no reply
    bw = bytes((4, 65, 0, 1, 0, 1, 3, 65, 0, 1, 0, 1))
    assert raw.no_reply(dp.build_instruction(dp.BROADCAST_ID, dp.INST_BULK_WRITE, bw), 3)
    assert bus.register(4, "led") == 1 and bus.register(3, "led") == 1
    # reg write + action
    raw.send(dp.build_instruction(5, dp.INST_REG_WRITE, bytes((65, 0, 1))))
    assert raw.recv()[0].error == 0
    assert bus.register(5, "led") == 0 and bus.register(5, "registered_instruction") == 1
    assert raw.no_reply(dp.build_instruction(dp.BROADCAST_ID, dp.INST_ACTION), 5)
    assert bus.register(5, "led") == 1
    # reboot: a status packet, then the RAM area is back to its defaults
    raw.send(dp.build_instruction(5, dp.INST_REBOOT))
    assert raw.recv()[0].error == 0
    assert bus.register(5, "led") == 0
    # unknown instruction to one id: instruction error
    raw.send(dp.build_instruction(2, 0x7E))
    assert raw.recv()[0].error == dp.ERR_INSTRUCTION


def test_broadcast_ping_answers_in_id_order(bus: XM430Bus, raw: Raw) -> None:
    raw.send(dp.build_instruction(dp.BROADCAST_ID, dp.INST_PING))
    got = raw.recv(6)
    assert [p.id for p in got] == sorted(ROBOT_SERVOS)
    assert {p.id: int.from_bytes(p.params[:2], "little") for p in got} == ROBOT_SERVOS


def test_bad_crc_and_absent_ids_get_no_reply(bus: XM430Bus, raw: Raw) -> None:
    bad = PING_1[:-1] + bytes((PING_1[-1] ^ 0xFF,))
    assert raw.no_reply(bad, 1)
    assert raw.no_reply(dp.build_instruction(77, dp.INST_PING), 1)
    assert raw.no_reply(b"\x00\x13\xff\xff", 1)  # line noise
    assert bus.stats()["bad_packets"] >= 1


def test_byte_stuffed_write_arrives_intact(bus: XM430Bus, raw: Raw) -> None:
    # Goal Position bytes FF FF FD 00 = -2 * 2^24 + ...: needs stuffing on the wire
    bus.set_register(4, "operating_mode", 4)
    frame = dp.build_instruction(4, dp.INST_WRITE, bytes((116, 0, 0xFF, 0xFF, 0xFD, 0x00)))
    assert frame.count(b"\xff\xff\xfd\xfd") == 1
    raw.send(frame)
    # 0x00FDFFFF = 16646143 is beyond the extended range: a limit error, nothing written
    assert raw.recv()[0].error == dp.ERR_DATA_LIMIT
    ok = dp.build_instruction(4, dp.INST_WRITE, bytes((20, 0, 0xFF, 0xFF, 0xFD, 0x00)))
    raw.send(ok)  # Homing Offset, EEPROM, torque off: accepted
    assert raw.recv()[0].error == 0
    assert bus.register(4, "homing_offset") == 0x00FDFFFF


# -- through the SDK ---------------------------------------------------------------------------


def test_sdk_ping_read_write(bus: XM430Bus, sdk: Sdk) -> None:
    port, ph = sdk.port, sdk.ph
    for dxl_id, model in ROBOT_SERVOS.items():
        assert ph.ping(port, dxl_id) == (model, COMM_SUCCESS, 0)
    assert ph.read2ByteTxRx(port, 4, 0) == (1030, COMM_SUCCESS, 0)
    assert ph.read1ByteTxRx(port, 4, 8) == (6, COMM_SUCCESS, 0)  # baud code 6 = 4 Mbit/s
    assert ph.read1ByteTxRx(port, 4, 6)[0] > 0  # firmware version
    assert ph.write1ByteTxRx(port, 4, 11, 1) == (COMM_SUCCESS, 0)
    assert ph.write4ByteTxRx(port, 4, 44, 1023) == (COMM_SUCCESS, 0)
    assert ph.write2ByteTxRx(port, 4, 84, 640) == (COMM_SUCCESS, 0)
    assert ph.read4ByteTxRx(port, 4, 44) == (1023, COMM_SUCCESS, 0)
    assert ph.read2ByteTxRx(port, 4, 84) == (640, COMM_SUCCESS, 0)
    assert ph.write4ByteTxRx(port, 4, 104, to_unsigned(-300, 32)) == (COMM_SUCCESS, 0)
    value, result, _ = ph.read4ByteTxRx(port, 4, 104)
    assert result == COMM_SUCCESS and to_signed(value, 32) == -300
    assert ph.read1ByteTxRx(port, 99, 0)[1] == COMM_RX_TIMEOUT
    assert ph.broadcastPing(port)[0] == {i: [m, 48] for i, m in ROBOT_SERVOS.items()}


def test_sdk_group_sync_write_and_read(bus: XM430Bus, sdk: Sdk) -> None:
    port, ph = sdk.port, sdk.ph
    ids = [6, 1, 2, 5]
    w = GroupSyncWrite(port, ph, 116, 4)
    for k, dxl_id in enumerate(ids):
        assert w.addParam(dxl_id, list((1500 + 100 * k).to_bytes(4, "little")))
    assert w.txPacket() == COMM_SUCCESS
    r = GroupSyncRead(port, ph, 116, 4)
    for dxl_id in ids:
        r.addParam(dxl_id)
    assert r.txRxPacket() == COMM_SUCCESS
    assert [r.getData(i, 116, 4) for i in ids] == [1500, 1600, 1700, 1800]
    # the driver's read: current, velocity, position in one 10-byte block from 126
    bus.set_present(6, position=-5)  # torque off: it stays there
    fast = GroupSyncRead(port, ph, 126, 10)
    for dxl_id in ROBOT_SERVOS:
        fast.addParam(dxl_id)
    assert fast.txRxPacket() == COMM_SUCCESS
    assert to_signed(fast.getData(6, 126, 2), 16) == 0
    assert to_signed(fast.getData(6, 128, 4), 32) == 0
    assert to_signed(fast.getData(6, 132, 4), 32) == -5
    assert fast.getData(4, 132, 4) == 2048


def test_sdk_bulk_read_and_write(bus: XM430Bus, sdk: Sdk) -> None:
    port, ph = sdk.port, sdk.ph
    bw = GroupBulkWrite(port, ph)
    assert bw.addParam(4, 65, 1, [1])
    assert bw.addParam(6, 84, 2, [0x20, 0x03])
    assert bw.txPacket() == COMM_SUCCESS
    br = GroupBulkRead(port, ph)
    assert br.addParam(4, 65, 1)
    assert br.addParam(6, 84, 2)
    assert br.addParam(3, 0, 2)
    assert br.txRxPacket() == COMM_SUCCESS
    assert br.getData(4, 65, 1) == 1
    assert br.getData(6, 84, 2) == 800
    assert br.getData(3, 0, 2) == 1030


def test_sdk_reboot_resets_ram_and_errors(bus: XM430Bus, sdk: Sdk) -> None:
    port, ph = sdk.port, sdk.ph
    assert ph.write1ByteTxRx(port, 2, 11, 4) == (COMM_SUCCESS, 0)  # EEPROM: kept
    assert ph.write1ByteTxRx(port, 2, 64, 1) == (COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 2, 65, 1) == (COMM_SUCCESS, 0)
    bus.set_hardware_error(2, 0x04)
    assert ph.read1ByteTxRx(port, 2, 70) == (0x04, COMM_SUCCESS, dp.ERR_ALERT)
    assert ph.reboot(port, 2) == (COMM_SUCCESS, dp.ERR_ALERT)
    assert ph.read1ByteTxRx(port, 2, 64) == (0, COMM_SUCCESS, 0)
    assert ph.read1ByteTxRx(port, 2, 65) == (0, COMM_SUCCESS, 0)
    assert ph.read1ByteTxRx(port, 2, 70) == (0, COMM_SUCCESS, 0)
    assert ph.read1ByteTxRx(port, 2, 11) == (4, COMM_SUCCESS, 0)


# -- control table rules -----------------------------------------------------------------------


def test_eeprom_writable_only_with_torque_off(bus: XM430Bus, sdk: Sdk) -> None:
    port, ph = sdk.port, sdk.ph
    assert ph.write1ByteTxRx(port, 6, 64, 1) == (COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 6, 11, 4) == (COMM_SUCCESS, dp.ERR_ACCESS)
    assert ph.write4ByteTxRx(port, 6, 44, 100) == (COMM_SUCCESS, dp.ERR_ACCESS)
    assert bus.register(6, "operating_mode") == 3 and bus.register(6, "velocity_limit") == 200
    assert ph.write2ByteTxRx(port, 6, 84, 700) == (COMM_SUCCESS, 0)  # RAM is fine
    assert ph.write1ByteTxRx(port, 6, 64, 0) == (COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 6, 11, 4) == (COMM_SUCCESS, 0)
    assert bus.register(6, "operating_mode") == 4


def test_read_only_and_out_of_range_writes_refused(bus: XM430Bus, sdk: Sdk) -> None:
    port, ph = sdk.port, sdk.ph
    assert ph.write2ByteTxRx(port, 1, 0, 5) == (COMM_SUCCESS, dp.ERR_ACCESS)  # model number
    assert ph.write4ByteTxRx(port, 1, 132, 5) == (COMM_SUCCESS, dp.ERR_ACCESS)  # present pos
    assert ph.write1ByteTxRx(port, 1, 66, 5) == (COMM_SUCCESS, dp.ERR_ACCESS)  # reserved
    assert ph.write1ByteTxRx(port, 1, 11, 2) == (COMM_SUCCESS, dp.ERR_DATA_RANGE)
    assert ph.write1ByteTxRx(port, 1, 98, 200) == (COMM_SUCCESS, dp.ERR_DATA_RANGE)
    # Goal Position outside the position limits in position mode: limit error, not written
    assert ph.write4ByteTxRx(port, 1, 52, 1000) == (COMM_SUCCESS, 0)
    assert ph.write4ByteTxRx(port, 1, 116, 900) == (COMM_SUCCESS, dp.ERR_DATA_LIMIT)
    assert ph.write4ByteTxRx(port, 1, 116, 1100) == (COMM_SUCCESS, 0)
    # Goal Velocity beyond the Velocity Limit
    assert ph.write1ByteTxRx(port, 4, 11, 1) == (COMM_SUCCESS, 0)
    assert ph.write4ByteTxRx(port, 4, 104, 331) == (COMM_SUCCESS, dp.ERR_DATA_LIMIT)
    assert ph.write4ByteTxRx(port, 4, 104, to_unsigned(-330, 32)) == (COMM_SUCCESS, 0)
    assert bus.register(4, "goal_velocity") == -330


def test_id_change_and_status_return_level(bus: XM430Bus, sdk: Sdk) -> None:
    port, ph = sdk.port, sdk.ph
    assert ph.write1ByteTxRx(port, 5, 7, 9) == (COMM_SUCCESS, 0)
    assert ph.ping(port, 9)[1] == COMM_SUCCESS
    assert ph.ping(port, 5)[1] == COMM_RX_TIMEOUT
    ph.write1ByteTxRx(port, 9, 68, 1)  # takes effect at once: no status packet for it
    # level 1: reads still answered, writes not
    assert ph.read1ByteTxRx(port, 9, 68) == (1, COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 9, 65, 1)[0] == COMM_RX_TIMEOUT
    assert bus.register(9, "led") == 1


# -- bus watchdog, motion, external motion -----------------------------------------------------


def test_bus_watchdog_fires_refuses_goals_and_rearms() -> None:
    clock = FakeClock()
    with XM430Bus({4: 1030}, clock=clock) as bus:
        s = Sdk(bus.port)
        port, ph = s.port, s.ph
        try:
            assert ph.write1ByteTxRx(port, 4, 11, 1) == (COMM_SUCCESS, 0)
            assert ph.write1ByteTxRx(port, 4, 64, 1) == (COMM_SUCCESS, 0)
            assert ph.write4ByteTxRx(port, 4, 104, 150) == (COMM_SUCCESS, 0)
            assert ph.write1ByteTxRx(port, 4, 98, 5) == (COMM_SUCCESS, 0)  # 100 ms
            clock.t += 0.09
            bus.step()
            assert bus.register(4, "bus_watchdog") == 5
            assert bus.servo(4).velocity > 140
            clock.t += 0.02  # 110 ms of silence
            bus.step()
            assert bus.register(4, "bus_watchdog") == -1
            assert ph.read1ByteTxRx(port, 4, 98) == (0xFF, COMM_SUCCESS, 0)
            assert bus.goals(4)["stopped"] and bus.goals(4)["goal_velocity"] == 0
            clock.t += 0.2
            bus.step()
            assert abs(bus.servo(4).velocity) < 1.0
            # goals refused (data range error), not applied
            assert ph.write4ByteTxRx(port, 4, 104, 150) == (COMM_SUCCESS, dp.ERR_DATA_RANGE)
            assert bus.register(4, "goal_velocity") == 0
            # re-arm: 0 clears the error, then the goal is accepted
            assert ph.write1ByteTxRx(port, 4, 98, 0) == (COMM_SUCCESS, 0)
            assert ph.write4ByteTxRx(port, 4, 104, 150) == (COMM_SUCCESS, 0)
            assert ph.write1ByteTxRx(port, 4, 98, 5) == (COMM_SUCCESS, 0)
            clock.t += 0.05
            bus.step()
            assert not bus.goals(4)["stopped"] and bus.servo(4).velocity > 100
            # any instruction packet on the bus feeds the watchdog
            for _ in range(5):
                clock.t += 0.04
                assert ph.ping(port, 4)[1] == COMM_SUCCESS
                bus.step()
            assert bus.register(4, "bus_watchdog") == 5
            # torque off: the watchdog does not watch
            assert ph.write1ByteTxRx(port, 4, 64, 0) == (COMM_SUCCESS, 0)
            clock.t += 1.0
            bus.step()
            assert bus.register(4, "bus_watchdog") == 5
        finally:
            s.close()


def test_motion_model_velocity_and_position() -> None:
    clock = FakeClock()
    with XM430Bus({4: 1030, 6: 1020}, clock=clock) as bus:
        s = Sdk(bus.port)
        port, ph = s.port, s.ph
        try:
            assert ph.write1ByteTxRx(port, 4, 11, 1) == (COMM_SUCCESS, 0)
            for dxl_id in (4, 6):
                assert ph.write1ByteTxRx(port, dxl_id, 64, 1) == (COMM_SUCCESS, 0)
            assert ph.write4ByteTxRx(port, 4, 104, 200) == (COMM_SUCCESS, 0)
            assert ph.write4ByteTxRx(port, 6, 116, 3000) == (COMM_SUCCESS, 0)
            p0 = bus.register(4, "present_position")
            for _ in range(50):  # 0.5 s in 10 ms steps
                clock.t += 0.01
                bus.step()
            v = bus.register(4, "present_velocity")
            assert 195 <= v <= 200
            moved = bus.register(4, "present_position") - p0
            expected = 200 * 0.229 / 60 * 4096 * 0.5  # ~382 ticks, less the lag
            assert 0.85 * expected < moved < expected
            # flipper: 200 units (velocity limit) ~ 3127 ticks/s: 952 ticks in ~0.3 s
            assert bus.register(6, "present_position") == 3000
            assert bus.register(6, "present_velocity") == 0
            # torque off: still
            assert ph.write1ByteTxRx(port, 4, 64, 0) == (COMM_SUCCESS, 0)
            clock.t += 0.1
            bus.step()
            assert bus.register(4, "present_velocity") == 0
        finally:
            s.close()


def test_external_motion_hook() -> None:
    with XM430Bus({4: 1030, 6: 1020}, motion="external") as bus:
        s = Sdk(bus.port)
        port, ph = s.port, s.ph
        try:
            assert ph.write1ByteTxRx(port, 4, 11, 1) == (COMM_SUCCESS, 0)
            assert ph.write1ByteTxRx(port, 4, 64, 1) == (COMM_SUCCESS, 0)
            assert ph.write4ByteTxRx(port, 4, 104, to_unsigned(-120, 32)) == (COMM_SUCCESS, 0)
            g = bus.goals(4)
            assert g["goal_velocity"] == -120 and g["torque_enabled"] and not g["stopped"]
            assert g["operating_mode"] == 1 and g["velocity_limit"] == 330
            bus.set_present(4, velocity=-118, position=-4000, current=-25, voltage=118)
            bus.step()
            assert to_signed(ph.read4ByteTxRx(port, 4, 128)[0], 32) == -118
            assert to_signed(ph.read4ByteTxRx(port, 4, 132)[0], 32) == -4000
            assert to_signed(ph.read2ByteTxRx(port, 4, 126)[0], 16) == -25
            assert ph.read2ByteTxRx(port, 4, 144)[0] == 118
            assert bus.goals(6)["goal_position"] == 2048 and not bus.goals(6)["torque_enabled"]
        finally:
            s.close()


# -- fault injection ---------------------------------------------------------------------------


def test_drop_and_corrupt_replies(bus: XM430Bus, sdk: Sdk) -> None:
    port, ph = sdk.port, sdk.ph
    bus.drop_replies(3)
    assert ph.ping(port, 3)[1] == COMM_RX_TIMEOUT
    assert ph.write1ByteTxRx(port, 3, 65, 1)[0] == COMM_RX_TIMEOUT
    assert bus.register(3, "led") == 1  # it still obeys
    bus.drop_replies(3, False)
    bus.corrupt_replies(1)
    assert ph.ping(port, 1)[1] == COMM_RX_CORRUPT
    bus.corrupt_replies(1, False)
    assert ph.ping(port, 1)[1] == COMM_SUCCESS
    assert ph.ping(port, 3)[1] == COMM_SUCCESS


def test_hardware_error_alert_and_shutdown(bus: XM430Bus, sdk: Sdk) -> None:
    port, ph = sdk.port, sdk.ph
    assert ph.write1ByteTxRx(port, 6, 64, 1) == (COMM_SUCCESS, 0)
    bus.set_hardware_error(6, 0x01)  # input voltage: not in the shutdown mask
    assert ph.read1ByteTxRx(port, 6, 64) == (1, COMM_SUCCESS, dp.ERR_ALERT)
    bus.set_hardware_error(6, 0x21)  # + overload: shutdown
    assert ph.read1ByteTxRx(port, 6, 64) == (0, COMM_SUCCESS, dp.ERR_ALERT)
    assert ph.write1ByteTxRx(port, 6, 64, 1) == (
        COMM_SUCCESS,
        dp.ERR_ALERT | dp.ERR_RESULT_FAIL,
    )
    assert bus.goals(6)["stopped"] and bus.goals(6)["hardware_error"] == 0x21
    assert ph.ping(port, 1) == (1020, COMM_SUCCESS, 0)  # the others are fine


def test_silent_bus(bus: XM430Bus, sdk: Sdk) -> None:
    port, ph = sdk.port, sdk.ph
    bus.set_silent()
    assert ph.ping(port, 4)[1] == COMM_RX_TIMEOUT
    ph.write1ByteTxOnly(port, 4, 65, 1)
    end = time.monotonic() + 2.0  # until the emulator has swallowed both packets
    while bus.stats()["ignored_bytes"] < 10 + 13 and time.monotonic() < end:
        time.sleep(0.001)
    bus.set_silent(False)
    assert ph.read1ByteTxRx(port, 4, 65) == (0, COMM_SUCCESS, 0)  # it never heard


def test_unplug_and_replug(tmp_path: Path) -> None:
    link = tmp_path / "ttyDXL"
    with XM430Bus(link=link) as bus:
        assert bus.port == str(link) and link.is_symlink()
        s = Sdk(bus.port)
        port, ph = s.port, s.ph
        assert ph.write1ByteTxRx(port, 4, 65, 1) == (COMM_SUCCESS, 0)
        bus.unplug()
        assert not link.exists() and not bus.plugged
        with pytest.raises((OSError, termios.error)):
            ph.ping(port, 4)
        port.is_using = False
        with pytest.raises((OSError, termios.error)):
            ph.write1ByteTxOnly(port, 4, 65, 0)
        with pytest.raises(OSError):
            PortHandler(str(link)).openPort()
        with contextlib.suppress(OSError):
            s.close()
        bus.replug()
        assert link.is_symlink() and bus.plugged
        s2 = Sdk(bus.port)
        try:
            assert s2.ph.ping(s2.port, 4)[1] == COMM_SUCCESS
            assert s2.ph.read1ByteTxRx(s2.port, 4, 65) == (1, COMM_SUCCESS, 0)  # state kept
        finally:
            s2.close()


def test_replug_needs_a_link(bus: XM430Bus) -> None:
    with pytest.raises(RuntimeError, match="link"):
        bus.replug()


def test_handle_without_the_pty(bus: XM430Bus) -> None:
    start = bus.stats()["packets"]
    replies = bus.handle(dp.Packet(1, dp.INST_READ, bytes((0, 0, 2, 0))))
    assert [(i, dp.parse_packet(f).params) for i, f in replies] == [
        (1, (1020).to_bytes(2, "little"))
    ]
    assert (
        bus.handle(dp.Packet(dp.BROADCAST_ID, dp.INST_SYNC_WRITE, bytes((65, 0, 1, 0, 1, 1)))) == []
    )
    assert bus.register(1, "led") == 1
    assert bus.stats()["packets"] == start  # handle() is not bus traffic


def test_wait_packets_counts_bus_traffic(bus: XM430Bus, raw: Raw) -> None:
    n = bus.stats()["packets"]
    raw.send(dp.build_instruction(dp.BROADCAST_ID, dp.INST_SYNC_WRITE, bytes((65, 0, 1, 0, 2, 1))))
    assert bus.wait_packets(n + 1)
    assert bus.register(2, "led") == 1
