"""The Dynamixel bus of a robot: the robot file's ``[servos]`` section, validated by pydantic.

Shape (every key optional; the defaults are the authors' robot, HARDWARE.md)::

    [servos]
    port = "/dev/ttyUSB0"     # serial device (a stable /dev/serial/by-id/... path is better)
    baud = 4000000            # one of the SDK's rates
    protocol = 2.0
    bus_watchdog = 100        # ms, multiple of 20: the servos stop themselves after this silence
    slow_rate = 2.0           # Hz: voltage, temperature, hardware error, torque, watchdog reads
    reconnect_period = 1.0    # s between attempts to reopen a lost port
    rx_timeout_ms = 10.0      # ms to wait for the status packets of one read
    miss_limit = 3            # consecutive cycles without a valid reply before a joint is faulty
    write_retries = 2         # a ping or register write sent again when its reply is lost

    [servos.track_left]       # track_left, track_right, alpha_l, alpha_r, beta_l, beta_r
    id = 4
    model = 1030              # expected model number: 1030 XM430-W210, 1020 XM430-W350
    mode = 1                  # operating mode: 1 velocity (tracks), 3 position / 4 extended
    direction = 1             # +1 / -1: servo sense that drives forward (tracks), lifts (flippers)
    zero_offset = 2048        # ticks at flipper angle 0 (flippers)
    ratio = 1.0               # servo turns per track sprocket turn (tracks)
    velocity_limit = 1023     # Velocity Limit register, 0.229 rpm units
    position_p_gain = 800     # Position P Gain register (omit: leave the servo's)

A joint table given in the file is merged over that joint's defaults, so ``[servos.track_right]
direction = 1`` keeps id 3. The defaults' directions and zero offsets assume every servo's horn
faces outward and 2048 (the centre) is a flipper in line with the base: verify them on the robot
(the driver's dry run) before trusting them, as with the IDs (HARDWARE.md).
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from services.servo_driver.dxl_units import (
    EXTENDED_POSITION_MODE,
    POSITION_MODE,
    VELOCITY_MODE,
    angle_to_ticks,
    position_range,
)
from shared.robot import RobotModel

__all__ = [
    "BAUD_RATES",
    "DEFAULT_JOINTS",
    "DynamixelConfig",
    "DynamixelConfigError",
    "JOINT_NAMES",
    "ServoJoint",
    "dynamixel_config",
]

JOINT_NAMES = ("track_left", "track_right", "alpha_l", "alpha_r", "beta_l", "beta_r")
"""The order of ``shared.messages.JOINTS`` (and of BackendState's per joint arrays)."""

TRACKS = JOINT_NAMES[:2]
FLIPPERS = JOINT_NAMES[2:]

BAUD_RATES = (
    9600,
    19200,
    38400,
    57600,
    115200,
    230400,
    460800,
    500000,
    576000,
    921600,
    1000000,
    1152000,
    2000000,
    2500000,
    3000000,
    3500000,
    4000000,
)
"""Rates dynamixel-sdk's PortHandler.setBaudRate accepts."""

MODEL_W210 = 1030
MODEL_W350 = 1020

_TRACK = {"model": MODEL_W210, "mode": VELOCITY_MODE, "velocity_limit": 1023}
_FLIPPER = {
    "model": MODEL_W350,
    "mode": POSITION_MODE,
    "zero_offset": 2048,
    "velocity_limit": 300,
    "position_p_gain": 800,
}
DEFAULT_JOINTS: dict[str, dict[str, Any]] = {
    "track_left": {"id": 4, "direction": 1, **_TRACK},
    "track_right": {"id": 3, "direction": -1, **_TRACK},
    "alpha_l": {"id": 6, "direction": -1, **_FLIPPER},  # left front
    "alpha_r": {"id": 1, "direction": 1, **_FLIPPER},  # right front
    "beta_l": {"id": 2, "direction": 1, **_FLIPPER},  # left back
    "beta_r": {"id": 5, "direction": -1, **_FLIPPER},  # right back
}
"""The authors' robot (HARDWARE.md); directions and zero offsets are assumptions to verify."""


class DynamixelConfigError(ValueError):
    """A ``[servos]`` section that cannot be used; the message names the field."""


class ServoJoint(BaseModel):
    """One joint's servo."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    id: int = Field(ge=0, le=252, description="Dynamixel ID")
    model: int = Field(ge=0, le=0xFFFF, description="expected model number (1030 W210, 1020 W350)")
    mode: int = Field(description="operating mode: 1 velocity, 3 position, 4 extended position")
    direction: Literal[1, -1] = Field(1, description="+1 / -1, see the module docstring")
    zero_offset: int = Field(2048, description="ticks at flipper angle 0")
    ratio: float = Field(1.0, gt=0, description="servo turns per track sprocket turn")
    velocity_limit: int = Field(ge=0, le=1023, description="Velocity Limit (0.229 rpm units)")
    position_p_gain: int | None = Field(None, ge=0, le=16383, description="Position P Gain")

    @field_validator("mode")
    @classmethod
    def _mode(cls, v: int) -> int:
        if v not in (VELOCITY_MODE, POSITION_MODE, EXTENDED_POSITION_MODE):
            raise ValueError(
                f"operating mode {v} is not 1 (velocity), 3 (position) or 4 (extended)"
            )
        return v

    @field_validator("ratio")
    @classmethod
    def _ratio(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("ratio must be finite")
        return v

    @model_validator(mode="after")
    def _offset(self) -> ServoJoint:
        if self.mode in (POSITION_MODE, EXTENDED_POSITION_MODE):
            lo, hi = position_range(self.mode)
            if not lo <= self.zero_offset <= hi:
                raise ValueError(
                    f"zero_offset {self.zero_offset} is outside [{lo}, {hi}] of mode {self.mode}"
                )
        return self


class DynamixelConfig(BaseModel):
    """The bus and its six servos (defaults: the authors' robot)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    port: str = Field("/dev/ttyUSB0", min_length=1, description="serial device path")
    baud: int = Field(4_000_000, description="bit/s, one of BAUD_RATES")
    protocol: float = Field(2.0, description="Dynamixel protocol version; only 2.0")
    track_left: ServoJoint = ServoJoint(**DEFAULT_JOINTS["track_left"])
    track_right: ServoJoint = ServoJoint(**DEFAULT_JOINTS["track_right"])
    alpha_l: ServoJoint = ServoJoint(**DEFAULT_JOINTS["alpha_l"])
    alpha_r: ServoJoint = ServoJoint(**DEFAULT_JOINTS["alpha_r"])
    beta_l: ServoJoint = ServoJoint(**DEFAULT_JOINTS["beta_l"])
    beta_r: ServoJoint = ServoJoint(**DEFAULT_JOINTS["beta_r"])
    bus_watchdog: int = Field(100, ge=20, le=2540, description="ms, multiple of 20")
    slow_rate: float = Field(2.0, gt=0, le=100, description="Hz of the slow reads")
    reconnect_period: float = Field(1.0, gt=0, description="s between reconnect attempts")
    rx_timeout_ms: float = Field(10.0, gt=0, le=1000, description="ms to wait for replies")
    miss_limit: int = Field(3, ge=1, le=100, description="missed cycles before a joint fault")
    write_retries: int = Field(
        2,
        ge=0,
        le=10,
        description="start-up pings and register writes sent again when no status packet came back",
    )

    @model_validator(mode="before")
    @classmethod
    def _merge_joint_defaults(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        out = dict(data)
        for name in JOINT_NAMES:
            given = out.get(name)
            if isinstance(given, dict):
                out[name] = {**DEFAULT_JOINTS[name], **given}
        return out

    @field_validator("baud")
    @classmethod
    def _baud(cls, v: int) -> int:
        if v not in BAUD_RATES:
            raise ValueError(
                f"baud {v} is not one of the SDK's rates {', '.join(map(str, BAUD_RATES))}"
            )
        return v

    @field_validator("protocol")
    @classmethod
    def _protocol(cls, v: float) -> float:
        if v != 2.0:
            raise ValueError(f"protocol {v} is not supported; the XM430 driver speaks 2.0")
        return v

    @field_validator("bus_watchdog")
    @classmethod
    def _watchdog(cls, v: int) -> int:
        if v % 20:
            raise ValueError(
                f"bus_watchdog {v} ms is not a multiple of 20 ms (the register's unit)"
            )
        return v

    @field_validator("slow_rate", "reconnect_period", "rx_timeout_ms")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("must be finite")
        return v

    @model_validator(mode="after")
    def _joints(self) -> DynamixelConfig:
        seen: dict[int, str] = {}
        for name, j in self.joints().items():
            if j.id in seen:
                raise ValueError(f"{name} and {seen[j.id]} have the same id {j.id}")
            seen[j.id] = name
            if name in TRACKS and j.mode != VELOCITY_MODE:
                raise ValueError(
                    f"{name}: a track must be in operating mode 1 (velocity), not {j.mode}"
                )
            if name in FLIPPERS and j.mode not in (POSITION_MODE, EXTENDED_POSITION_MODE):
                raise ValueError(
                    f"{name}: a flipper must be in operating mode 3 (position) or 4 (extended), "
                    f"not {j.mode}"
                )
        return self

    def joints(self) -> dict[str, ServoJoint]:
        """The six joints, in JOINT_NAMES order."""
        return {name: getattr(self, name) for name in JOINT_NAMES}

    def joint_of_id(self, dxl_id: int) -> str:
        """The joint name of a servo ID; KeyError when no joint has it."""
        for name, j in self.joints().items():
            if j.id == dxl_id:
                return name
        raise KeyError(dxl_id)

    @property
    def bus_watchdog_units(self) -> int:
        """The Bus Watchdog register value (20 ms units)."""
        return self.bus_watchdog // 20


def _problems(exc: ValidationError) -> str:
    return "; ".join(
        f"{'.'.join(str(x) for x in err['loc']) or '(section)'}: "
        f"{err['msg'].removeprefix('Value error, ')}"
        for err in exc.errors()
    )


def dynamixel_config(robot: RobotModel) -> DynamixelConfig:
    """The validated ``[servos]`` section of ``robot`` (empty: the defaults).

    Also checks that the robot's flipper range maps into each flipper's position range.
    DynamixelConfigError naming the field otherwise.
    """
    try:
        cfg = DynamixelConfig.model_validate(robot.servos)
    except ValidationError as exc:
        raise DynamixelConfigError(f"robot {robot.name} [servos]: {_problems(exc)}") from None
    lim = robot.limits
    for name in FLIPPERS:
        j: ServoJoint = getattr(cfg, name)
        for angle in (lim.flipper_min, lim.flipper_max):
            try:
                angle_to_ticks(angle, j.zero_offset, j.direction, j.mode)
            except ValueError as exc:
                raise DynamixelConfigError(
                    f"robot {robot.name} [servos.{name}]: the flipper range does not fit: {exc}"
                ) from None
    return cfg
