"""Tests of the independent plan validator (tests/independent_check.py): hand-built poses on
hand-built maps, each check shown to pass on a valid case and to fail on a broken one."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.elevation import ElevationMap
from shared.robot import load_robot
from tests.independent_check import (
    BruteInflation,
    configuration_metrics,
    rotation,
    support_margin,
    validate_plan,
)

ROBOT = load_robot()
R_WHEEL = ROBOT.geometry.wheel_radius  # 0.035
LB = ROBOT.geometry.base_length  # 0.145
LF = ROBOT.geometry.front_flipper_length  # 0.135
LR = ROBOT.geometry.rear_flipper_length  # 0.135
W = ROBOT.geometry.track_separation  # 0.12
RES = 0.005
DEG = math.pi / 180.0


def grid(heights: np.ndarray) -> ElevationMap:
    """Map over x in [-0.3, -0.3 + cols*RES), y in [-0.3, ...) (cell centres)."""
    return ElevationMap(heights, RES, (-0.3, -0.3))


def flat(rows: int = 120, cols: int = 200) -> np.ndarray:
    return np.zeros((rows, cols))  # x in [-0.3, 0.695], y in [-0.3, 0.295]


def xs(cols: int = 200) -> np.ndarray:
    return -0.3 + RES * np.arange(cols)


def config(
    o: tuple[float, float, float] = (0.0, 0.0, R_WHEEL),
    yaw: float = 0.0,
    pitch: float = 0.0,
    roll: float = 0.0,
    alpha: tuple[float, float] = (0.0, 0.0),
    beta: tuple[float, float] = (0.0, 0.0),
) -> dict:
    """A plan configuration with S_l2, S_r2 = O +- w/2 y_B; y_B written out by hand from
    R = Rz(yaw) Ry(pitch) Rx(roll): y_B = (cy sp sr - sy cr, sy sp sr + cy cr, cp sr)."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    yb = np.array([cy * sp * sr - sy * cr, sy * sp * sr + cy * cr, cp * sr])
    o_ = np.asarray(o, dtype=float)
    return {
        "s_l2": (o_ + 0.5 * W * yb).tolist(),
        "s_r2": (o_ - 0.5 * W * yb).tolist(),
        "yaw": yaw,
        "pitch": pitch,
        "roll": roll,
        "alpha_l": alpha[0],
        "alpha_r": alpha[1],
        "beta_l": beta[0],
        "beta_r": beta[1],
    }


def plan(*cfgs: dict) -> dict:
    return {"configurations": list(cfgs)}


def has(problems: list[str], check: str, index: int | None = None) -> bool:
    prefix = "" if index is None else f"config {index}: "
    return any(p.startswith(prefix) and check in p for p in problems)


# Poses on flat ground with the rear S2 on the ground and the front flipper reaching down
# (nose up by 10 / 20 deg), and nose down by 10 deg with S1 on the ground.
def nose_up(deg: float, front_down: bool = True) -> dict:
    th = -deg * DEG  # pitch < 0: nose up
    # rear flipper lies flat on the ground: beta + theta = 0
    beta = -th
    # front tip on the ground: LB sin(deg) + LF sin(alpha - theta) = 0 ... (front dir at elev.
    # alpha - theta measured from horizontal, since the front direction is (cos, sin)(alpha-theta))
    alpha = th - math.asin(LB * math.sin(-th) / LF) if front_down else 0.0
    return config(pitch=th, alpha=(alpha, alpha), beta=(beta, beta))


def nose_down10() -> dict:
    th = 10 * DEG
    z = R_WHEEL + LB * math.sin(th)  # S1 on the ground, S2 raised
    beta = -th - math.asin(LB * math.sin(th) / LR)  # rear tip on the ground
    return config(o=(0.0, 0.0, z), pitch=th, alpha=(th, th), beta=(beta, beta))


# ------------------------------------------------------------------------------------------
# building blocks


def test_rotation_conventions() -> None:
    R = rotation(0.0, 0.3, 0.0)
    assert R[2, 0] < 0.0  # pitch > 0: x_B points down (nose down)
    R = rotation(0.0, 0.0, 0.3)
    assert R[2, 1] > 0.0  # roll > 0: y_B points up (left side lifted)
    R = rotation(math.pi / 2, 0.0, 0.0)
    np.testing.assert_allclose(R[:, 0], [0.0, 1.0, 0.0], atol=1e-12)
    y, p, r = 0.4, -0.2, 0.3
    Rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    np.testing.assert_allclose(rotation(y, p, r), Rz @ Ry @ Rx, atol=1e-12)


def test_brute_inflation_values() -> None:
    h = flat(40, 40)
    h[20, 20] = 0.1
    h[5, 5] = np.nan
    m = grid(h)
    infl = BruteInflation(m, R_WHEEL)
    d = infl.at_cells(
        np.array([20, 20, 20, 20, 30, 5, 5, 12, 13]), np.array([20, 22, 27, 28, 30, 5, 12, 5, 5])
    )
    assert d[0] == pytest.approx(0.135)
    assert d[1] == pytest.approx(0.1 + math.sqrt(R_WHEEL**2 - 0.01**2))
    assert d[2] == pytest.approx(0.1)  # exactly on the rim: 7 cells = 0.035
    assert d[3] == pytest.approx(R_WHEEL)  # beyond the pillar's reach: flat ground + r
    assert d[4] == pytest.approx(R_WHEEL)
    assert math.isnan(d[5]) and math.isnan(d[6]) and math.isnan(d[7])  # NaN within r
    assert d[8] == pytest.approx(R_WHEEL)  # 8 cells from the NaN: known


def test_support_margin_shapes() -> None:
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]], dtype=float)
    assert support_margin(sq, np.array([0.5, 0.5])) == pytest.approx(0.5)
    assert support_margin(sq, np.array([0.5, 0.9])) == pytest.approx(0.1)
    assert support_margin(sq, np.array([2.0, 0.5])) == pytest.approx(-1.0)
    line = np.array([[0, 0], [1, 0], [2, 0]], dtype=float)
    assert support_margin(line, np.array([1.0, 0.0])) == pytest.approx(0.0)
    assert support_margin(line, np.array([1.0, 0.5])) == pytest.approx(-0.5)
    assert support_margin(line, np.array([3.0, 0.0])) == pytest.approx(-1.0)
    assert support_margin(np.array([[1.0, 1.0]]), np.array([1.0, 2.0])) == pytest.approx(-1.0)


# ------------------------------------------------------------------------------------------
# flat ground


def test_resting_on_flat_ground_passes() -> None:
    m = grid(flat())
    assert validate_plan(plan(config()), m, ROBOT) == []
    met = configuration_metrics(config(), m, ROBOT)
    assert met["clearance"] == pytest.approx(0.0, abs=1e-12)
    assert met["support"] == {"left": True, "right": True}
    # base centre at x = L_b/2; the support polygon spans |y| <= w/2 (rear..front tips)
    assert met["stability_margin"] == pytest.approx(W / 2, abs=1e-6)


def test_resting_with_yaw_passes() -> None:
    m = grid(flat())
    assert validate_plan(plan(config(o=(0.2, 0.0, R_WHEEL), yaw=0.7)), m, ROBOT) == []


def test_one_cm_lower_fails_clearance() -> None:
    probs = validate_plan(plan(config(o=(0.0, 0.0, R_WHEEL - 0.01))), grid(flat()), ROBOT)
    assert has(probs, "clearance -10.0 mm", 0)
    assert not has(probs, "support")


def test_one_cm_higher_fails_support() -> None:
    probs = validate_plan(plan(config(o=(0.0, 0.0, R_WHEEL + 0.01))), grid(flat()), ROBOT)
    assert has(probs, "support: left side", 0) and has(probs, "support: right side", 0)
    assert not has(probs, "clearance")
    # within eps it is still touching
    assert validate_plan(plan(config(o=(0.0, 0.0, R_WHEEL + 0.004))), grid(flat()), ROBOT) == []
    assert validate_plan(plan(config(o=(0.0, 0.0, R_WHEEL - 0.0015))), grid(flat()), ROBOT) == []


def test_front_flipper_down_into_ground_fails_clearance_there() -> None:
    c = config(alpha=(-30 * DEG, 0.0))
    probs = validate_plan(plan(c), grid(flat()), ROBOT)
    clear = [p for p in probs if "clearance" in p]
    assert len(clear) == 1
    assert "at left front flipper" in clear[0]
    assert f"{-LF * 0.5 * 1000:.1f} mm" in clear[0]  # the tip is L_f sin 30 below
    assert "right" not in clear[0]
    # rear flipper down into the ground, right side
    probs = validate_plan(plan(config(beta=(0.0, -20 * DEG))), grid(flat()), ROBOT)
    assert has(probs, "clearance") and "at right rear flipper" in probs[0]
    # raised flippers are fine
    assert validate_plan(plan(config(alpha=(40 * DEG, 40 * DEG))), grid(flat()), ROBOT) == []


def test_pitched_poses_on_flat_ground_pass() -> None:
    m = grid(flat())
    for c in (nose_up(10), nose_up(20), nose_down10()):
        assert validate_plan(plan(c), m, ROBOT) == []


def test_pitch_range() -> None:
    m = grid(flat())
    probs = validate_plan(plan(config(pitch=61 * DEG)), m, ROBOT)
    assert has(probs, "pitch_range", 0)
    probs = validate_plan(plan(config(pitch=-61 * DEG)), m, ROBOT)
    assert has(probs, "pitch_range", 0)
    probs = validate_plan(plan(config(pitch=59 * DEG)), m, ROBOT)
    assert not has(probs, "pitch_range")  # other checks fail, not this one


def test_roll_and_flipper_range() -> None:
    m = grid(flat())
    assert has(validate_plan(plan(config(roll=46 * DEG)), m, ROBOT), "roll_range", 0)
    assert not has(validate_plan(plan(config(roll=44 * DEG)), m, ROBOT), "roll_range")
    probs = validate_plan(plan(config(alpha=(0.0, 57 * DEG))), m, ROBOT)
    assert has(probs, "flipper_range: alpha_r", 0) and not has(probs, "alpha_l")
    assert validate_plan(plan(config(alpha=(ROBOT.limits.flipper_max,) * 2)), m, ROBOT) == []


def test_roll_on_side_slope_passes_and_sign_matters() -> None:
    k = math.tan(20 * DEG)
    y = -0.3 + RES * np.arange(120)
    h = np.tile((k * y)[:, None], (1, 200))  # ground rises to the left (+y)
    m = grid(h)
    z = R_WHEEL * math.sqrt(1 + k * k)  # S2 points at distance r from the plane
    assert validate_plan(plan(config(o=(0.0, 0.0, z), roll=20 * DEG)), m, ROBOT) == []
    probs = validate_plan(plan(config(o=(0.0, 0.0, z), roll=-20 * DEG)), m, ROBOT)
    assert has(probs, "clearance") and has(probs, "support")


def test_pitch_on_downhill_slope_passes() -> None:
    k = math.tan(15 * DEG)
    h = np.tile(-k * xs()[None, :], (120, 1))  # ground falls along +x: nose down, pitch > 0
    z = R_WHEEL * math.sqrt(1 + k * k)
    m = grid(h)
    assert validate_plan(plan(config(o=(0.0, 0.0, z), pitch=15 * DEG)), m, ROBOT) == []
    assert has(validate_plan(plan(config(o=(0.0, 0.0, z), pitch=-15 * DEG)), m, ROBOT), "clearance")


# ------------------------------------------------------------------------------------------
# between configurations


def test_consecutive_steps() -> None:
    m = grid(flat())
    # rest -> nose up 10 -> rest: flippers change by < 0.6 rad, pitch by 10 deg
    assert validate_plan(plan(config(), nose_up(10), config()), m, ROBOT) == []
    assert validate_plan(plan(nose_up(10), nose_down10()), m, ROBOT) != []
    probs = validate_plan(plan(nose_up(10), nose_down10()), m, ROBOT)  # 20 deg of pitch
    assert probs == [p for p in probs if p.startswith("config 1: step_pitch")]
    assert len(probs) == 1 and "20.00 deg" in probs[0]


def test_step_flipper_roll_height() -> None:
    m = grid(flat())
    probs = validate_plan(plan(config(), config(alpha=(0.0, 0.61))), m, ROBOT)
    assert len(probs) == 1 and has(probs, "step_flipper alpha_r", 1)
    assert validate_plan(plan(config(), config(alpha=(0.0, 0.59))), m, ROBOT) == []
    probs = validate_plan(plan(config(roll=44 * DEG), config(roll=33 * DEG)), m, ROBOT)
    assert has(probs, "step_roll", 1)
    probs = validate_plan(plan(config(), config(o=(0.0, 0.0, R_WHEEL + 0.031))), m, ROBOT)
    assert has(probs, "step_height", 1)
    probs = validate_plan(plan(config(), config(o=(0.0, 0.0, R_WHEEL + 0.029))), m, ROBOT)
    assert not has(probs, "step_height")


def test_sweep_through_a_pillar_fails_when_enabled() -> None:
    h = flat(160, 200)  # y in [-0.3, 0.495]
    h[95, 95] = 0.1  # pillar at (0.175, 0.175): clear of the robot at yaw 0 and yaw 90 deg
    m = grid(h)
    p = plan(config(yaw=0.0), config(yaw=90 * DEG))
    assert validate_plan(p, m, ROBOT) == []
    probs = validate_plan(p, m, ROBOT, check_sweep=True)
    assert len(probs) == 1 and has(probs, "sweep", 1)
    h[95, 95] = 0.0
    assert validate_plan(p, grid(h), ROBOT, check_sweep=True) == []


# ------------------------------------------------------------------------------------------
# consistency and the map


def test_inconsistent_axle_points_fail() -> None:
    m = grid(flat())
    c = config()
    c["s_r2"] = [c["s_r2"][0] + 0.01, c["s_r2"][1], c["s_r2"][2]]
    assert has(validate_plan(plan(c), m, ROBOT), "consistency", 0)
    c = config()
    c["yaw"] = 5 * DEG  # axle points of yaw 0, angle of 5 deg: 10.5 mm off
    assert has(validate_plan(plan(c), m, ROBOT), "consistency", 0)
    c = config(roll=10 * DEG)
    c["roll"] = 0.0
    assert has(validate_plan(plan(c), m, ROBOT), "consistency", 0)


def test_malformed_configuration() -> None:
    c = config()
    del c["beta_r"]
    assert has(validate_plan(plan(c), grid(flat()), ROBOT), "malformed", 0)
    assert validate_plan({"configurations": []}, grid(flat()), ROBOT) == ["plan: no configurations"]


def test_unknown_cell_fails() -> None:
    h = flat()
    h[60 + 6, 60 + 20] = np.nan  # cell (x=0.1, y=0.03), under the belly
    probs = validate_plan(plan(config()), grid(h), ROBOT)
    assert has(probs, "unknown_cell", 0) and "belly" in probs[0]
    # a NaN more than r from every body point is harmless
    h = flat()
    h[60 + 30, 60 + 20] = np.nan  # y = 0.15: 9 cm from the left track
    assert validate_plan(plan(config()), grid(h), ROBOT) == []


def test_outside_map_fails() -> None:
    m = grid(flat())
    probs = validate_plan(plan(config(o=(-0.2, 0.0, R_WHEEL))), m, ROBOT)  # rear tips at -0.335
    assert has(probs, "outside_map", 0) and "rear flipper" in probs[0]


# ------------------------------------------------------------------------------------------
# a 5 cm block


def block_map(x_from: float | None = None, x_to: float | None = None) -> ElevationMap:
    x = xs()
    top = np.ones_like(x, dtype=bool)
    if x_from is not None:
        top &= x >= x_from - 1e-9
    if x_to is not None:
        top &= x <= x_to + 1e-9
    return grid(np.tile(np.where(top, 0.05, 0.0)[None, :], (120, 1)))


def test_on_top_of_a_block_near_its_edge_passes() -> None:
    # block for x <= 0.2: tracks on top, front flipper held level over the drop
    m = block_map(x_to=0.2)
    assert validate_plan(plan(config(o=(0.0, 0.0, 0.085))), m, ROBOT) == []
    # the same robot at ground level is inside the block
    assert has(validate_plan(plan(config()), m, ROBOT), "clearance", 0)
    # ... and 1 cm low on top of it
    assert has(validate_plan(plan(config(o=(0.0, 0.0, 0.075))), m, ROBOT), "clearance", 0)
    # fully on top of a wide block
    assert validate_plan(plan(config(o=(0.1, 0.0, 0.085))), block_map(x_from=-0.2), ROBOT) == []


def test_in_front_of_a_block_face() -> None:
    m = block_map(x_from=0.25)
    probs = validate_plan(plan(config()), m, ROBOT)  # front tips at 0.28 in the face
    assert has(probs, "clearance", 0) and "front flipper" in probs[0] and "rear" not in probs[0]
    # flippers raised by 40 deg clear the rounded edge
    assert validate_plan(plan(config(alpha=(40 * DEG, 40 * DEG))), m, ROBOT) == []


# ------------------------------------------------------------------------------------------
# stability


def test_only_rear_flippers_touching_fails_stability() -> None:
    m = grid(flat())
    c = nose_up(20, front_down=False)  # rests on the rear axle and rear flippers only
    probs = validate_plan(plan(c), m, ROBOT)
    assert len(probs) == 1 and has(probs, "stability", 0)
    met = configuration_metrics(c, m, ROBOT)
    assert met["support"] == {"left": True, "right": True}
    # the CoG is L_b/2 cos 20 deg ahead of S2; the touching samples reach ~eps / tan 20 deg ahead
    assert -0.5 * LB * math.cos(20 * DEG) < met["stability_margin"] < -0.045
    # with the front flippers down to the ground it is stable
    assert validate_plan(plan(nose_up(20)), m, ROBOT) == []


def test_one_sided_support_line_fails_stability() -> None:
    # rolled onto the right track only (left side raised, touching only along one line)
    m = grid(flat())
    c = config(o=(0.0, 0.0, R_WHEEL + 0.5 * W * math.sin(10 * DEG)), roll=10 * DEG)
    probs = validate_plan(plan(c), m, ROBOT)
    assert has(probs, "support: left side", 0) and has(probs, "stability", 0)
