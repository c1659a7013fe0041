"""The robot file's [servos] section: defaults, merging over joint defaults, clear errors."""

from __future__ import annotations

import math
from typing import Any

import pytest

from services.servo_driver.dxl_config import (
    JOINT_NAMES,
    DynamixelConfig,
    DynamixelConfigError,
    dynamixel_config,
)
from shared.robot import RobotModel, load_robot


def _robot(servos: dict[str, Any], **limits: float) -> RobotModel:
    data: dict[str, Any] = {"servos": servos}
    if limits:
        data["limits"] = limits
    return RobotModel.model_validate(data)


def test_defaults_are_the_authors_robot() -> None:
    cfg = dynamixel_config(load_robot())
    ids = {name: j.id for name, j in cfg.joints().items()}
    assert ids == {
        "track_left": 4,
        "track_right": 3,
        "alpha_l": 6,
        "alpha_r": 1,
        "beta_l": 2,
        "beta_r": 5,
    }
    assert cfg.baud == 4_000_000 and cfg.protocol == 2.0
    assert cfg.bus_watchdog == 100 and cfg.bus_watchdog_units == 5 and cfg.slow_rate == 2.0
    assert [j.model for j in cfg.joints().values()] == [1030, 1030, 1020, 1020, 1020, 1020]
    assert [j.mode for j in cfg.joints().values()] == [1, 1, 3, 3, 3, 3]
    assert cfg.track_left.velocity_limit == 1023 and cfg.alpha_l.velocity_limit == 300
    assert cfg.alpha_l.position_p_gain == 800 and cfg.track_left.ratio == 1.0
    assert list(cfg.joints()) == list(JOINT_NAMES)
    assert cfg.joint_of_id(6) == "alpha_l"


def test_joint_table_merges_over_its_defaults() -> None:
    cfg = dynamixel_config(
        _robot({"port": "/dev/ttyDXL", "track_right": {"direction": 1, "ratio": 2.5}})
    )
    assert cfg.port == "/dev/ttyDXL"
    assert cfg.track_right.id == 3 and cfg.track_right.direction == 1
    assert cfg.track_right.ratio == 2.5 and cfg.track_right.model == 1030


def test_extended_mode_allowed_for_flippers() -> None:
    cfg = dynamixel_config(_robot({"beta_r": {"mode": 4, "zero_offset": 10000}}))
    assert cfg.beta_r.mode == 4


@pytest.mark.parametrize(
    ("servos", "match"),
    [
        ({"alpha_r": {"id": 4}}, "same id 4"),
        ({"baud": 123456}, "baud 123456 is not one of"),
        ({"protocol": 1.0}, "protocol 1.0 is not supported"),
        ({"bus_watchdog": 50}, "multiple of 20"),
        ({"bus_watchdog": 0}, "bus_watchdog"),
        ({"track_left": {"mode": 3}}, "track must be in operating mode 1"),
        ({"alpha_l": {"mode": 1}}, "flipper must be in operating mode 3"),
        ({"alpha_l": {"mode": 2}}, "operating mode 2 is not"),
        ({"alpha_l": {"direction": 0}}, "alpha_l.direction"),
        ({"alpha_l": {"zero_offset": 5000}}, "zero_offset 5000 is outside"),
        ({"alpha_l": {"id": 300}}, "alpha_l.id"),
        ({"track_left": {"velocity_limit": 2000}}, "velocity_limit"),
        ({"track_left": {"ratio": 0}}, "ratio"),
        ({"slow_rate": -1}, "slow_rate"),
        ({"prot": 2.0}, "prot"),
        ({"track_left": {"speed": 1}}, "track_left.speed"),
    ],
)
def test_bad_values_are_clear_errors(servos: dict[str, Any], match: str) -> None:
    with pytest.raises(DynamixelConfigError, match=match):
        dynamixel_config(_robot(servos))


def test_flipper_range_must_fit_position_mode() -> None:
    # zero offset near the end of the turn: +56 deg lifts the tip past tick 4095
    with pytest.raises(DynamixelConfigError, match=r"alpha_r\].*range does not fit"):
        dynamixel_config(_robot({"alpha_r": {"zero_offset": 3900}}))
    # the same offset is fine in extended position mode
    dynamixel_config(_robot({"alpha_r": {"zero_offset": 3900, "mode": 4}}))
    # a narrower robot range fits
    dynamixel_config(
        _robot({"alpha_r": {"zero_offset": 3900}}, flipper_min=-1.0, flipper_max=math.radians(5))
    )


def test_config_is_frozen_and_validates_directly() -> None:
    cfg = DynamixelConfig()
    with pytest.raises(Exception, match="frozen"):
        cfg.port = "x"  # type: ignore[misc]
    assert DynamixelConfig.model_validate({}).track_left.id == 4
