"""The servo driver's safety clamps, as pure functions (tested in tests/test_servo_limits.py).

Every command the driver sends passes these, whatever the follower asked for:
track speeds within +-``track_speed_max``; flipper targets within the robot's range and moving
at most ``flipper_rate * dt`` from the previous target; non-finite values refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from shared.robot import RobotModel

FloatArray = NDArray[np.float64]

__all__ = ["JointLimits", "clamp_flippers", "clamp_tracks", "limits_of"]


@dataclass(frozen=True)
class JointLimits:
    track_speed_max: float  # m/s
    flipper_min: float  # rad
    flipper_max: float  # rad
    flipper_rate: float  # rad/s


def limits_of(robot: RobotModel) -> JointLimits:
    lim = robot.limits
    return JointLimits(lim.track_speed_max, lim.flipper_min, lim.flipper_max, lim.flipper_rate)


def clamp_tracks(left: float, right: float, lim: JointLimits) -> tuple[float, float]:
    """Track speeds (m/s) clamped to +-track_speed_max; ValueError when not finite."""
    if not (math.isfinite(left) and math.isfinite(right)):
        raise ValueError(f"track speeds must be finite, got ({left}, {right})")
    m = lim.track_speed_max
    return (min(max(left, -m), m), min(max(right, -m), m))


def clamp_flippers(
    target: FloatArray, previous: FloatArray, dt: float, lim: JointLimits
) -> FloatArray:
    """Flipper targets (4,) in range and within ``flipper_rate * dt`` of ``previous`` (4,).

    ``dt`` (s) >= 0 is the time since ``previous`` was sent. ValueError when not finite.
    """
    t = np.asarray(target, dtype=np.float64)
    if t.shape != (4,) or not np.all(np.isfinite(t)):
        raise ValueError(f"flipper targets must be 4 finite angles, got {target!r}")
    step = lim.flipper_rate * max(dt, 0.0)
    p = np.asarray(previous, dtype=np.float64)
    moved = np.clip(t, p - step, p + step)
    return np.clip(moved, lim.flipper_min, lim.flipper_max)
