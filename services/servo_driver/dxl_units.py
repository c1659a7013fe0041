"""XM430 register units <-> SI, as pure functions (scalars; no I/O).

- Velocity (Goal / Present Velocity, addr 104 / 128): 0.229 rpm per unit at the servo's output
  shaft, signed int32. A track's surface speed v (m/s) is ``v = omega_sprocket * r`` with the
  track radius r (m, the robot file's ``geometry.wheel_radius``), and the servo turns ``ratio``
  times per sprocket turn (gear / pulley ratio, 1 = direct drive). ``direction`` (+1 / -1) maps
  the servo's positive sense (counter-clockwise seen from the horn) onto "track forward".
- Position (Goal / Present Position, addr 116 / 132): 4096 ticks per turn, signed int32. A
  flipper angle (rad, METHOD section 1: tip-up positive at both ends, 0 in line with the base)
  is ``ticks = zero_offset + direction * angle * 4096 / (2 pi)``. Position mode (3) covers one
  turn, 0..4095; extended position mode (4) covers -1 048 575..1 048 575 (+-256 turns).
- Present Current (126): 2.69 mA per unit, signed int16. Present Input Voltage (144): 0.1 V per
  unit. Present Temperature (146): 1 deg C per unit.

The SDK returns register values unsigned: :func:`to_signed` turns them into signed integers,
:func:`to_unsigned` is its inverse for writing.
"""

from __future__ import annotations

import math

__all__ = [
    "AMPS_PER_UNIT",
    "EXTENDED_POSITION_MODE",
    "EXTENDED_POSITION_RANGE",
    "POSITION_MODE",
    "POSITION_MODE_RANGE",
    "RPM_PER_UNIT",
    "TICKS_PER_TURN",
    "VELOCITY_MODE",
    "VOLTS_PER_UNIT",
    "angle_to_ticks",
    "current_to_amps",
    "position_range",
    "rpm_to_units",
    "temperature_to_celsius",
    "ticks_to_angle",
    "to_signed",
    "to_unsigned",
    "track_speed_to_units",
    "units_to_rpm",
    "units_to_track_speed",
    "voltage_to_volts",
]

RPM_PER_UNIT = 0.229  # rpm per Goal/Present Velocity unit
TICKS_PER_TURN = 4096  # Goal/Present Position ticks per output turn
AMPS_PER_UNIT = 0.00269  # A per Present Current unit
VOLTS_PER_UNIT = 0.1  # V per Present Input Voltage unit

VELOCITY_MODE = 1
POSITION_MODE = 3
EXTENDED_POSITION_MODE = 4

POSITION_MODE_RANGE = (0, TICKS_PER_TURN - 1)  # ticks, one full turn
EXTENDED_POSITION_RANGE = (-1_048_575, 1_048_575)  # ticks, +-256 turns


def to_signed(value: int, bits: int) -> int:
    """The two's complement reading of the unsigned ``bits``-bit ``value`` (e.g. 0xFFFF -> -1)."""
    if bits <= 0:
        raise ValueError(f"bits must be positive, got {bits}")
    value = int(value)
    if not 0 <= value < (1 << bits):
        raise ValueError(f"{value} is not an unsigned {bits}-bit value")
    return value - (1 << bits) if value & (1 << (bits - 1)) else value


def to_unsigned(value: int, bits: int) -> int:
    """The unsigned ``bits``-bit pattern of the signed ``value`` (e.g. -1 -> 0xFFFF)."""
    if bits <= 0:
        raise ValueError(f"bits must be positive, got {bits}")
    value = int(value)
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    if not lo <= value <= hi:
        raise ValueError(f"{value} does not fit a signed {bits}-bit value [{lo}, {hi}]")
    return value & ((1 << bits) - 1)


def _check_direction(direction: int) -> None:
    if direction not in (1, -1):
        raise ValueError(f"direction must be +1 or -1, got {direction!r}")


def _check_finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")


def rpm_to_units(rpm: float) -> int:
    """Output shaft speed (rpm) -> velocity units (0.229 rpm each), rounded to nearest."""
    _check_finite("rpm", rpm)
    return int(round(rpm / RPM_PER_UNIT))


def units_to_rpm(units: int) -> float:
    """Velocity units (signed) -> rpm at the output shaft."""
    return float(units) * RPM_PER_UNIT


def track_speed_to_units(
    speed: float, radius: float, ratio: float = 1.0, direction: int = 1
) -> int:
    """Track surface speed (m/s) -> Goal Velocity units (signed, rounded to nearest).

    ``radius`` (m) > 0 is the track radius, ``ratio`` > 0 the servo turns per sprocket turn,
    ``direction`` +1 / -1 the servo sense that drives the track forward.
    """
    _check_finite("speed", speed)
    _check_direction(direction)
    if not (radius > 0 and math.isfinite(radius)):
        raise ValueError(f"radius must be positive, got {radius}")
    if not (ratio > 0 and math.isfinite(ratio)):
        raise ValueError(f"ratio must be positive, got {ratio}")
    rpm = speed / radius * 60.0 / (2.0 * math.pi) * ratio
    return direction * rpm_to_units(rpm)


def units_to_track_speed(
    units: int, radius: float, ratio: float = 1.0, direction: int = 1
) -> float:
    """Present Velocity units (signed) -> track surface speed (m/s); inverse of the above."""
    _check_direction(direction)
    if not (radius > 0 and math.isfinite(radius)):
        raise ValueError(f"radius must be positive, got {radius}")
    if not (ratio > 0 and math.isfinite(ratio)):
        raise ValueError(f"ratio must be positive, got {ratio}")
    rpm = direction * units_to_rpm(units)
    return rpm / ratio * 2.0 * math.pi / 60.0 * radius


def position_range(mode: int) -> tuple[int, int]:
    """The Goal Position range (ticks, inclusive) of an operating mode (3 or 4)."""
    if mode == POSITION_MODE:
        return POSITION_MODE_RANGE
    if mode == EXTENDED_POSITION_MODE:
        return EXTENDED_POSITION_RANGE
    raise ValueError(f"operating mode {mode} is not a position mode (3 or 4)")


def angle_to_ticks(
    angle: float, zero_offset: int = 2048, direction: int = 1, mode: int = POSITION_MODE
) -> int:
    """Flipper angle (rad, METHOD convention) -> Goal Position ticks, rounded to nearest.

    ``zero_offset`` (ticks) is the reading at angle 0, ``direction`` +1 / -1 the servo sense
    that raises the tip. ValueError when the result is outside the range of ``mode``
    (3: 0..4095, one turn; 4: +-1 048 575) or the angle is not finite.
    """
    _check_finite("angle", angle)
    _check_direction(direction)
    lo, hi = position_range(mode)
    ticks = int(round(zero_offset + direction * angle * TICKS_PER_TURN / (2.0 * math.pi)))
    if not lo <= ticks <= hi:
        raise ValueError(
            f"angle {angle:.4f} rad ({math.degrees(angle):.1f} deg) is {ticks} ticks with zero "
            f"offset {zero_offset} and direction {direction:+d}, outside [{lo}, {hi}] of "
            f"operating mode {mode}"
        )
    return ticks


def ticks_to_angle(ticks: int, zero_offset: int = 2048, direction: int = 1) -> float:
    """Present Position ticks (signed) -> flipper angle (rad); inverse of the above."""
    _check_direction(direction)
    return direction * (int(ticks) - zero_offset) * 2.0 * math.pi / TICKS_PER_TURN


def current_to_amps(units: int) -> float:
    """Present Current units (signed, 2.69 mA each) -> A."""
    return float(units) * AMPS_PER_UNIT


def voltage_to_volts(units: int) -> float:
    """Present Input Voltage units (0.1 V each) -> V."""
    return float(units) * VOLTS_PER_UNIT


def temperature_to_celsius(units: int) -> float:
    """Present Temperature (1 deg C per unit) -> deg C."""
    return float(units)
