"""The servo driver's clamps against a plain per-element reference, on seeded inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.servo_driver.limits import clamp_flippers, clamp_tracks, limits_of
from shared.robot import RobotModel

LIM = limits_of(RobotModel())


def test_tracks_clamped_both_ways() -> None:
    m = LIM.track_speed_max
    assert clamp_tracks(0.05, -0.05, LIM) == (0.05, -0.05)
    assert clamp_tracks(1.0, -1.0, LIM) == (m, -m)
    with pytest.raises(ValueError):
        clamp_tracks(math.nan, 0.0, LIM)
    with pytest.raises(ValueError):
        clamp_tracks(0.0, math.inf, LIM)


def _reference(t: float, p: float, dt: float) -> float:
    step = LIM.flipper_rate * dt
    v = t
    if v > p + step:
        v = p + step
    if v < p - step:
        v = p - step
    return min(max(v, LIM.flipper_min), LIM.flipper_max)


def test_flippers_rate_and_range_against_reference() -> None:
    rng = np.random.default_rng(3)
    for _ in range(300):
        t = rng.uniform(-3, 3, 4)
        p = rng.uniform(LIM.flipper_min, LIM.flipper_max, 4)
        dt = float(rng.uniform(0, 0.2))
        got = clamp_flippers(t, p, dt, LIM)
        want = [_reference(float(a), float(b), dt) for a, b in zip(t, p, strict=True)]
        assert np.allclose(got, want, atol=1e-15)
        assert np.all(np.abs(got - p) <= LIM.flipper_rate * dt + 1e-12) or np.any(
            (p < LIM.flipper_min) | (p > LIM.flipper_max)
        )


def test_flippers_refuse_bad_input() -> None:
    with pytest.raises(ValueError):
        clamp_flippers(np.array([0, 0, math.nan, 0]), np.zeros(4), 0.01, LIM)
    with pytest.raises(ValueError):
        clamp_flippers(np.zeros(3), np.zeros(4), 0.01, LIM)
