"""The simulated world's quasi-static core (services/sim/world.py).

The references here share no code with the world: body points come from
``shared.kinematics.skeleton`` and are sampled densely (segments every h/4 or h/8, the belly
every twice that), D is looked up by nearest cell, and the rest is found by a brute-force grid
over (pitch, roll). Seeded; the whole file runs in a few seconds.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.world import (
    Params,
    QuasiStaticWorld,
    SolverOptions,
    WorldError,
    WorldGrid,
    exact_clearance,
    rest_pose,
)
from shared.contact import Grid, segment_gaps
from shared.deployment import SimConfig
from shared.elevation import ElevationMap
from shared.inflation import inflate_map
from shared.kinematics import NQ, OX, OY, OZ, PITCH, ROLL, YAW, rotation, skeleton
from shared.maps import load_map
from shared.pose import base_from_rigid_body, quaternion_from_euler, wrap_angle
from shared.robot import RobotModel

ROBOT = RobotModel()
G = ROBOT.geometry
R = G.wheel_radius
DEG = math.pi / 180.0


# --------------------------------------------------------------------------------------------
# independent references


def body_points(q: np.ndarray, robot: RobotModel, spacing: float) -> np.ndarray:
    """Dense points (K, P, 3) of the skeletons of configurations q (K, NQ): the six segments
    every <= spacing (ends included) and the belly on a grid every <= 2 * spacing."""
    sk = skeleton(q, robot)
    parts = []
    for a, b in (
        (sk.l2, sk.l1),
        (sk.r2, sk.r1),
        (sk.l1, sk.l0),
        (sk.r1, sk.r0),
        (sk.l2, sk.l3),
        (sk.r2, sk.r3),
    ):
        n = max(2, math.ceil(0.3 / spacing) + 1)
        t = np.linspace(0.0, 1.0, n)[None, :, None]
        parts.append(a[:, None, :] + t * (b - a)[:, None, :])
    nu = math.ceil(robot.geometry.base_length / (2 * spacing)) + 1
    nv = math.ceil(robot.geometry.track_separation / (2 * spacing)) + 1
    u, v = np.meshgrid(np.linspace(0, 1, nu), np.linspace(0, 1, nv), indexing="ij")
    u, v = u.ravel()[None, :, None], v.ravel()[None, :, None]
    rear = sk.r2[:, None, :] + v * (sk.l2 - sk.r2)[:, None, :]
    front = sk.r1[:, None, :] + v * (sk.l1 - sk.r1)[:, None, :]
    parts.append(rear + u * (front - rear))
    return np.concatenate(parts, axis=1)


def lookup(emap: ElevationMap, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """D by nearest cell; -inf for unknown cells (no ground); AssertionError when outside."""
    row, col = emap.cell_of(x, y)
    assert np.all(emap.contains(x, y)), "a body point is outside the map"
    d = emap.heights[row, col]
    return np.where(np.isnan(d), -np.inf, d)


def dense_clearance(emap: ElevationMap, q: np.ndarray, spacing: float | None = None) -> float:
    """min of z - D over body points of one configuration (NQ,) sampled every ``spacing``
    (default h/4) along the segments and every 2 ``spacing`` over the belly."""
    h = emap.resolution / 4 if spacing is None else spacing
    p = body_points(np.asarray(q, float)[None, :], ROBOT, h)[0]
    return float(np.min(p[:, 2] - lookup(emap, p[:, 0], p[:, 1])))


def lookup_up(emap: ElevationMap, x: np.ndarray, y: np.ndarray, half: float) -> np.ndarray:
    """The highest D of the cells touching the square of half-side ``half`` (< h / 2) around
    each point: a sample standing for the body within ``half`` of it, conservatively."""
    return np.maximum.reduce(
        [lookup(emap, x + sx * half, y + sy * half) for sx in (-1, 1) for sy in (-1, 1)]
    )


def brute_rest(
    emap: ElevationMap,
    x: float,
    y: float,
    yaw: float,
    flippers: tuple[float, ...],
    pitch: tuple[float, float],
    roll: tuple[float, float],
) -> tuple[float, float, float]:
    """An upper bound of the lowest CoG (m) over (pitch, roll) in the given windows (rad):
    grids every 0.5 deg (body sampled every h/2), then every 0.05 deg within 0.6 deg of the
    coarse best (every h/4), each sample standing conservatively for the body around it
    (:func:`lookup_up`), so every pose of the grid is feasible at the CoG height found.
    Returns (cog height, pitch, roll)."""

    def grid(pp: np.ndarray, rr: np.ndarray, spacing: float) -> tuple[np.ndarray, ...]:
        pg, rg = (a.ravel() for a in np.meshgrid(pp, rr, indexing="ij"))
        cog = np.empty(pg.shape)
        for s in range(0, pg.size, 256):
            q = np.zeros((pg[s : s + 256].size, NQ))
            q[:, OX], q[:, OY], q[:, YAW] = x, y, yaw
            q[:, PITCH], q[:, ROLL] = pg[s : s + 256], rg[s : s + 256]
            q[:, 6:10] = flippers
            p = body_points(q, ROBOT, spacing)
            d = lookup_up(emap, p[..., 0], p[..., 1], spacing)
            z = (d - p[..., 2]).max(axis=1)
            rot = rotation(q[:, YAW], q[:, PITCH], q[:, ROLL])
            cog[s : s + 256] = z + rot[:, 2, :] @ np.asarray(ROBOT.cog_body)
        return cog, pg, rg

    h = emap.resolution
    coarse = grid(np.arange(*pitch, 0.5 * DEG), np.arange(*roll, 0.5 * DEG), h / 2)
    j = int(np.argmin(coarse[0]))
    fine_steps = np.arange(-0.6, 0.6001, 0.05) * DEG
    cog, pg, rg = grid(coarse[1][j] + fine_steps, coarse[2][j] + fine_steps, h / 4)
    j = int(np.argmin(cog))
    return float(cog[j]), float(pg[j]), float(rg[j])


def flat(h: float = 0.02, shape: tuple[int, int] = (100, 140), res: float = 0.005) -> ElevationMap:
    """An inflated map of flat ground of height h (D = h + r), origin (-0.3, -0.25)."""
    return ElevationMap(np.full(shape, h + R), res, (-0.3, -0.25))


def inflated(heights: np.ndarray, res: float, origin: tuple[float, float]) -> ElevationMap:
    return inflate_map(ElevationMap(heights, res, origin), R)


def cog_of(emap: ElevationMap, x: float, y: float, yaw: float, rest) -> float:  # noqa: ANN001
    rot = rotation(np.array(yaw), np.array(rest.pitch), np.array(rest.roll))
    return float(rest.z + rot[2] @ np.asarray(ROBOT.cog_body))


def config(x: float, y: float, yaw: float, flippers, rest) -> np.ndarray:  # noqa: ANN001
    q = np.zeros(NQ)
    q[OX], q[OY], q[OZ], q[YAW], q[PITCH], q[ROLL] = (
        rest.x,
        rest.y,
        rest.z,
        yaw,
        rest.pitch,
        rest.roll,
    )
    q[6:10] = flippers
    return q


# --------------------------------------------------------------------------------------------
# rest poses


@pytest.mark.parametrize(
    "flippers", [(0.0, 0.0, 0.0, 0.0), (0.6, 0.6, 0.9, 0.9), (0.3, 0.0, 0.5, 0.2)]
)
def test_flat_ground_rests_level_at_d(flippers: tuple[float, ...]) -> None:
    emap = flat(h=0.02)
    rest = rest_pose(emap, ROBOT, 0.0, 0.0, 0.4, flippers, 3 * DEG, -2 * DEG)
    assert rest.z == pytest.approx(0.02 + R, abs=1e-5)
    assert abs(rest.pitch) < 0.05 * DEG and abs(rest.roll) < 0.05 * DEG
    assert rest.clearance == 0.0
    assert dense_clearance(emap, config(0, 0, 0.4, flippers, rest)) >= -1e-9


def test_rear_flippers_down_lift_the_rear_nose_down() -> None:
    # both rear flippers 30 deg below the base: the robot rests on their tips and on the front
    # flipper tips (in line with the base); pitch > 0 is nose down
    beta = -30 * DEG
    fl = (0.0, 0.0, beta, beta)
    emap = flat(h=0.0)
    rest = rest_pose(emap, ROBOT, 0.0, 0.0, 0.0, fl)
    reach = G.base_length + G.front_flipper_length
    expected = math.atan2(
        -G.rear_flipper_length * math.sin(beta), G.rear_flipper_length * math.cos(beta) + reach
    )
    assert rest.pitch > 0.0
    assert rest.pitch == pytest.approx(expected, abs=0.01 * DEG)
    assert rest.z == pytest.approx(R - G.rear_flipper_length * math.sin(beta + expected), abs=1e-5)
    assert abs(rest.roll) < 0.01 * DEG


def test_front_flippers_down_lift_the_front_nose_up() -> None:
    alpha = -20 * DEG
    rest = rest_pose(flat(h=0.0), ROBOT, 0.0, 0.0, 0.0, (alpha, alpha, 0.0, 0.0))
    expected = -math.atan2(
        -G.front_flipper_length * math.sin(alpha),
        G.front_flipper_length * math.cos(alpha) + G.base_length + G.rear_flipper_length,
    )
    assert rest.pitch < 0.0
    assert rest.pitch == pytest.approx(expected, abs=0.01 * DEG)


def _bump_map(kind: str, rng: np.random.Generator) -> tuple[ElevationMap, float, float]:
    res = 0.005
    shape = (90, 130)
    origin = (-0.25, -0.22)
    ys, xs = np.mgrid[0 : shape[0], 0 : shape[1]]
    x = origin[0] + xs * res
    y = origin[1] + ys * res
    h = np.zeros(shape)
    if kind == "front_step":  # a step under the front flippers only
        h[(x > 0.2) & (x < 0.4)] = 0.03
    elif kind == "left_block":  # a block under the left track and flippers
        h[(y > 0.03) & (y < 0.15) & (x > -0.2) & (x < 0.45)] = 0.025
    elif kind == "skewed_block":  # a block under the front left corner: pitch and roll
        h[(y > 0.0) & (x > 0.12) & (x < 0.4) & (y < 0.2)] = 0.04
    else:  # smooth random bumps
        for _ in range(5):
            cx, cy = rng.uniform(-0.15, 0.35), rng.uniform(-0.12, 0.12)
            s = rng.uniform(0.04, 0.08)
            h += rng.uniform(0.005, 0.02) * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
    return inflated(h, res, origin), 0.0, 0.0


@pytest.mark.parametrize(
    ("kind", "seed", "yaw"),
    [
        ("front_step", 0, 0.0),
        ("left_block", 1, 0.0),
        ("skewed_block", 2, 0.1),
        ("bumps", 3, 0.3),
        ("bumps", 4, -0.2),
    ],
)
def test_rest_matches_brute_force(kind: str, seed: int, yaw: float) -> None:
    rng = np.random.default_rng(seed)
    emap, x, y = _bump_map(kind, rng)
    fl = tuple(float(a) for a in rng.uniform(-0.1, 0.3, 4))
    rest = rest_pose(emap, ROBOT, x, y, yaw, fl)
    # the solver's pose is at rest on the terrain, and does not penetrate it
    q = config(x, y, yaw, fl, rest)
    dc = dense_clearance(emap, q)
    assert -1e-9 <= dc < 2e-4
    ours = cog_of(emap, x, y, yaw, rest)
    assert ours == pytest.approx(rest.cog_height, abs=1e-12)
    brute, bp, br = brute_rest(
        emap,
        x,
        y,
        yaw,
        fl,
        (rest.pitch - 12 * DEG, rest.pitch + 12 * DEG),
        (rest.roll - 12 * DEG, rest.roll + 12 * DEG),
    )
    # no feasible pose near ours rests noticeably lower (within what the grid resolves)
    assert ours <= brute + 1e-4


def test_front_step_raises_the_nose() -> None:
    emap, x, y = _bump_map("front_step", np.random.default_rng(0))
    rest = rest_pose(emap, ROBOT, x, y, 0.0, (0.0, 0.0, 0.0, 0.0))
    assert rest.pitch < -3 * DEG
    assert abs(rest.roll) < 0.05 * DEG
    emap, x, y = _bump_map("left_block", np.random.default_rng(0))
    left = rest_pose(emap, ROBOT, x, y, 0.0, (0.0, 0.0, 0.0, 0.0))
    assert left.roll > 3 * DEG  # roll > 0 lifts the left side


def test_warm_start_keeps_the_local_rest() -> None:
    # on four flippers pointing straight down the robot stands level (a local rest: pitching
    # raises its CoG at first); warm-started tipped forward it falls on until the angle bound
    down = ROBOT.limits.flipper_min
    fl = (down, down, down, down)
    emap = flat(h=0.0)
    standing = rest_pose(emap, ROBOT, 0.0, 0.0, 0.0, fl)
    assert abs(standing.pitch) < 0.01 * DEG and abs(standing.roll) < 0.01 * DEG
    assert standing.z == pytest.approx(R + G.front_flipper_length, abs=1e-5)
    fallen = rest_pose(emap, ROBOT, 0.0, 0.0, 0.0, fl, 35 * DEG, 0.0)
    assert fallen.pitch == pytest.approx(SolverOptions().angle_bound)
    assert fallen.cog_height < standing.cog_height - 0.03


def test_unknown_cells_do_not_support() -> None:
    # a front flipper pointing down over unknown cells hangs into them: the robot stays level
    emap = flat(h=0.0)
    alpha = -20 * DEG
    known = rest_pose(emap, ROBOT, 0.0, 0.0, 0.0, (alpha, 0.0, 0.0, 0.0))
    d = emap.heights.copy()
    d[:, 80:] = np.nan  # x >= 0.1: under the front flippers
    holey = ElevationMap(d, emap.resolution, emap.origin)
    unknown = rest_pose(holey, ROBOT, 0.0, 0.0, 0.0, (alpha, 0.0, 0.0, 0.0))
    assert known.pitch < -2 * DEG
    assert abs(unknown.pitch) < 0.05 * DEG and abs(unknown.roll) < 0.05 * DEG
    assert unknown.z == pytest.approx(R, abs=1e-5)


def test_no_ground_at_all_is_an_error() -> None:
    d = np.full((100, 140), np.nan)
    d[0, 0] = 0.0
    emap = ElevationMap(d, 0.005, (-0.3, -0.25))
    with pytest.raises(WorldError, match="no known ground"):
        rest_pose(emap, ROBOT, 0.0, 0.0, 0.0, (0.0,) * 4)


def test_leaving_the_map_raises() -> None:
    emap = flat()
    grid = WorldGrid.from_map(emap)
    with pytest.raises(WorldError, match="left the world"):
        rest_pose(grid, ROBOT, 0.35, 0.0, 0.0, (0.0,) * 4)  # the front flippers are beyond x
    with pytest.raises(WorldError, match="left the world"):
        rest_pose(grid, ROBOT, 5.0, 0.0, 0.0, (0.0,) * 4)
    world = QuasiStaticWorld(emap, ROBOT, Params(track_time_constant=0.0), x=0.0, y=0.0)
    with pytest.raises(WorldError, match="left the world"):
        for _ in range(200):
            world.step(0.02, 0.2, 0.2, (0.0,) * 4)
    assert world.q[OX] < 0.3


@pytest.mark.parametrize("seed", [5, 6, 7])
def test_exact_clearance_bounds_dense_sampling(seed: int) -> None:
    # the world's exact clearance is never above what any sampling finds, and dense sampling
    # comes close to it
    rng = np.random.default_rng(seed)
    emap, _, _ = _bump_map("bumps", rng)
    for _ in range(20):
        q = np.zeros(NQ)
        q[OX], q[OY] = rng.uniform(-0.03, 0.03, 2)
        q[OZ] = rng.uniform(0.02, 0.08)
        q[YAW], q[PITCH], q[ROLL] = (
            rng.uniform(-0.3, 0.3),
            rng.uniform(-0.4, 0.4),
            rng.uniform(-0.3, 0.3),
        )
        q[6:10] = rng.uniform(-1.0, 0.9, 4)
        exact = exact_clearance(emap, ROBOT, q)
        dense = dense_clearance(emap, q, emap.resolution / 8)
        assert exact <= dense + 1e-12
        assert dense - exact < 0.004


@pytest.mark.parametrize("seed", [8, 9])
def test_exact_clearance_agrees_with_shared_segment_gaps(seed: int) -> None:
    # along the skeleton's segments the world's exact clearance is shared.contact's exact
    # segment minimum; only the belly's interior (sampled densely here) can be lower
    rng = np.random.default_rng(seed)
    emap, _, _ = _bump_map("skewed_block", rng)
    grid = Grid(emap.heights, emap.resolution, emap.origin)
    for _ in range(30):
        q = np.zeros(NQ)
        q[OX], q[OY] = rng.uniform(-0.03, 0.03, 2)
        q[OZ] = rng.uniform(0.03, 0.09)
        q[YAW], q[PITCH], q[ROLL] = rng.uniform(-0.3, 0.3, 3)
        q[6:10] = rng.uniform(-1.0, 0.9, 4)
        sk = skeleton(q, ROBOT)
        a = np.stack([sk.l2, sk.r2, sk.l1, sk.r1, sk.l2, sk.r2, sk.l2, sk.l1])
        b = np.stack([sk.l1, sk.r1, sk.l0, sk.r0, sk.l3, sk.r3, sk.r2, sk.r1])
        gaps = segment_gaps(grid, a, b, 0.005)
        assert not gaps.outside.any()
        seg_min = float(gaps.min_gap.min())
        exact = exact_clearance(emap, ROBOT, q)
        p = body_points(q[None, :], ROBOT, emap.resolution / 8)[0]
        dense = float(np.min(p[:, 2] - lookup(emap, p[:, 0], p[:, 1])))
        assert exact <= seg_min + 1e-12
        assert exact <= dense + 1e-12
        if exact < seg_min - 1e-12:  # the belly binds: dense sampling finds nearly as low
            assert dense - exact < 0.002


# --------------------------------------------------------------------------------------------
# the world


def test_world_params_from_sim_config() -> None:
    cfg = SimConfig(track_slip=0.1, flipper_speed_max=3.0, track_time_constant=0.05)
    world = QuasiStaticWorld(flat(), ROBOT, cfg, x=0.0, y=0.0, yaw=0.2)
    assert (world.slip, world.flipper_speed_max, world.track_time_constant) == (0.1, 3.0, 0.05)
    assert world.q[OZ] == pytest.approx(0.02 + R, abs=1e-5)
    assert world.q[YAW] == pytest.approx(0.2)


def test_yaw_rate_from_differential_speeds() -> None:
    world = QuasiStaticWorld(flat(), ROBOT, Params(track_time_constant=0.0), x=0.0, y=0.0)
    for _ in range(50):
        world.step(0.01, -0.03, 0.03)
    # (v_r - v_l) / w for 0.5 s, turning on the spot
    assert world.q[YAW] == pytest.approx(0.06 / G.track_separation * 0.5, abs=1e-9)
    assert np.hypot(world.q[OX], world.q[OY]) < 1e-9
    world = QuasiStaticWorld(flat(), ROBOT, Params(track_time_constant=0.0), x=0.0, y=0.0)
    for _ in range(100):
        world.step(0.01, 0.04, 0.06)
    # an arc of radius v / omega = 0.05 / (0.02 / w)
    omega = 0.02 / G.track_separation
    radius = 0.05 / omega
    assert world.q[YAW] == pytest.approx(omega * 1.0, abs=1e-9)
    assert world.q[OX] == pytest.approx(radius * math.sin(omega), abs=1e-6)
    assert world.q[OY] == pytest.approx(radius * (1 - math.cos(omega)), abs=1e-6)


def test_slip_scales_the_motion_not_the_measured_speed() -> None:
    world = QuasiStaticWorld(
        flat(), ROBOT, Params(track_slip=0.25, track_time_constant=0.0), x=-0.1, y=0.0
    )
    for _ in range(100):
        world.step(0.01, 0.05, 0.05)
    assert world.q[OX] == pytest.approx(-0.1 + 0.75 * 0.05 * 1.0, abs=1e-9)
    assert np.allclose(world.joint_state().track_speeds, [0.05, 0.05])


def test_track_lag_is_first_order() -> None:
    tau = 0.1
    world = QuasiStaticWorld(flat(), ROBOT, Params(track_time_constant=tau), x=-0.1, y=0.0)
    for _ in range(20):
        world.step(0.01, 0.1, -0.05)
    lag = 1 - math.exp(-0.2 / tau)
    assert np.allclose(world.track_speeds, [0.1 * lag, -0.05 * lag], atol=1e-12)
    # commands beyond the robot's track speed limit are clamped
    world = QuasiStaticWorld(flat(), ROBOT, Params(track_time_constant=0.0), x=-0.1, y=0.0)
    world.step(0.01, 5.0, -5.0)
    vmax = ROBOT.limits.track_speed_max
    assert np.allclose(world.track_speeds, [vmax, -vmax])


def test_flippers_rate_limited_and_clamped() -> None:
    world = QuasiStaticWorld(flat(h=0.0), ROBOT, Params(flipper_speed_max=2.0), x=0.0, y=0.0)
    for _ in range(10):
        world.step(0.01, 0.0, 0.0, (1.0, -0.5, 0.05, 0.9))
    assert np.allclose(world.flippers, [0.2, -0.2, 0.05, 0.2])
    for _ in range(100):
        world.step(0.01, 0.0, 0.0, (3.0, -3.0, 0.9, 0.9))
    lim = ROBOT.limits
    assert np.allclose(world.flippers, [lim.flipper_max, lim.flipper_min, 0.9, 0.9])
    assert np.allclose(world.q[6:10], world.flippers)
    assert np.allclose(world.joint_state().flippers, world.flippers)
    # the right front flipper pointing straight down stands the robot on it, nose up
    assert world.q[PITCH] < -20 * DEG
    assert dense_clearance(flat(h=0.0), world.q) >= -1e-9


def test_rolling_moves_o_with_the_pitch() -> None:
    beta = -30 * DEG
    rolled, still = (
        QuasiStaticWorld(
            flat(h=0.0), ROBOT, Params(flipper_speed_max=2.0), x=0.0, y=0.0, yaw=0.5, rolling=on
        )
        for on in (True, False)
    )
    for w in (rolled, still):
        for _ in range(40):
            w.step(0.01, 0.0, 0.0, (0.0, 0.0, beta, beta))
    pitch = rolled.q[PITCH]
    assert pitch > 9 * DEG
    assert still.q[PITCH] == pytest.approx(pitch, abs=0.05 * DEG)
    # nose down (pitch > 0) rolls O forward by r * pitch along the heading
    assert rolled.q[OX] == pytest.approx(R * pitch * math.cos(0.5), abs=2e-6)
    assert rolled.q[OY] == pytest.approx(R * pitch * math.sin(0.5), abs=2e-6)
    assert still.q[OX] == 0.0 and still.q[OY] == 0.0
    for w in (rolled, still):
        assert dense_clearance(flat(h=0.0), w.q) >= -1e-9


def test_mocap_is_the_rigid_body() -> None:
    world = QuasiStaticWorld(
        flat(h=0.0), ROBOT, Params(), x=0.01, y=-0.02, yaw=0.7, flippers=(0, 0, -0.5, -0.5)
    )
    pos, quat = world.mocap()
    q = world.q
    assert quat == pytest.approx(quaternion_from_euler(q[YAW], q[PITCH], q[ROLL]))
    origin, yaw, pitch, roll = base_from_rigid_body(pos, quat, ROBOT)
    assert origin == pytest.approx(q[OX : OZ + 1], abs=1e-12)
    assert (float(wrap_angle(yaw - q[YAW])), pitch, roll) == pytest.approx(
        (0.0, q[PITCH], q[ROLL]), abs=1e-12
    )


def test_bad_inputs_are_rejected() -> None:
    world = QuasiStaticWorld(flat(), ROBOT, Params(), x=0.0, y=0.0)
    with pytest.raises(ValueError, match="dt"):
        world.step(0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="flipper_cmd"):
        world.step(0.01, 0.0, 0.0, (0.0, math.nan, 0.0, 0.0))
    with pytest.raises(ValueError, match="track"):
        world.step(0.01, math.inf, 0.0)
    with pytest.raises(ValueError, match="track_slip"):
        QuasiStaticWorld(flat(), ROBOT, Params(track_slip=1.0))


@pytest.fixture(scope="module")
def step_map() -> ElevationMap:
    return inflate_map(load_map("step:angle=0,resolution=0.005"), R)


def test_driving_with_raised_flippers_climbs_the_step(step_map: ElevationMap) -> None:
    up = 40 * DEG
    fl = (up, up, 0.0, 0.0)
    world = QuasiStaticWorld(step_map, ROBOT, Params(), x=0.2, y=0.0, yaw=0.0, flippers=fl)
    z0 = world.q[OZ]
    pitches, heights = [], []
    for _ in range(500):
        world.step(0.02, 0.05, 0.05, fl)
        q = world.q
        assert not world.blocked
        assert dense_clearance(step_map, q) >= -1e-9
        pitches.append(q[PITCH])
        heights.append(q[OZ])
    assert min(pitches) < -15 * DEG  # nose up on the face
    assert abs(world.q[PITCH]) < 0.1 * DEG  # level again on top
    assert heights[-1] == pytest.approx(0.095 + R, abs=1e-5)
    assert heights[-1] > z0 + 0.09
    assert world.q[OX] > 0.6


def test_a_wall_blocks_a_robot_that_cannot_climb_it(step_map: ElevationMap) -> None:
    fl = (0.0, 0.0, 0.0, 0.0)  # in line: the front wheels meet the face
    world = QuasiStaticWorld(step_map, ROBOT, Params(), x=0.2, y=0.0, yaw=0.0, flippers=fl)
    for _ in range(150):
        world.step(0.02, 0.05, 0.05, fl)
    assert world.blocked
    assert world.q[OZ] < R + 0.01
    assert world.q[OX] + G.base_length + G.front_flipper_length < 0.54 - R + 0.005
    # without walls the same robot is lifted over the face (kinematically)
    free = QuasiStaticWorld(
        step_map, ROBOT, Params(), x=0.2, y=0.0, yaw=0.0, flippers=fl, wall_height=None
    )
    for _ in range(150):
        free.step(0.02, 0.05, 0.05, fl)
    assert not free.blocked
    assert free.q[PITCH] < -10 * DEG


def test_solver_options_are_honoured() -> None:
    opts = SolverOptions(angle_bound=5 * DEG)
    beta = -60 * DEG
    rest = rest_pose(flat(h=0.0), ROBOT, 0.0, 0.0, 0.0, (0.0, 0.0, beta, beta), options=opts)
    assert rest.pitch == pytest.approx(5 * DEG)
    assert dense_clearance(flat(h=0.0), config(0, 0, 0, (0.0, 0.0, beta, beta), rest)) >= -1e-9
