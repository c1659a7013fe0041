"""XM430 unit conversions: known values, signs, round trips on seeded values, range errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.servo_driver import dxl_units as u


def test_signed_conversions() -> None:
    assert u.to_signed(0xFFFFFFFF, 32) == -1
    assert u.to_signed(0x80000000, 32) == -(2**31)
    assert u.to_signed(0x7FFFFFFF, 32) == 2**31 - 1
    assert u.to_signed(0xFFFF, 16) == -1
    assert u.to_signed(100, 16) == 100
    assert u.to_unsigned(-1, 32) == 0xFFFFFFFF
    assert u.to_unsigned(-2, 16) == 0xFFFE
    with pytest.raises(ValueError):
        u.to_signed(1 << 16, 16)
    with pytest.raises(ValueError):
        u.to_unsigned(1 << 15, 16)


def test_signed_round_trip_random() -> None:
    rng = np.random.default_rng(1)
    for bits in (8, 16, 32):
        for v in rng.integers(-(2 ** (bits - 1)), 2 ** (bits - 1), 300).tolist():
            assert u.to_signed(u.to_unsigned(v, bits), bits) == v


def test_track_speed_known_value() -> None:
    # 0.2 m/s on a 35 mm radius: 5.714 rad/s = 54.57 rpm = 238.3 units
    assert u.track_speed_to_units(0.2, 0.035) == 238
    assert u.track_speed_to_units(0.2, 0.035, direction=-1) == -238
    assert u.track_speed_to_units(-0.2, 0.035, direction=-1) == 238
    assert u.track_speed_to_units(0.1, 0.035, ratio=2.0) == 238
    speed = u.units_to_track_speed(238, 0.035)
    assert speed == pytest.approx(238 * 0.229 / 60 * 2 * math.pi * 0.035)


def test_track_speed_round_trips() -> None:
    rng = np.random.default_rng(2)
    for _ in range(300):
        r = float(rng.uniform(0.02, 0.08))
        ratio = float(rng.uniform(0.5, 3.0))
        d = int(rng.choice([-1, 1]))
        v = float(rng.uniform(-0.5, 0.5))
        units = u.track_speed_to_units(v, r, ratio, d)
        resolution = u.units_to_track_speed(1, r, ratio)
        assert abs(u.units_to_track_speed(units, r, ratio, d) - v) <= 0.5 * resolution + 1e-12
        assert u.track_speed_to_units(u.units_to_track_speed(units, r, ratio, d), r, ratio, d) == (
            units
        )
        assert np.sign(units) in (0, np.sign(v) * d)


def test_angle_ticks_known_values_and_signs() -> None:
    assert u.angle_to_ticks(0.0) == 2048
    assert u.angle_to_ticks(math.pi / 2) == 3072
    assert u.angle_to_ticks(math.pi / 2, direction=-1) == 1024
    assert u.angle_to_ticks(-math.pi / 2, zero_offset=1000, direction=-1) == 2024
    assert u.ticks_to_angle(1024, direction=-1) == pytest.approx(math.pi / 2)
    assert u.ticks_to_angle(2048 + 4096) == pytest.approx(2 * math.pi)


def test_angle_ticks_round_trips() -> None:
    rng = np.random.default_rng(3)
    resolution = 2 * math.pi / 4096
    for _ in range(300):
        zero = int(rng.integers(1200, 2900))
        d = int(rng.choice([-1, 1]))
        a = float(rng.uniform(-1.6, 1.6))
        t = u.angle_to_ticks(a, zero, d)
        assert abs(u.ticks_to_angle(t, zero, d) - a) <= 0.5 * resolution + 1e-12
        assert u.angle_to_ticks(u.ticks_to_angle(t, zero, d), zero, d) == t
        # extended mode: several turns
        big = float(rng.uniform(-20, 20))
        te = u.angle_to_ticks(big, zero, d, u.EXTENDED_POSITION_MODE)
        assert abs(u.ticks_to_angle(te, zero, d) - big) <= 0.5 * resolution + 1e-12


def test_position_out_of_range_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match=r"outside \[0, 4095\] of operating mode 3"):
        u.angle_to_ticks(math.pi, 2048 + 100)
    with pytest.raises(ValueError, match="outside"):
        u.angle_to_ticks(-3.2, 2048, 1)
    assert u.angle_to_ticks(4 * math.pi, 2048, 1, u.EXTENDED_POSITION_MODE) == 2048 + 8192
    with pytest.raises(ValueError, match="outside"):
        u.angle_to_ticks(300 * 2 * math.pi, 0, 1, u.EXTENDED_POSITION_MODE)
    with pytest.raises(ValueError, match="not a position mode"):
        u.angle_to_ticks(0.0, mode=u.VELOCITY_MODE)
    with pytest.raises(ValueError, match="finite"):
        u.angle_to_ticks(math.nan)
    with pytest.raises(ValueError, match="direction"):
        u.angle_to_ticks(0.0, direction=2)


def test_bad_track_arguments() -> None:
    with pytest.raises(ValueError):
        u.track_speed_to_units(math.inf, 0.035)
    with pytest.raises(ValueError):
        u.track_speed_to_units(0.1, 0.0)
    with pytest.raises(ValueError):
        u.track_speed_to_units(0.1, 0.035, ratio=-1.0)
    with pytest.raises(ValueError):
        u.units_to_track_speed(10, 0.035, direction=0)


def test_current_voltage_temperature() -> None:
    assert u.current_to_amps(1000) == pytest.approx(2.69)
    assert u.current_to_amps(u.to_signed(0xFFFF - 99, 16)) == pytest.approx(-100 * 0.00269)
    assert u.voltage_to_volts(121) == pytest.approx(12.1)
    assert u.temperature_to_celsius(41) == 41.0
    assert u.units_to_rpm(u.rpm_to_units(45.8)) == pytest.approx(45.8, abs=0.115)
