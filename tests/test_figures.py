"""Tests of shared.figures: the plan figure is written as a sane PNG, also for refusals."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from shared.elevation import ElevationMap
from shared.figures import (
    DPI,
    FIGSIZE,
    build_figure,
    drawn_indices,
    plot_plan,
)
from shared.kinematics import skeleton
from shared.plan_io import dicts_to_configurations
from shared.robot import RobotModel, load_robot

RES = 0.01
FLAT = 0.035  # inflated flat ground: r above the raw ground
BLOCK = 0.095  # inflated top of a 6 cm block


def synthetic_map() -> ElevationMap:
    """1.2 m x 0.8 m: flat at 0.035 m, a block (x in [0.6, 0.9]) at 0.095 m."""
    rows, cols = 81, 121
    h = np.full((rows, cols), FLAT)
    x = np.arange(cols) * RES
    h[:, (x >= 0.6) & (x <= 0.9)] = BLOCK
    h[:3, :3] = np.nan  # an unknown corner
    return ElevationMap(h, RES, (0.0, 0.0), "synthetic")


def configuration(
    robot: RobotModel,
    x: float,
    z: float,
    pitch: float = 0.0,
    flippers: float = 0.0,
    y: float = 0.4,
    s0: float = 0.1,
) -> dict[str, Any]:
    """A plan dict for heading +x with S_middle,2 at (x, y, z)."""
    half = 0.5 * robot.geometry.track_separation
    return {
        "s_l2": [x, y + half, z],
        "s_r2": [x, y - half, z],
        "yaw": 0.0,
        "pitch": pitch,
        "roll": 0.0,
        "alpha_l": flippers,
        "alpha_r": flippers,
        "beta_l": 0.0,
        "beta_r": 0.0,
        "s": x - s0,
        "cost": 0.0,
        "clearance": 0.001,
        "stability_margin": 0.03,
        "support": {"left": True, "right": flippers == 0.0},
    }


def hand_made(robot: RobotModel) -> list[dict[str, Any]]:
    """Flat with flippers at 0, then nose up with the front flippers raised."""
    flat = [configuration(robot, x, FLAT) for x in np.arange(0.1, 0.3, 0.015)]
    pitched = [
        configuration(robot, x, FLAT, pitch=-math.radians(5 * k), flippers=math.radians(10 * k))
        for k, x in enumerate(np.arange(0.3, 0.4, 0.015), start=1)
    ]
    return flat + pitched


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return load_robot()


def assert_png(path: Path) -> None:
    assert path.exists() and path.stat().st_size > 10_000
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert im.format == "PNG"
        w, h = im.size
    assert abs(w - FIGSIZE[0] * DPI) < 0.2 * FIGSIZE[0] * DPI
    assert abs(h - FIGSIZE[1] * DPI) < 0.2 * FIGSIZE[1] * DPI


def test_plan_figure(tmp_path: Path, robot: RobotModel) -> None:
    out = tmp_path / "plan.png"
    plot_plan(out, synthetic_map(), robot, hand_made(robot), title="synthetic plan")
    assert_png(out)


def test_refusal_figure(tmp_path: Path, robot: RobotModel) -> None:
    confs = hand_made(robot)
    refusal = {
        "check": "clearance",
        "s": 0.315,
        "position": [0.415, 0.4],
        "message": "front flipper would enter the block",
    }
    out = tmp_path / "refusal.png"
    plot_plan(out, synthetic_map(), robot, confs, title="refused", refusal=refusal, every=3)
    assert_png(out)


def test_empty_refusal_figure(tmp_path: Path, robot: RobotModel) -> None:
    refusal = {
        "check": "support",
        "s": 0.0,
        "position": [0.1, 0.4],
        "message": "no start configuration",
    }
    out = tmp_path / "empty.png"
    plot_plan(out, synthetic_map(), robot, [], title="nothing", refusal=refusal)
    assert_png(out)


def test_q_midpoint_reproduces_s_l2(robot: RobotModel) -> None:
    confs = hand_made(robot)
    sk = skeleton(dicts_to_configurations(confs), robot)
    np.testing.assert_allclose(sk.l2, [c["s_l2"] for c in confs], atol=1e-12)
    np.testing.assert_allclose(sk.r2, [c["s_r2"] for c in confs], atol=1e-12)


def test_drawn_indices() -> None:
    assert drawn_indices(0, None).size == 0
    idx = drawn_indices(100, None)
    assert 10 <= idx.size <= 14 and idx[0] == 0 and idx[-1] == 99
    assert list(drawn_indices(7, 3)) == [0, 3, 6]
    assert list(drawn_indices(8, 3)) == [0, 3, 6, 7]


def test_top_view_extent_and_crop(robot: RobotModel) -> None:
    emap = synthetic_map()
    fig = build_figure(emap, robot, hand_made(robot), title="t")
    top = next(ax for ax in fig.get_axes() if ax.get_images())
    im = top.get_images()[0]
    np.testing.assert_allclose(im.get_extent(), emap.extent)
    x0, x1 = top.get_xlim()
    assert x0 == pytest.approx(emap.extent[0]) and x1 < emap.extent[1]  # cropped on the right


def test_diagonal_rolled_and_sparse_fields(tmp_path: Path, robot: RobotModel) -> None:
    """Any heading, a rolled base, and configurations without the optional metrics."""
    yaw, roll = math.radians(30.0), math.radians(8.0)
    confs = []
    for s in np.arange(0.0, 0.3, 0.03):
        c = configuration(robot, 0.0, FLAT + 0.01, y=0.0, s0=0.0)
        o = np.array([0.2 + s * math.cos(yaw), 0.2 + s * math.sin(yaw), FLAT + 0.01])
        yb = np.array(
            [-math.sin(yaw) * math.cos(roll), math.cos(yaw) * math.cos(roll), math.sin(roll)]
        )
        half = 0.5 * robot.geometry.track_separation
        c.update(
            s_l2=(o + half * yb).tolist(),
            s_r2=(o - half * yb).tolist(),
            yaw=yaw,
            roll=roll,
            s=float(s),
        )
        for k in ("clearance", "stability_margin", "support"):
            del c[k]
        confs.append(c)
    sk = skeleton(dicts_to_configurations(confs), robot)
    np.testing.assert_allclose(sk.l2, [c["s_l2"] for c in confs], atol=1e-12)
    out = tmp_path / "diag.png"
    plot_plan(out, synthetic_map(), robot, confs, title="diagonal", every=1)
    assert_png(out)
