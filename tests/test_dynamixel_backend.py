"""DynamixelBackend against the XM430 emulator on a pty: units and signs, state, start-up
errors, faults (silent servo, hardware error, corrupt reply, lost port) with recovery, the bus
watchdog, dry run and shutdown."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.servo_driver.core import BackendState, ServoBackend, Targets
from services.servo_driver.dxl_config import DynamixelConfig
from services.servo_driver.dynamixel_backend import DynamixelBackend, DynamixelError
from services.servo_driver.xm430_emulator import ROBOT_SERVOS, XM430Bus
from shared.robot import RobotModel

LIM = RobotModel().limits
RANGE = (LIM.flipper_min, LIM.flipper_max)
R = 0.035
TRACK_IDS = (4, 3)
FLIPPER_IDS = (6, 1, 2, 5)
FAST = {"rx_timeout_ms": 30.0, "reconnect_period": 0.05, "slow_rate": 50.0}


def _units(speed: float, direction: int = 1, ratio: float = 1.0) -> int:
    """Reference: m/s -> 0.229 rpm units, written out."""
    rpm = speed / R / (2 * math.pi) * 60 * ratio
    return direction * int(round(rpm / 0.229))


def _ticks(angle: float, zero: int = 2048, direction: int = 1) -> int:
    return int(round(zero + direction * angle / (2 * math.pi) * 4096))


def _targets(left: float, right: float, flippers: list[float]) -> Targets:
    return Targets(left, right, np.array(flippers, dtype=np.float64), watchdog=False)


@pytest.fixture
def link(tmp_path: Path) -> Path:
    return tmp_path / "ttyDXL"


@pytest.fixture
def bus(link: Path) -> Iterator[XM430Bus]:
    with XM430Bus(link=link) as b:
        yield b


def _backend(port: str | Path, dry_run: bool = False, **cfg: Any) -> DynamixelBackend:
    config = DynamixelConfig.model_validate({"port": str(port), **FAST, **cfg})
    return DynamixelBackend(config, R, RANGE, dry_run=dry_run)


@pytest.fixture
def be(bus: XM430Bus) -> Iterator[DynamixelBackend]:
    b = _backend(bus.port)
    b.connect()
    yield b
    b.close()


def run(be: DynamixelBackend, n: int = 1) -> BackendState:
    st = None
    for _ in range(n):
        st = be.read(time.monotonic())
    assert st is not None
    return st


def run_until(
    be: DynamixelBackend, pred: Callable[[BackendState], bool], timeout: float = 3.0
) -> BackendState:
    """Cycle (about every 2 ms) until ``pred(state)``; fail after ``timeout`` s."""
    end = time.monotonic() + timeout
    while True:
        st = run(be)
        if pred(st):
            return st
        if time.monotonic() > end:
            raise AssertionError(f"condition not reached in {timeout} s; last state {st}")
        time.sleep(0.002)


def wait_for(pred: Callable[[], bool], timeout: float = 3.0) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"condition not reached in {timeout} s")
        time.sleep(0.002)


def track_goals(bus: XM430Bus) -> list[int]:
    return [bus.register(i, "goal_velocity") for i in TRACK_IDS]


# -- start-up ----------------------------------------------------------------------------------


def test_startup_configures_every_servo(bus: XM430Bus, be: DynamixelBackend) -> None:
    for i in TRACK_IDS:
        assert bus.register(i, "operating_mode") == 1
        assert bus.register(i, "velocity_limit") == 1023
        assert bus.register(i, "goal_velocity") == 0
    for i in FLIPPER_IDS:
        assert bus.register(i, "operating_mode") == 3
        assert bus.register(i, "velocity_limit") == 300
        assert bus.register(i, "position_p_gain") == 800
        lo, hi = bus.register(i, "min_position_limit"), bus.register(i, "max_position_limit")
        ends = sorted(_ticks(a, 2048, 1) for a in RANGE)
        margin = 4096 * math.radians(2) / (2 * math.pi)
        assert abs(lo - (ends[0] - margin)) <= 1 or abs(lo - (4096 - ends[1] - margin)) <= 1
        assert hi - lo == pytest.approx(ends[1] - ends[0] + 2 * margin, abs=2)
    for i in ROBOT_SERVOS:
        assert bus.register(i, "torque_enable") == 1
        assert bus.register(i, "bus_watchdog") == 5


def test_missing_servo_is_a_clear_startup_error(link: Path) -> None:
    servos = {k: v for k, v in ROBOT_SERVOS.items() if k not in (5, 3)}
    with XM430Bus(servos, link=link) as bus:
        b = _backend(bus.port)
        with pytest.raises(DynamixelError) as err:
            b.connect()
        msg = str(err.value)
        assert "beta_r (id 5): no answer to ping" in msg
        assert "track_right (id 3): no answer to ping" in msg
        assert str(link) in msg and not b.connected
        for i in servos:  # nothing was switched on
            assert bus.register(i, "torque_enable") == 0


def test_wrong_model_is_a_clear_startup_error(link: Path) -> None:
    with (
        XM430Bus({**ROBOT_SERVOS, 4: 1020}, link=link) as bus,
        pytest.raises(
            DynamixelError,
            match=r"track_left \(id 4\): model number 1020 \(XM430-W350\), expected 1030 "
            r"\(XM430-W210\)",
        ),
    ):
        _backend(bus.port).connect()


def test_missing_port_is_a_clear_startup_error(tmp_path: Path) -> None:
    with pytest.raises(DynamixelError, match="cannot open .*nothing-here"):
        _backend(tmp_path / "nothing-here").connect()


# -- commands and state --------------------------------------------------------------------------


def test_commands_reach_goal_registers_with_units_and_signs(
    bus: XM430Bus, be: DynamixelBackend
) -> None:
    flippers = [0.3, -0.5, 0.8, -1.2]
    be.send(_targets(0.1, -0.15, flippers))
    assert track_goals(bus) == [0, 0]  # send alone moves no bytes
    run(be)
    # defaults: left +1, right -1; flippers alpha_l -1, alpha_r +1, beta_l +1, beta_r -1
    assert track_goals(bus) == [_units(0.1, 1), _units(-0.15, -1)] == [119, 179]
    dirs = (-1, 1, 1, -1)
    assert [bus.register(i, "goal_position") for i in FLIPPER_IDS] == [
        _ticks(a, 2048, d) for a, d in zip(flippers, dirs, strict=True)
    ]
    # beyond the robot's range: clamped to it
    be.send(_targets(0.0, 0.0, [2.0, -2.0, 0.0, 0.0]))
    run(be)
    assert bus.register(6, "goal_position") == _ticks(LIM.flipper_max, 2048, -1)
    assert bus.register(1, "goal_position") == _ticks(LIM.flipper_min, 2048, 1)


def test_per_joint_direction_offset_and_ratio(bus: XM430Bus) -> None:
    b = _backend(
        bus.port,
        track_left={"direction": -1, "ratio": 2.0},
        track_right={"direction": 1},
        alpha_r={"zero_offset": 1500, "direction": -1},
        beta_l={"zero_offset": 2600},
    )
    b.connect()
    try:
        b.send(_targets(0.05, 0.05, [0.2, 0.2, -0.4, 0.1]))
        run(b)
        assert track_goals(bus) == [_units(0.05, -1, 2.0), _units(0.05, 1)] == [-119, 60]
        assert bus.register(1, "goal_position") == _ticks(0.2, 1500, -1)
        assert bus.register(2, "goal_position") == _ticks(-0.4, 2600, 1)
        # and the measured angle comes back in the METHOD convention
        st = run_until(
            b, lambda s: abs(s.flippers[1] - 0.2) < 0.002 and abs(s.flippers[2] + 0.4) < 0.002
        )
        assert st.errors == (None,) * 6
    finally:
        b.close()


def test_track_velocity_is_clamped_to_the_velocity_limit(bus: XM430Bus) -> None:
    b = _backend(bus.port, track_left={"velocity_limit": 100})
    b.connect()
    try:
        b.send(_targets(0.2, -0.2, [0.0] * 4))
        run(b)
        assert track_goals(bus) == [100, _units(-0.2, -1)]
    finally:
        b.close()


def test_state_comes_back_converted(link: Path) -> None:
    with XM430Bus(link=link, motion="external") as bus:
        raw = {  # id: position ticks, velocity units, current units
            4: (10_000, 150, -40),
            3: (-3_000, -150, 40),
            6: (1852, 0, 12),
            1: (2400, 0, -7),
            2: (1000, 0, 0),
            5: (3000, 0, 3),
        }
        for i, (p, v, c) in raw.items():
            bus.set_present(i, position=p, velocity=v, current=c, voltage=118, temperature=41)
        bus.set_present(5, voltage=121, temperature=45)
        b = _backend(bus.port)
        b.connect()
        try:
            st = run(b)
            speed = 150 * 0.229 / 60 * 2 * math.pi * R
            assert st.track_left == pytest.approx(speed)
            assert st.track_right == pytest.approx(speed)  # -150 units, direction -1
            angles = [
                (p - 2048) * d * 2 * math.pi / 4096
                for (p, _, _), d in zip([raw[i] for i in FLIPPER_IDS], (-1, 1, 1, -1), strict=True)
            ]
            np.testing.assert_allclose(st.flippers, angles)
            dirs = (1, -1, -1, 1, 1, -1)
            np.testing.assert_allclose(
                st.current,
                [raw[i][2] * 0.00269 * d for i, d in zip(ROBOT_SERVOS, dirs, strict=True)],
            )
            np.testing.assert_allclose(st.voltage, [11.8] * 5 + [12.1])
            np.testing.assert_allclose(st.temperature, [41.0] * 5 + [45.0])
            assert st.torque_enabled.all() and st.errors == (None,) * 6 and st.error is None
            # what the world reads back from the emulator
            assert bus.goals(4)["goal_velocity"] == 0 and bus.goals(6)["goal_position"] == 1852
        finally:
            b.close()


def test_flippers_follow_in_the_internal_motion_model(bus: XM430Bus, be: DynamixelBackend) -> None:
    be.send(_targets(0.05, 0.05, [0.4, 0.4, -0.3, -0.3]))
    speed = 60 * 0.229 / 60 * 2 * math.pi * R  # 0.05 m/s is 60 units
    run_until(
        be,
        lambda s: (
            bool(np.allclose(s.flippers, [0.4, 0.4, -0.3, -0.3], atol=2e-3))
            and abs(s.track_left - speed) < 1e-3
            and abs(s.track_right - speed) < 1e-3
        ),
    )


# -- faults --------------------------------------------------------------------------------------


def _moving(be: DynamixelBackend) -> None:
    be.send(_targets(0.1, 0.1, [0.0] * 4))
    run(be)


def test_servo_that_stops_answering(bus: XM430Bus, be: DynamixelBackend) -> None:
    _moving(be)
    assert track_goals(bus) == [119, -119]
    bus.drop_replies(6)
    st = run_until(be, lambda s: s.errors[2] is not None)
    assert st.errors[2] == "id 6: no reply"
    assert st.errors[:2] == (None, None) and st.error is None
    run(be)
    assert track_goals(bus) == [0, 0]
    bus.drop_replies(6, False)
    st = run_until(be, lambda s: s.errors == (None,) * 6)
    run(be)
    assert track_goals(bus) == [119, -119]


def test_hardware_error_bit(bus: XM430Bus, be: DynamixelBackend) -> None:
    _moving(be)
    bus.set_hardware_error(3, 0x20)  # overload: the servo switches its torque off
    st = run_until(be, lambda s: s.errors[1] is not None)
    assert st.errors[1] == "id 3: hardware error 0x20 (overload)"
    assert not st.torque_enabled[1]
    run(be)
    assert track_goals(bus) == [0, 0]
    bus.set_hardware_error(3, 0)  # (on a real servo: a reboot)
    st = run_until(be, lambda s: s.errors == (None,) * 6)
    run(be)
    assert track_goals(bus) == [119, -119] and bus.register(3, "torque_enable") == 1
    # an alert that does not switch the torque off is reported too, tracks stopped
    bus.set_hardware_error(2, 0x01)
    st = run_until(be, lambda s: s.errors[4] is not None)
    assert st.errors[4] == "id 2: hardware error 0x01 (input voltage)"
    assert st.torque_enabled[4]
    run(be)
    assert track_goals(bus) == [0, 0]


def test_reboot_clears_a_hardware_error(bus: XM430Bus, be: DynamixelBackend) -> None:
    _moving(be)
    bus.set_hardware_error(6, 0x24)
    run_until(be, lambda s: s.errors[2] == "id 6: hardware error 0x24 (overheating, overload)")
    be.reboot("alpha_l")
    run_until(be, lambda s: s.errors == (None,) * 6)
    assert bus.register(6, "torque_enable") == 1 and bus.register(6, "bus_watchdog") == 5


def test_corrupted_reply(bus: XM430Bus, be: DynamixelBackend) -> None:
    _moving(be)
    bus.corrupt_replies(1)
    st = run_until(be, lambda s: s.errors[3] is not None)
    assert st.errors[3] == "id 1: corrupt reply (bad CRC)"
    run(be)
    assert track_goals(bus) == [0, 0]
    bus.corrupt_replies(1, False)
    run_until(be, lambda s: s.errors == (None,) * 6)
    run(be)
    assert track_goals(bus) == [119, -119]


def test_one_bad_reply_is_tolerated(bus: XM430Bus, be: DynamixelBackend) -> None:
    _moving(be)
    bus.corrupt_replies(1)
    st = run(be)
    bus.corrupt_replies(1, False)
    assert st.errors == (None,) * 6
    assert run(be).errors == (None,) * 6
    assert track_goals(bus) == [119, -119]


def test_whole_bus_silent(bus: XM430Bus, be: DynamixelBackend) -> None:
    _moving(be)
    bus.set_silent()
    st = run_until(be, lambda s: s.error is not None)
    assert st.error == f"bus: {bus.port}: no servo answers"
    assert all(e is not None and "no reply" in e for e in st.errors)
    bus.set_silent(False)
    run_until(be, lambda s: s.error is None and s.errors == (None,) * 6)


def test_port_disappears_and_returns(bus: XM430Bus, be: DynamixelBackend) -> None:
    _moving(be)
    run_until(be, lambda s: s.track_left > 0.05)
    bus.unplug()
    st = run(be)
    assert st.error is not None and st.error.startswith(f"bus: {bus.port}: port lost")
    assert st.track_left == 0.0 and st.track_right == 0.0 and not st.torque_enabled.any()
    # the servos stop themselves: their bus watchdog fires
    wait_for(lambda: bus.goals(4)["stopped"] and bus.goals(3)["stopped"])
    time.sleep(0.06)  # past the reconnect period: one failed attempt
    st = run(be)
    assert st.error is not None and "reconnect failed" in st.error and "port lost" in st.error
    bus.replug()
    st = run_until(be, lambda s: s.error is None, timeout=3.0)
    assert be.stats.reconnects == 1 and be.stats.port_losses == 1
    assert st.errors == (None,) * 6
    run(be)
    assert track_goals(bus) == [119, -119]
    assert all(bus.register(i, "bus_watchdog") == 5 for i in ROBOT_SERVOS)
    run_until(be, lambda s: s.track_left > 0.05)


def test_bus_watchdog_fires_when_cycles_stop_and_is_rearmed(
    bus: XM430Bus, be: DynamixelBackend
) -> None:
    _moving(be)
    run_until(be, lambda s: s.track_left > 0.09)
    # the driver stalls: no bus traffic for longer than 100 ms
    wait_for(lambda: bus.register(4, "bus_watchdog") == -1)
    assert bus.goals(4)["stopped"] and bus.register(4, "goal_velocity") == 0
    wait_for(lambda: abs(bus.register(4, "present_velocity")) < 2)
    st = run(be)  # the gap makes this cycle check the watchdogs and re-arm them
    assert be.stats.watchdog_rearms >= 6
    assert all(bus.register(i, "bus_watchdog") == 5 for i in ROBOT_SERVOS)
    assert st.errors == (None,) * 6
    run(be)
    assert track_goals(bus) == [119, -119]
    run_until(be, lambda s: s.track_left > 0.09)


# -- dry run and shutdown ------------------------------------------------------------------------


def test_dry_run_moves_nothing(bus: XM430Bus, caplog: pytest.LogCaptureFixture) -> None:
    before = {i: bytes(bus.servo(i).table[:64]) for i in ROBOT_SERVOS}
    b = _backend(bus.port, dry_run=True)
    with caplog.at_level(logging.INFO, logger="flipper.servo_driver.dynamixel"):
        b.connect()
        b.send(_targets(0.2, 0.2, [0.5, 0.5, 0.5, 0.5]))
        st = run(b, 20)
    try:
        for i in ROBOT_SERVOS:
            assert bytes(bus.servo(i).table[:64]) == before[i]  # EEPROM untouched
            assert bus.register(i, "torque_enable") == 0
            assert bus.register(i, "bus_watchdog") == 0
            assert bus.register(i, "goal_velocity") == 0
            assert bus.register(i, "goal_position") == 2048
            assert bus.register(i, "present_position") == 2048
        assert st.errors == (None,) * 6 and not st.torque_enabled.any()
        text = caplog.text
        assert "dry run: would send Goal Velocity [238, -238]" in text
        assert "dry run: track_left (id 4): would set Operating Mode to 1 (is 3)" in text
    finally:
        b.close()
    assert bus.register(4, "goal_velocity") == 0


def test_close_stops_tracks_and_keeps_torque_unless_asked(bus: XM430Bus) -> None:
    b = _backend(bus.port)
    b.connect()
    _moving(b)
    b.close()
    assert track_goals(bus) == [0, 0]
    assert all(bus.register(i, "torque_enable") == 1 for i in ROBOT_SERVOS)
    assert b.read(time.monotonic()) is None
    b2 = _backend(bus.port)
    b2.connect()
    b2.close(torque_off=True)
    assert all(bus.register(i, "torque_enable") == 0 for i in ROBOT_SERVOS)


def test_from_robot_reads_the_servos_section(bus: XM430Bus) -> None:
    robot = RobotModel.model_validate({"servos": {"port": "/dev/null-x", "rx_timeout_ms": 30}})
    b = DynamixelBackend.from_robot(robot, port=bus.port)
    assert b.config.port == bus.port and b.config.rx_timeout_ms == 30
    b.connect()
    try:
        assert run(b).errors == (None,) * 6
    finally:
        b.close()


def test_is_a_servo_backend(be: DynamixelBackend) -> None:
    backend: ServoBackend = be  # the protocol the driver core uses (checked by mypy)
    backend.send(_targets(0.0, 0.0, [0.0] * 4))
    assert backend.read(time.monotonic()) is not None


def test_read_before_connect_is_an_error(bus: XM430Bus) -> None:
    with pytest.raises(RuntimeError, match="connect"):
        _backend(bus.port).read(time.monotonic())


def test_a_lost_status_packet_during_setup_is_written_again(link: Path) -> None:
    """A ping or write whose reply is lost (noise on the bus, or a loaded host in CI) is sent
    again: connect succeeds and the registers hold their values; with no retries it fails,
    naming the servo."""
    with XM430Bus(link=link, motion="external") as bus:
        bus.drop_next_replies(4, 2)  # its ping's reply and its first write's
        b = _backend(bus.port)
        b.connect()
        try:
            assert bus.register(4, "bus_watchdog") == 5  # 100 ms in 20 ms units
        finally:
            b.close()
        bus.drop_next_replies(4, 1)
        strict = _backend(bus.port, write_retries=0)
        with pytest.raises(DynamixelError, match=r"track_left \(id 4\): no answer to ping"):
            strict.connect()
        strict.close()
