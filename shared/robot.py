"""The robot model: one TOML file in sections (METHOD section 2), validated by pydantic.

Lengths are metres, angles radians, following METHOD section 1's conventions.
A different robot is a different file, never a code change.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from shared.toml_file import read_toml

DEFAULT_ROBOT_FILE = Path(__file__).with_name("robots") / "star_center.toml"


class RobotFileError(ValueError):
    """A robot file that cannot be used, with a message naming the field and the problem."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Geometry(_Section):
    wheel_radius: float = Field(0.035, gt=0, description="track / wheel radius r (m)")
    base_length: float = Field(0.145, gt=0, description="rear axle S2 to front axle S1 (m)")
    front_flipper_length: float = Field(0.135, gt=0, description="S1 to S0 (m)")
    rear_flipper_length: float = Field(0.135, gt=0, description="S2 to S3 (m)")
    track_separation: float = Field(0.12, gt=0, description="S_l2 to S_r2 (m)")


class Limits(_Section):
    flipper_min: float = Field(math.radians(-90.0), description="lowest flipper angle (rad)")
    flipper_max: float = Field(math.radians(56.0), description="highest flipper angle (rad)")
    pitch_min: float = Field(math.radians(-60.0), description="rad; pitch > 0 is nose down")
    pitch_max: float = Field(math.radians(60.0), description="rad")
    roll_min: float = Field(math.radians(-45.0), description="rad; roll > 0 lifts the left side")
    roll_max: float = Field(math.radians(45.0), description="rad")
    flipper_rate: float = Field(2.0, gt=0, description="flipper speed limit (rad/s)")
    track_speed_max: float = Field(0.2, gt=0, description="track surface speed limit (m/s)")

    @model_validator(mode="after")
    def _ranges(self) -> Limits:
        for name in ("flipper", "pitch", "roll"):
            lo, hi = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(f"{name} range must be finite, got [{lo}, {hi}]")
            if lo > hi:
                raise ValueError(f"{name}_min ({lo}) is greater than {name}_max ({hi})")
            if abs(lo) > math.pi or abs(hi) > math.pi:
                raise ValueError(f"{name} range [{lo}, {hi}] is not in radians within [-pi, pi]")
        # the flippers' first contact in a tilted plane (shared.contact) is found for ranges
        # under a half turn: a wider one would lose contacts reached through its lower end
        if self.flipper_max - self.flipper_min >= math.pi:
            raise ValueError(
                f"flipper range [{self.flipper_min}, {self.flipper_max}] spans "
                f"{math.degrees(self.flipper_max - self.flipper_min):.1f} deg: the planner "
                "handles flipper ranges under 180 deg"
            )
        return self


class Mass(_Section):
    mass: float = Field(1.6, gt=0, description="total mass (kg)")
    cog: tuple[float, float, float] | None = Field(
        None, description="centre of gravity in B (m); default: centre of the base rectangle"
    )


class MotionCapture(_Section):
    rigid_body_offset: tuple[float, float, float] | None = Field(
        None, description="rigid body origin in B (m); default: base centre (L_b/2, 0, 0)"
    )


class RobotModel(_Section):
    """All of a robot: geometry, limits, mass, motion capture (servos come with the driver)."""

    name: str = "star_center"
    geometry: Geometry = Geometry()
    limits: Limits = Limits()
    mass: Mass = Mass()
    motion_capture: MotionCapture = MotionCapture()
    servos: dict[str, Any] = Field(default_factory=dict, description="driver section; not geometry")

    @property
    def cog_body(self) -> tuple[float, float, float]:
        if self.mass.cog is not None:
            return self.mass.cog
        return (0.5 * self.geometry.base_length, 0.0, 0.0)

    @property
    def rigid_body_offset(self) -> tuple[float, float, float]:
        if self.motion_capture.rigid_body_offset is not None:
            return self.motion_capture.rigid_body_offset
        return (0.5 * self.geometry.base_length, 0.0, 0.0)

    def identity(self) -> dict[str, Any]:
        """What must be equal for two robots to match: geometry and limits (METHOD 3)."""
        return {"geometry": self.geometry.model_dump(), "limits": self.limits.model_dump()}

    def matches(self, other: RobotModel) -> bool:
        return self.identity() == other.identity()


def load_robot(path: str | Path | None = None) -> RobotModel:
    """Read and validate a robot TOML file (None: the built-in default robot)."""
    p = Path(path) if path is not None else DEFAULT_ROBOT_FILE
    data = read_toml(p, "robot file", RobotFileError)
    return robot_from_dict(data, str(p))


def robot_from_dict(data: dict[str, Any], where: str = "robot") -> RobotModel:
    try:
        return RobotModel.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(x) for x in err['loc']) or '(file)'}: {err['msg']}"
            for err in exc.errors()
        )
        raise RobotFileError(f"{where}: {problems}") from None
