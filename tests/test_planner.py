"""The path search end to end: every plan it returns also passes the independent validator
(tests/independent_check.py, written separately from the planner's own checks)."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from shared.checks import CHECKS, Checker, PartEval
from shared.contact import Grid, segment_gaps
from shared.elevation import ElevationMap
from shared.inflation import inflate_map
from shared.kinematics import ALPHA_L, ALPHA_R, BETA_L, BETA_R, OY, PITCH, ROLL
from shared.maps import authors_run_end, load_authors_png, load_map, shared_data_dir
from shared.plan_io import plan_to_dict
from shared.planner import Planner, PlanResult
from shared.planner_config import PlannerConfig
from shared.robot import RobotModel, load_robot
from tests.independent_check import validate_plan


@cache
def _robot() -> RobotModel:
    return load_robot()


def _plan(
    emap: ElevationMap, start: tuple[float, float], goal: tuple[float, float], **cfg: float
) -> PlanResult:
    robot = _robot()
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    config = PlannerConfig(**cfg)
    result = Planner(inflated, robot, config).plan(start, goal)
    if result.ok:
        doc = plan_to_dict(
            result,
            emap=emap,
            inflated=inflated,
            robot=robot,
            start=start,
            goal=goal,
            step=config.step,
            cfg=config,
        )
        problems = validate_plan(doc, emap, robot, check_sweep=False)
        assert problems == [], problems[:5]
    return result


def test_flat_ground_gives_a_flat_plan() -> None:
    emap = load_map("flat", (0.0, 0.0), (0.4, 0.0))
    r = _plan(emap, (0.0, 0.0), (0.4, 0.0))
    assert r.ok, r.refusal
    q = r.configurations
    assert np.allclose(q[:, PITCH], 0.0, atol=1e-9)
    assert np.allclose(q[:, ROLL], 0.0, atol=1e-9)
    assert np.allclose(q[:, [ALPHA_L, ALPHA_R, BETA_L, BETA_R]], 0.0, atol=1e-9)
    assert np.allclose(q[:, 2], 0.035, atol=1e-9)
    assert r.s[-1] == pytest.approx(0.4)


def test_any_heading() -> None:
    emap = load_map("flat", (0.0, 0.0), (0.3, 0.3))
    r = _plan(emap, (0.0, 0.0), (0.2, 0.2))
    assert r.ok, r.refusal
    assert r.heading == pytest.approx(math.pi / 4)
    end = r.configurations[-1, :2]
    assert np.linalg.norm(end - np.array([0.2, 0.2])) < 1e-6


def _low_side_block(mirror: bool) -> ElevationMap:
    """A 4 cm block under the left track only, 1 cm cells on rows symmetric about y = 0;
    ``mirror``: the same heights with the rows reversed (the block under the right track)."""
    res = 0.01
    xs = np.arange(-50, 131) * res
    ys = np.arange(-60, 61) * res  # row i and row -i are exact mirror images
    x, y = np.meshgrid(xs, ys)
    h = np.where((x >= 0.35) & (x < 0.75) & (y > 0.025) & (y < 0.3), 0.04, 0.0)
    return ElevationMap(h[::-1] if mirror else h, res, (float(xs[0]), float(ys[0])))


def test_mirrored_terrain_gives_a_mirrored_plan() -> None:
    a = _plan(_low_side_block(False), (0.0, 0.0), (1.0, 0.0))
    b = _plan(_low_side_block(True), (0.0, 0.0), (1.0, 0.0))
    assert a.ok and b.ok, (a.refusal, b.refusal)
    qa, qb = a.configurations, b.configurations
    assert qa.shape == qb.shape
    assert np.abs(qa[:, ROLL]).max() > math.radians(2)  # the block does roll the robot
    np.testing.assert_allclose(qb[:, PITCH], qa[:, PITCH], atol=1e-6)
    np.testing.assert_allclose(qb[:, ROLL], -qa[:, ROLL], atol=1e-6)
    np.testing.assert_allclose(qb[:, OY], -qa[:, OY], atol=1e-6)
    np.testing.assert_allclose(qb[:, [ALPHA_L, BETA_L]], qa[:, [ALPHA_R, BETA_R]], atol=1e-6)
    np.testing.assert_allclose(qb[:, [ALPHA_R, BETA_R]], qa[:, [ALPHA_L, BETA_L]], atol=1e-6)


@pytest.mark.slow
def test_default_scenario_goes_up_across_and_down() -> None:
    emap = load_map("step:angle=20", (0.0, 0.0), (1.5, 0.0))
    r = _plan(emap, (0.0, 0.0), (1.5, 0.0))
    assert r.ok, r.refusal
    z = r.configurations[:, 2]
    s = r.s
    assert s[-1] == pytest.approx(1.5)
    on_top = (s > 0.75) & (s < 0.95)  # the middle of the block, whatever its rotation
    assert np.all(z[on_top] > 0.095 + 0.035 - 0.01)
    assert z[0] == pytest.approx(0.035, abs=1e-6) and z[-1] == pytest.approx(0.035, abs=1e-3)


# Every one of the authors' 31 maps, start at the origin, goal at the run's end: each gets a
# valid plan that also passes the independent validator (``_plan``). None is refused: with
# the lift-early flipper variants and the 20-wide retry, each of the paper's obstacles is
# crossable within the robot's limits.
AUTHORS_MAPS = sorted(
    [f"{kind}_{angle}" for kind in ("step", "ramp", "iramp") for angle in range(0, 50, 5)]
    + ["con_ramp"]
)


@pytest.mark.slow
@pytest.mark.parametrize("name", AUTHORS_MAPS)
def test_authors_maps(name: str) -> None:
    folder = shared_data_dir() / "star-center-maps"
    if not folder.is_dir():
        pytest.skip(f"the authors' maps are not at {folder}")
    emap = load_authors_png(folder / f"{name}.png")
    r = _plan(emap, (0.0, 0.0), (authors_run_end(name), 0.0))
    assert r.ok, r.refusal
    # the reference side's S2 ends on its track line at the goal; S_middle,2 sits beside it,
    # moved along the heading by (w / 2) sin(pitch) sin(roll): at most a few millimetres
    assert r.s[-1] == pytest.approx(authors_run_end(name), abs=0.005)


def _flat_with(res: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xs = np.arange(-50, 151) * res
    ys = np.arange(-50, 51) * res
    x, y = np.meshgrid(xs, ys)
    return np.zeros_like(x), x, y


@pytest.mark.parametrize("what", ["wall", "unknown"])
def test_refusal_says_where_and_why(what: str) -> None:
    """A 30 cm wall, or a strip of unknown cells, across the path at x = 0.6 m: no valid
    path; the refusal names a check, happens before the obstacle, and the partial path that
    comes with it is valid up to there."""
    h, x, _ = _flat_with()
    band = (x >= 0.6) & (x < 0.7)
    h = np.where(band, 0.3 if what == "wall" else np.nan, h)
    emap = ElevationMap(h, 0.01, (-0.5, -0.5))
    r = _plan(emap, (0.0, 0.0), (1.2, 0.0))
    assert not r.ok and r.refusal is not None
    assert r.refusal.check in CHECKS
    front_reach = 0.145 + 0.135 + 0.035  # base + front flipper + radius ahead of S_middle,2
    assert 0.6 - front_reach - 0.05 < r.refusal.s < 0.6
    assert r.refusal.position == pytest.approx((r.refusal.s, 0.0))
    assert r.configurations.shape[0] >= 2
    assert (r.assessment.fail == 0).all()
    if what == "unknown":
        assert np.isfinite(r.assessment.clearance).all()
    assert "leaves the map" not in r.refusal.message  # the map is large enough here


def test_refusal_at_the_map_edge_says_the_map_may_be_too_small() -> None:
    """A flat 1 m map with the goal 0.2 m from its edge: the stretched-out front flipper would
    reach past the edge, where cells block; the refusal says so besides its check."""
    emap = ElevationMap(np.zeros((101, 101)), 0.01, (0.0, 0.0))
    r = _plan(emap, (0.2, 0.5), (0.8, 0.5))
    assert not r.ok and r.refusal is not None
    assert "leaves the map" in r.refusal.message, r.refusal.message
    assert r.refusal.s + 0.2 + 0.145 + 0.135 > 0.95  # near the edge, not anywhere


@pytest.mark.parametrize("seed", range(4))
def test_unique_rows_equals_numpy_unique(seed: int) -> None:
    """The row dedup of the planner and the sweeps gives np.unique(axis=0)'s first indices
    and inverse: keys with many duplicates, -0.0 beside 0.0, one column and several, and NaN
    (numpy's own path)."""
    from shared.checks import unique_rows

    rng = np.random.default_rng(500 + seed)
    for cols in (1, 2, 6):
        key = rng.integers(-3, 4, (400, cols)).astype(np.float64) * 0.5
        key[rng.random(key.shape) < 0.1] = -0.0
        if seed == 3:
            key[::37, 0] = np.nan
        _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
        got_first, got_inv = unique_rows(key)
        assert np.array_equal(got_first, first)
        assert np.array_equal(got_inv, inv.reshape(-1))


@pytest.mark.parametrize("seed", range(4))
def test_dedup_groups_equals_dedup_per_group(seed: int) -> None:
    """The pitch candidates' dedup of all heights at once is ``_dedup`` of each height's:
    values with repeats, values in one bin, -0.0 beside 0.0, inf and NaN, empty groups."""
    from shared.planner import _dedup, _dedup_groups

    rng = np.random.default_rng(70 + seed)
    q = math.radians(0.5)
    groups = []
    for k in range(30):
        v = np.round(rng.uniform(-1.0, 1.0, rng.integers(0, 12)), 2)
        if k % 3 == 0:
            v = np.concatenate([v, v[:3] + 0.1 * q, [0.0, -0.0]])  # same bins
        if k % 5 == 0:
            v = np.concatenate([v, [np.inf, np.nan, -np.inf]])
        groups.append(v)
    values = np.concatenate(groups)
    group = np.repeat(np.arange(len(groups)), [g.size for g in groups])
    got_v, got_g = _dedup_groups(values, group, q)
    want = [_dedup(g, q) for g in groups]
    assert np.array_equal(got_v, np.concatenate(want))
    assert np.array_equal(got_g, np.repeat(np.arange(len(groups)), [w.size for w in want]))
    assert sum(w.size for w in want) < np.isfinite(values).sum()  # some were dropped


@pytest.mark.parametrize("seed", range(3))
def test_flipper_keys_equal_each_flipper_apart(seed: int) -> None:
    """The children's distinct (pose, flipper angle) rows, found for all four flippers in
    one dedup, are each flipper's own dedup's rows and inverse: many repeated angles, angles
    equal up to the rounding, one pose and many."""
    from shared.planner import _flipper_keys, _flipper_keys_apart

    rng = np.random.default_rng(90 + seed)
    for c, m in ((1, 1), (40, 1), (300, 17)):
        children = np.zeros((c, 10))
        children[:, 6:] = rng.integers(-3, 4, (c, 4)) * 0.1
        children[::3, 6:] += 1e-12  # the same angle after rounding
        pose_of = rng.integers(0, m, c)
        rows, invs = _flipper_keys(children, pose_of)
        ref_rows, ref_invs = _flipper_keys_apart(children, pose_of)
        for j in range(4):
            assert np.array_equal(rows[j], ref_rows[j])
            assert np.array_equal(invs[j], ref_invs[j])
            assert np.array_equal(rows[j][invs[j], 0], pose_of)
        if c > 1:
            assert min(r.shape[0] for r in rows) < c  # repeats were found


@pytest.mark.parametrize("n", [1, 7, 50])
def test_flipper_variants_equal_the_loop(n: int) -> None:
    """The children's flipper variants, built at once, are the per-variant loop's, in its
    order: random options with repeated values and a random allowed mask."""
    from shared.planner import _flipper_variants, _flipper_variants_loop

    rng = np.random.default_rng(40 + n)
    for nv in (1, 2, 6):
        opt = np.round(rng.normal(0.0, 0.5, (n, 4, nv)), 1)
        ok = rng.random((n, 4, nv)) < 0.8
        ok[0] = True
        if n > 1:
            ok[-1, 3, -1] = False
        ang, good = _flipper_variants(opt, ok)
        ref_ang, ref_good = _flipper_variants_loop(opt, ok)
        assert ang.shape == (nv * nv * n, 4)
        assert np.array_equal(ang, ref_ang)
        assert np.array_equal(good, ref_good)
        assert good.any() and (n == 1 or not good.all())


def _part_reference(ck: Checker, a: np.ndarray, b: np.ndarray, group: int) -> PartEval:
    """A part evaluated the general way (every reduction over the part's group of segments,
    numpy's support function): what ``Checker.part`` must give."""
    sg = segment_gaps(ck.grid, a, b, ck.cfg.eps)
    u = a.shape[0] // group
    clear = sg.min_gap.reshape(u, group).min(axis=1)
    fail = np.zeros(u, np.int16)
    fail = np.where(clear < -ck.cfg.tol, CHECKS.index("clearance") + 1, fail)
    fail = np.where(
        sg.unknown.reshape(u, group).any(axis=1), CHECKS.index("unknown_cell") + 1, fail
    )
    fail = np.where(sg.outside.reshape(u, group).any(axis=1), CHECKS.index("outside_map") + 1, fail)
    xy = sg.touch_xy.reshape(u, -1, 2)
    mask = sg.touch.reshape(u, -1)
    return PartEval(
        clear, fail.astype(np.int16), mask.any(axis=1), ck._support_numpy(xy, mask), xy, mask
    )


def test_parts_in_one_call_equal_parts_apart() -> None:
    """The checker's parts of configurations, all segments in one ``segment_gaps`` call, are
    each part evaluated on its own, bit for bit (over a step, some configurations in it, some
    off the map); and the skeletons and costs of a subset, taken, are the subset's."""
    from shared.kinematics import FLIPPERS, skeleton

    robot = _robot()
    emap = load_map("step:angle=20", (0.0, 0.0), (1.5, 0.0))
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    grid = Grid(np.asarray(inflated.heights), inflated.resolution, inflated.origin)
    ck = Checker(grid, robot, PlannerConfig())
    rng = np.random.default_rng(12)
    n = 200
    q = np.zeros((n, 10))
    q[:, 0] = rng.uniform(-0.1, 1.6, n)
    q[:, 1] = rng.uniform(-0.1, 0.1, n)
    q[:, 2] = rng.uniform(0.0, 0.25, n)
    q[:, 3] = rng.uniform(-0.3, 0.3, n)
    q[:, 4] = rng.uniform(-0.5, 0.5, n)
    q[:, 5] = rng.uniform(-0.2, 0.2, n)
    q[:, 6:] = rng.uniform(-1.5, 1.0, (n, 4))
    sk = skeleton(q, robot)
    bb = ck.belly_b[None, :, None]
    belly_a = (sk.l2[:, None, :] + bb * (sk.r2 - sk.l2)[:, None, :]).reshape(-1, 3)
    belly_b = (sk.l1[:, None, :] + bb * (sk.r1 - sk.l1)[:, None, :]).reshape(-1, 3)
    segs = [(sk.l2, sk.l1, 1), (sk.r2, sk.r1, 1), (belly_a, belly_b, ck.belly_b.size)]
    segs += [(*ck.flipper_segment(sk, j, q[:, col]), 1) for j, col in enumerate(FLIPPERS)]
    ref = [_part_reference(ck, a, b, group) for a, b, group in segs]
    got = ck.parts(q)
    assert len(got) == 7
    apart = [ck.part(a, b, group) for a, b, group in segs]
    for r, g, one in zip(ref, got, apart, strict=True):
        for name in ("clearance", "fail", "touch", "support", "touch_xy", "touch_mask"):
            assert np.array_equal(getattr(r, name), getattr(g, name)), name
            assert np.array_equal(getattr(r, name), getattr(one, name)), name
    for r, g in zip(ref, ck.parts(q, support=False), strict=True):
        for name in ("clearance", "fail", "touch", "touch_xy", "touch_mask"):
            assert np.array_equal(getattr(r, name), getattr(g, name)), name
        assert g.support.shape == (n, 0)
    fails = np.concatenate([p.fail for p in got])
    touch = np.concatenate([p.touch for p in got])
    assert (fails == 0).any() and (fails != 0).any() and touch.any() and not touch.all()
    idx = rng.integers(0, n, 57)
    cost = ck.cost(q)
    assert np.array_equal(ck.cost(q[idx]), cost[idx])  # a subset's cost: the costs' subset
    assert np.unique(cost).size > n // 2
    taken, direct = sk.take(idx), skeleton(q[idx], robot)
    for name in ("l2", "r2", "l1", "r1", "l0", "r0", "l3", "r3", "x_b", "y_b", "z_b"):
        assert np.array_equal(getattr(taken, name), getattr(direct, name)), name


def test_flipper_contacts_equal_each_flipper_apart() -> None:
    """The planner's first-contact flipper angles, both sides of an end in one call, equal
    each flipper's own call (vertical plane when level, tilted otherwise), bit for bit."""
    from shared.contact import tilted_first_contact, vertical_first_contact
    from shared.kinematics import skeleton

    robot = _robot()
    g, lim = robot.geometry, robot.limits
    emap = load_map("step:angle=20", (0.0, 0.0), (1.5, 0.0))
    planner = Planner(inflate_map(emap, g.wheel_radius), robot, PlannerConfig())
    rng = np.random.default_rng(13)
    n = 120
    q = np.full((n, 10), np.nan)
    q[:, 0] = rng.uniform(0.0, 1.3, n)
    q[:, 1] = rng.uniform(-0.05, 0.05, n)
    q[:, 2] = rng.uniform(0.0, 0.2, n)
    q[:, 3] = rng.uniform(-0.2, 0.2, n)
    q[:, 4] = rng.uniform(-0.5, 0.5, n)
    q[:, 5] = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(-0.3, 0.3, n))
    sk = skeleton(q, robot)
    got, blocked = planner._flipper_contacts(q, sk)
    flat = q[:, ROLL] == 0.0
    heading = np.column_stack([np.cos(q[:, 3]), np.sin(q[:, 3])])
    want = np.empty((n, 4))
    for j, (piv, e1, length, sgn) in enumerate(
        (
            (sk.l1, sk.x_b, g.front_flipper_length, 1.0),
            (sk.r1, sk.x_b, g.front_flipper_length, 1.0),
            (sk.l2, -sk.x_b, g.rear_flipper_length, -1.0),
            (sk.r2, -sk.x_b, g.rear_flipper_length, -1.0),
        )
    ):
        gam = vertical_first_contact(
            planner.grid, piv[flat], sgn * heading[flat], length, planner.eps_u
        )
        theta = q[flat, PITCH]
        want[flat, j] = np.where(gam >= lim.flipper_max - sgn * theta, np.inf, gam + sgn * theta)
        k = int((~flat).sum())
        want[~flat, j] = tilted_first_contact(
            planner.grid,
            piv[~flat],
            e1[~flat],
            sk.z_b[~flat],
            length,
            np.full(k, lim.flipper_min),
            np.full(k, lim.flipper_max),
        )
    assert np.array_equal(blocked, want == np.inf)
    want = np.where(want == np.inf, lim.flipper_max, want)
    assert np.array_equal(got, np.where(want < lim.flipper_min, lim.flipper_min, want))
    assert blocked.any() and not blocked.all() and flat.any() and not flat.all()


def test_sweep_ok_equals_sweep() -> None:
    """The planner's pruned sweep check gives the exact sweep's verdict: random transitions
    between configurations over a step (some sink into it, some leave the map), and
    transitions from one parent to one pose with other flippers."""
    robot = _robot()
    emap = load_map("step:angle=20", (0.0, 0.0), (1.5, 0.0))
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    planner = Planner(inflated, robot, PlannerConfig())
    rng = np.random.default_rng(11)
    n = 300
    qa = np.zeros((n, 10))
    qa[:, 0] = rng.uniform(-0.1, 1.6, n)
    qa[:, 1] = rng.uniform(-0.1, 0.1, n)
    qa[:, 2] = rng.uniform(0.03, 0.25, n)
    qa[:, 4] = rng.uniform(-0.5, 0.5, n)
    qa[:, 5] = rng.uniform(-0.2, 0.2, n)
    qa[:, 6:] = rng.uniform(-1.0, 0.9, (n, 4))
    qb = qa + rng.normal(0.0, 0.02, (n, 10))
    qb[::3, 2] = qa[::3, 2] - 0.05
    # as the planner sweeps them: one parent to one pose with other flippers, so that many
    # samples share their base pose (checked once by sweep_ok) and differ in their flippers
    rest = np.zeros(10)  # resting on the floor before the step, flippers raised
    rest[0], rest[2], rest[6:] = 0.2, float(planner.grid.at(np.array(0.2), np.array(0.0))), 0.3
    qa[200:] = rest
    qb[200:] = rest
    qb[200:, 0] += 0.015
    qb[200:, 6:] = rest[6:] + rng.uniform(-0.6, 0.3, (n - 200, 4))  # some into the floor
    ok, _ = planner.checker.sweep(qa, qb)
    assert np.array_equal(planner.checker.sweep_ok(qa, qb), ok)
    assert np.array_equal(planner.checker.sweep_ok_segments(qa, qb), ok)
    order = rng.permutation(n)  # bad transitions' samples before and after the others'
    assert np.array_equal(planner.checker.sweep_ok(qa[order], qb[order]), ok[order])
    assert ok.any() and not ok.all()
    assert ok[200:].any() and not ok[200:].all()  # the shared base passes, some flippers not


def test_sweep_ok_checks_each_base_pose_once_and_every_flipper() -> None:
    """Transitions from one parent to one pose with other flippers share their samples'
    base poses, which ``sweep_ok`` checks once: the base lowered onto a one-cell ridge
    under its middle (which only the tracks and the belly of the interior samples meet, the
    flippers raised) or short of it, and flippers lowered into the floor: its verdicts are
    the exact sweep's, transition by transition."""
    robot = _robot()
    d = np.zeros((80, 200))
    d[:, 80] = 0.01  # a ridge across the map at x = 0.24, between S2 (0.15) and S1 (0.295)
    checker = Checker(Grid(d, 0.003, (0.0, 0.0)), robot, PlannerConfig())
    rng = np.random.default_rng(3)
    n = 60
    qa = np.zeros((n, 10))
    qa[:, 0], qa[:, 1], qa[:, 2], qa[:, 6:] = 0.15, 0.12, 0.015, 0.9  # above it, flippers up
    qb = qa.copy()
    qb[: n // 2, 2] = 0.0  # lowered onto the floor: the interior samples meet the ridge
    qb[n // 2 :, 2] = 0.0125  # lowered, but kept above it
    qb[:, 6:] = 0.9 + rng.uniform(-0.1, 0.05, (n, 4))
    qb[n - 5 :, 6:] = -0.5  # flippers lowered into the floor
    ok, _ = checker.sweep(qa, qb)
    assert np.array_equal(checker.sweep_ok(qa, qb), ok)
    assert np.array_equal(checker.sweep_ok_segments(qa, qb), ok)
    assert not ok[: n // 2].any() and ok[n // 2 : n - 5].all() and not ok[n - 5 :].any()


def test_exact_margins_from_pose_parts_equal_exact_margins() -> None:
    """The children's exact stability margins from their poses' base parts (evaluated once
    per pose) and the flipper parts their assessment evaluated (once per pose and angle
    rounded to 1e-9 rad) equal ``exact_margins`` of the children bit for bit where their
    angles are so rounded, and within 1e-9 m where they are not: random poses over a step,
    several children per pose with random flipper angles."""
    from shared.checks import exact_margins
    from shared.kinematics import FLIPPERS, skeleton
    from shared.planner import _flipper_keys, _PoseParts

    robot = _robot()
    emap = load_map("step:angle=20", (0.0, 0.0), (1.5, 0.0))
    planner = Planner(inflate_map(emap, robot.geometry.wheel_radius), robot, PlannerConfig())
    rng = np.random.default_rng(14)
    m, c = 40, 300
    poses = np.full((m, 10), np.nan)
    poses[:, 0] = rng.uniform(0.0, 1.3, m)
    poses[:, 1] = rng.uniform(-0.05, 0.05, m)
    poses[:, 2] = rng.uniform(0.0, 0.15, m)
    poses[:, 3] = rng.uniform(-0.2, 0.2, m)
    poses[:, 4] = rng.uniform(-0.5, 0.5, m)
    poses[:, 5] = np.where(rng.random(m) < 0.5, 0.0, rng.uniform(-0.3, 0.3, m))
    sk = skeleton(poses, robot)
    base = planner.checker.base_parts(sk)
    pose_of = rng.integers(0, m, c)
    children = poses[pose_of]
    children[:, list(FLIPPERS)] = rng.uniform(-1.5, 1.0, (c, 4))
    children[::7, list(FLIPPERS)] = children[1::7, list(FLIPPERS)][: children[::7].shape[0]]
    idx = rng.permutation(c)[: c // 2]
    for rounded in (True, False):
        kids = children.copy()
        if rounded:
            kids[:, list(FLIPPERS)] = np.round(kids[:, list(FLIPPERS)], 9)
        keys = _flipper_keys(kids, pose_of)
        cost = planner.checker.cost(poses)
        _, flippers = planner._assess_children(poses, sk, cost, base, kids, pose_of, keys)
        parts = _PoseParts(sk, base, pose_of, flippers, keys[1])
        got = planner._exact_margins(kids[idx], parts, idx)
        want = exact_margins(planner.checker, kids[idx])
        if rounded:
            assert np.array_equal(got, want)
        else:
            assert np.array_equal(np.isinf(got), np.isinf(want))
            fin = np.isfinite(want)
            assert np.abs(got[fin] - want[fin]).max() <= 1e-9
        assert (want > 0).any() and (want < 0).any() and np.isinf(want).any()


@pytest.mark.parametrize("seed", range(4))
def test_combine_children_parts_equals_numpy(seed: int) -> None:
    """The children's parts combined in one compiled loop equal the numpy form, bit for
    bit: random base and flipper parts with -inf supports (nothing touching), NaN, inf,
    -0.0 beside 0.0, and failures in every flipper."""
    from shared.planner import _combine_children_parts, _combine_children_parts_numpy

    rng = np.random.default_rng(60 + seed)
    p, c, k = 9, 200, 36

    def part(u: int) -> PartEval:
        sup = np.round(rng.normal(0.1, 0.05, (u, k)), 2)
        sup[rng.random((u, k)) < 0.2] = -np.inf
        sup[rng.random((u, k)) < 0.05] = -0.0
        clear = np.round(rng.normal(0.0, 0.01, u), 3)
        clear[rng.random(u) < 0.1] = np.inf
        if seed == 3:
            sup[rng.random((u, k)) < 0.001] = np.nan
            clear[rng.random(u) < 0.05] = np.nan
        fail = np.where(rng.random(u) < 0.3, rng.integers(1, 14, u), 0).astype(np.int16)
        touch = rng.random(u) < 0.5
        return PartEval(clear, fail, touch, sup, np.zeros((u, 2, 2)), np.zeros((u, 2), bool))

    base = (part(p), part(p), part(p))
    sizes = rng.integers(1, 40, 4)
    flippers = [part(int(u)) for u in sizes]
    invs = [rng.integers(0, u, c) for u in sizes]
    pose_of = rng.integers(0, p, c)
    cog = np.round(rng.normal(0.0, 0.03, (c, k)) + rng.normal(0.0, 0.1, (c, 1)), 2)
    got = _combine_children_parts(base, flippers, invs, pose_of, cog)
    want = _combine_children_parts_numpy(base, flippers, invs, pose_of, cog)
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype and g.shape == w.shape
        assert np.array_equal(g, w, equal_nan=g.dtype.kind == "f")
    margin = want[4]
    assert (margin > 0).any() and (margin < 0).any() and (want[1] != 0).any()


@pytest.mark.parametrize("seed", range(3))
def test_option_flipper_ids_give_the_childrens_keys(seed: int) -> None:
    """The children's flipper keys found from their flipper options equal ``_flipper_keys``
    of the children themselves, bit for bit: options with repeated values (also across
    pairs of one pose) and angles equal up to the rounding, the identical children deduped
    as the planner dedups them (the first of each kept, in a random order)."""
    from shared.checks import unique_rows
    from shared.kinematics import FLIPPERS
    from shared.planner import _flipper_keys, _flipper_variants, _option_flipper_ids

    rng = np.random.default_rng(30 + seed)
    for c0, m, nv in ((1, 1, 1), (12, 3, 6), (80, 9, 6)):
        opt = rng.integers(-3, 4, (c0, 4, nv)) * 0.1
        opt[rng.random(opt.shape) < 0.2] += 1e-12  # the same angle after rounding
        pose = rng.integers(0, m, c0)
        ang, _ = _flipper_variants(opt, np.ones(opt.shape, bool))
        pose_of = np.tile(pose, nv * nv)
        order = rng.permutation(ang.shape[0])
        first, _ = unique_rows(np.column_stack([pose_of[order], np.round(ang[order], 9)]))
        slot = order[np.sort(first)]
        children = np.zeros((slot.size, 10))
        children[:, list(FLIPPERS)] = ang[slot]
        rows, ids = _option_flipper_ids(opt, pose)
        invs = [ids[slot, j] for j in range(4)]
        want_rows, want_invs = _flipper_keys(children, pose_of[slot])
        for j in range(4):
            assert np.array_equal(rows[j], want_rows[j])
            assert np.array_equal(invs[j], want_invs[j])
        assert c0 == 1 or slot.size < ang.shape[0]  # identical children were dropped


@pytest.mark.parametrize("seed", range(3))
def test_first_of_each_equals_unique_rows(seed: int) -> None:
    """The first of each group of identical flipper variants, found from one integer per
    variant (and, past the integers' range, from the rows of flipper row indices), is what
    ``unique_rows`` of (pose, rounded angles) gives: options repeated across pairs of one
    pose and equal up to the rounding, variants in an order with ties."""
    from shared.planner import (
        _first_of_each,
        _first_of_each_rows,
        _flipper_variants,
        _option_flipper_ids,
    )

    rng = np.random.default_rng(150 + seed)
    for c0, m, nv in ((1, 1, 1), (12, 3, 6), (90, 7, 6)):
        opt = rng.integers(-3, 4, (c0, 4, nv)) * 0.1
        opt[rng.random(opt.shape) < 0.2] += 1e-12  # the same angle after rounding
        opt[rng.random(opt.shape) < 0.05] = -0.0
        pose = rng.integers(0, m, c0)
        ang, _ = _flipper_variants(opt, np.ones(opt.shape, bool))
        pose_of = np.tile(pose, nv * nv)
        order = np.argsort(rng.integers(0, 5, ang.shape[0]), kind="stable")
        rows, ids = _option_flipper_ids(opt, pose)
        want = _first_of_each_rows(order, pose_of, ang)
        sizes = [r.shape[0] for r in rows]
        assert np.array_equal(_first_of_each(order, ids, sizes), want)
        assert np.array_equal(_first_of_each(order, ids, [2**16] * 4), want)  # no integer
        assert c0 == 1 or want.size < ang.shape[0]  # identical variants were dropped


def _no_reference(*args: object) -> None:
    raise AssertionError("the reference was called where the compiled path should be")


@pytest.mark.parametrize("seed", range(4))
def test_first_children_equal_the_references(seed: int) -> None:
    """The compiled first-of-each and flipper keys of the children equal those of
    ``_option_flipper_ids`` and ``_first_of_each`` (both tested against ``unique_rows``
    above) bit for bit: repeated options, angles equal up to the rounding, -0.0 beside 0.0,
    a subset of the slots in an order with ties; and an infinite angle, which the references
    take."""
    from shared.planner import _first_children, _first_of_each, _option_flipper_ids

    rng = np.random.default_rng(190 + seed)
    for c0, m, nv in ((1, 1, 1), (12, 3, 6), (90, 7, 6)):
        opt = rng.integers(-3, 4, (c0, 4, nv)) * 0.1
        opt[rng.random(opt.shape) < 0.2] += 1e-12
        opt[rng.random(opt.shape) < 0.05] = -0.0
        if seed == 3:
            opt[0, 1, 0] = np.inf
        pose = rng.integers(0, m, c0)
        slots = np.argsort(rng.integers(0, 5, nv * nv * c0), kind="stable")
        order = slots[rng.random(slots.size) < 0.7]
        if seed == 3:
            sel, (rows, ids) = _first_children(opt, pose, order)
        else:  # the compiled path, not the references
            with pytest.MonkeyPatch.context() as mp:
                mp.setattr("shared.planner._option_flipper_ids", _no_reference)
                mp.setattr("shared.planner._first_of_each", _no_reference)
                sel, (rows, ids) = _first_children(opt, pose, order)
        want_rows, want_ids = _option_flipper_ids(opt, pose)
        want = _first_of_each(order, want_ids, [r.shape[0] for r in want_rows])
        assert np.array_equal(sel, want)
        for j in range(4):
            assert rows[j].shape == want_rows[j].shape
            assert np.array_equal(rows[j].view(np.int64), want_rows[j].view(np.int64))  # bits
            assert np.array_equal(ids[j], want_ids[want, j])
        assert c0 == 1 or sel.size < order.size


@pytest.mark.parametrize("seed", range(4))
def test_tiled_stable_order_equals_argsort(seed: int) -> None:
    """The children's order by their parents' accumulated cost, from the parents' order
    alone, is numpy's stable argsort of the tiled costs: many ties, -0.0 beside 0.0, one
    value and one tile, and NaN."""
    from shared.planner import _tiled_stable_order, _tiled_stable_order_numpy

    rng = np.random.default_rng(170 + seed)
    for c, tiles in ((1, 1), (1, 36), (40, 1), (150, 36)):
        values = rng.integers(0, 6, c) * 0.25
        values[rng.random(c) < 0.1] = -0.0
        if seed == 3:
            values[rng.random(c) < 0.1] = np.nan
        got = _tiled_stable_order(values, tiles)
        assert np.array_equal(got, _tiled_stable_order_numpy(values, tiles))


def _children_by_enumeration(
    planner: Planner,
    poses: np.ndarray,
    contacts: np.ndarray,
    blocked: np.ndarray,
    prev_q: np.ndarray,
    total: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The children of every (parent, pose, flipper variant), one at a time: the reference
    for ``Planner._children``. Children failing their flipper options are dropped, as are
    every child of a pose with a flipper blocked at its upper limit and every pair failing
    its transition; of identical children (same pose, flippers equal after rounding to 1e-9)
    the one of the lowest parent total is kept (ties: the lower variant, then the earlier
    pair). Returns children, parents, poses and the deepest failure dropped."""
    from shared.checks import CODE
    from shared.kinematics import FLIPPERS
    from shared.planner import _FLIPPER_OFFSETS

    fl = list(FLIPPERS)
    lim = planner.robot.limits
    rate = planner.cfg.max_step_flipper(lim.flipper_rate)
    entries = []
    first_transition_fail = 0
    any_pair = any_blocked = False
    for p in range(prev_q.shape[0]):
        for m in range(poses.shape[0]):
            qb = poses[m].copy()
            qb[fl] = prev_q[p, fl]
            code = int(planner.checker.transition(prev_q[p : p + 1], qb[None])[0])
            if code != 0:
                first_transition_fail = first_transition_fail or code
                continue
            any_pair = True
            if blocked[m].any():
                any_blocked = True
                continue
            pf, c = prev_q[p, fl], contacts[m]
            opts = [np.clip(c, pf - rate, pf + rate), pf] + [pf + d for d in _FLIPPER_OFFSETS]
            nv = len(opts)
            for vf in range(nv):
                for vr in range(nv):
                    ang = np.array([opts[vf][0], opts[vf][1], opts[vr][2], opts[vr][3]])
                    ok = all(
                        c[j] - 1e-9 <= ang[j] <= lim.flipper_max + 1e-9
                        and abs(ang[j] - pf[j]) <= rate + 1e-9
                        for j in range(4)
                    )
                    entries.append((total[p], vf * nv + vr, p * poses.shape[0] + m, p, m, ang, ok))
    if not any_pair:
        return np.zeros((0, 10)), np.zeros(0, int), np.zeros(0, int), first_transition_fail
    worst = CODE["flipper_above_limit"] if any_blocked else 0
    entries.sort(key=lambda e: (e[0], e[1], e[2]))
    seen = set()
    q, parent, pose_of = [], [], []
    for _, _, _, p, m, ang, ok in entries:
        if not ok:
            worst = max(worst, CODE["step_flipper"])
            continue
        key = (m, *np.round(ang, 9).tolist())
        if key in seen:
            continue
        seen.add(key)
        child = poses[m].copy()
        child[fl] = ang
        q.append(child)
        parent.append(p)
        pose_of.append(m)
    return np.array(q).reshape(-1, 10), np.array(parent, int), np.array(pose_of, int), worst


@pytest.mark.parametrize("seed", range(4))
def test_children_equal_the_enumeration(seed: int) -> None:
    """``Planner._children`` (parents x poses x flipper variants, deduplicated and the
    failures dropped, in arrays) equals the enumeration of each child, bit for bit: parents
    with tied totals and flippers a multiple of 10 deg apart (so that children of different
    parents coincide), some poses beyond a parent's step bounds, some poses blocked. The
    flipper keys it returns give each child's (pose, rounded angle)."""
    from shared.kinematics import FLIPPERS
    from shared.planner import _Beam

    robot = _robot()
    lim = robot.limits
    planner = Planner(
        inflate_map(load_map("flat", (0.0, 0.0), (0.4, 0.0)), robot.geometry.wheel_radius),
        robot,
        PlannerConfig(),
    )
    rng = np.random.default_rng(90 + seed)
    b, m = (1, 1) if seed == 0 else (6, 9)
    prev_q = np.zeros((b, 10))
    prev_q[:, 2] = rng.uniform(0.0, 0.01, b)
    prev_q[:, PITCH] = rng.uniform(-0.05, 0.05, b)
    prev_q[:, list(FLIPPERS)] = rng.integers(-2, 3, (b, 4)) * math.radians(10.0)
    total = rng.integers(0, 3, b).astype(float)
    poses = np.full((m, 10), np.nan)
    poses[:, :3] = 0.0
    poses[:, 2] = rng.uniform(0.0, 0.01, m)
    poses[:, PITCH] = rng.uniform(-0.2, 0.2, m)  # some beyond the per-step pitch bound
    poses[:, ROLL] = 0.0
    contacts = rng.uniform(lim.flipper_min, 0.5, (m, 4))
    contacts[rng.random((m, 4)) < 0.3] = lim.flipper_min
    blocked = rng.random((m, 4)) < 0.05
    prev = _Beam(prev_q, np.zeros(b, np.intp), np.zeros(b), total)
    q, parent, pose_of, worst, (rows, invs) = planner._children(poses, contacts, blocked, prev)
    want_q, want_parent, want_pose, want_worst = _children_by_enumeration(
        planner, poses, contacts, blocked, prev_q, total
    )
    assert np.array_equal(q, want_q, equal_nan=True)
    assert np.array_equal(parent, want_parent)
    assert np.array_equal(pose_of, want_pose)
    assert worst == want_worst
    for j, col in enumerate(FLIPPERS):
        assert np.array_equal(rows[j][invs[j]], np.column_stack([pose_of, np.round(q[:, col], 9)]))
    if seed:
        assert q.shape[0] > 0 and worst != 0  # some kept, some dropped
    # a blocked pose that no parent reaches does not count; with no pair reachable the first
    # failed transition (in pair order) is reported, not the deepest
    two = np.zeros((2, 10))
    two[0, PITCH] = 1.0  # step_pitch from every parent
    two[1, 2] = 1.0  # step_height
    calm = np.zeros((b, 10))
    calm_prev = _Beam(calm, np.zeros(b, np.intp), np.zeros(b), np.zeros(b))
    low = np.full((2, 4), lim.flipper_min)
    q, _, _, worst, _ = planner._children(two, low, np.ones((2, 4), bool), calm_prev)
    want = _children_by_enumeration(planner, two, low, np.ones((2, 4), bool), calm, np.zeros(b))
    assert q.shape[0] == 0 and worst == want[3] == CHECKS.index("step_pitch") + 1
    near = np.zeros((2, 10))
    near[0, 2] = 1.0  # unreachable, and blocked
    blocked_far = np.array([[True, False, False, False], [False] * 4])
    q, _, _, worst, _ = planner._children(near, low, blocked_far, calm_prev)
    want = _children_by_enumeration(planner, near, low, blocked_far, calm, np.zeros(b))
    assert q.shape[0] > 0 and worst == want[3] == 0
    # every pose blocked; every pose beyond every parent's pitch bound
    far = poses.copy()
    far[:, PITCH] = 1.0
    for ps, bl in ((poses, np.ones_like(blocked)), (far, blocked)):
        q, _, _, worst, _ = planner._children(ps, contacts, bl, prev)
        want = _children_by_enumeration(planner, ps, contacts, bl, prev_q, total)
        assert q.shape[0] == 0 and want[0].shape[0] == 0
        assert worst == want[3] != 0


@pytest.mark.parametrize("seed", range(3))
def test_parts_kernel_equals_part_eval(seed: int) -> None:
    """The compiled reduction of segments' gaps to parts equals ``Checker._part_eval`` of
    each part (numpy, one part at a time), bit for bit: random gaps with NaN among them,
    segments both unknown and outside, touching points on and off, parts of 1, 2 and 39
    segments per configuration, with and without the support function, and a part of no
    configuration."""
    from shared.checks import SegmentGaps as _Gaps
    from shared.parts_kernels import parts_kernel

    robot = _robot()
    emap = load_map("flat", (0.0, 0.0), (0.4, 0.0))
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    grid = Grid(np.asarray(inflated.heights), inflated.resolution, inflated.origin)
    ck = Checker(grid, robot, PlannerConfig())
    rng = np.random.default_rng(210 + seed)
    layout = [(7, 1), (5, 2), (0, 3), (4, 39), (9, 1)]  # (configurations, group)
    n = sum(u * g for u, g in layout)
    gap = rng.normal(0.0, 0.004, n)
    gap[rng.random(n) < 0.05] = np.nan
    gap[rng.random(n) < 0.05] = 0.0
    gap[rng.random(n) < 0.05] = -0.0  # which zero a minimum keeps is not compared (== only)
    unknown = rng.random(n) < 0.1
    outside = rng.random(n) < 0.1
    touch_xy = rng.uniform(-1.0, 1.0, (n, 2, 2))
    t = rng.random(n) < 0.1
    touch = np.stack([t, t], axis=1)
    touch[rng.random(n) < 0.2, 1] = False
    touch[rng.random(n) < 0.2, 0] = False
    touch[7:9] = [[False, False], [False, True]]  # a pair touching only at its second's end
    sizes = [u * g for u, g in layout]
    seg_start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.intp)
    row_start = np.concatenate([[0], np.cumsum([u for u, _ in layout])]).astype(np.intp)
    for support in (True, False):
        r_n = int(row_start[-1])
        clear, fail = np.empty(r_n), np.empty(r_n, np.int16)
        touching, sup = np.empty(r_n, bool), np.full((r_n, ck.dirs.shape[0]), 7.0)
        parts_kernel(
            gap,
            unknown,
            outside,
            touch_xy,
            touch,
            seg_start,
            np.array([g for _, g in layout], np.intp),
            row_start,
            np.full(len(layout), support),
            ck.cfg.tol,
            ck._codes,
            ck.dirs,
            clear,
            fail,
            touching,
            sup,
        )
        for p, (u, g) in enumerate(layout):
            s, r = slice(seg_start[p], seg_start[p + 1]), slice(row_start[p], row_start[p + 1])
            if u == 0:  # nothing to compare (numpy's reshape of an empty part fails)
                continue
            sg = _Gaps(gap[s], unknown[s], outside[s], touch_xy[s], touch[s])
            want = ck._part_eval(sg, g, support)
            assert np.array_equal(clear[r], want.clearance, equal_nan=True)
            assert np.array_equal(fail[r], want.fail)
            assert np.array_equal(touching[r], want.touch)
            if support:
                assert np.array_equal(sup[r], want.support)
            else:
                assert (sup == 7.0).all()  # left as it was
    assert np.isnan(clear).any() and (fail == CHECKS.index("outside_map") + 1).any()
    assert (fail == CHECKS.index("unknown_cell") + 1).any()
    assert (fail == CHECKS.index("clearance") + 1).any() and (fail == 0).any()


def test_buckets_count_an_unplaced_flipper_as_zero() -> None:
    """The beam buckets count an unplaced (NaN) flipper as 0 as np.nan_to_num does, with
    infinite flippers in infinite buckets either way."""
    from shared.planner import _buckets

    cfg = PlannerConfig()
    rng = np.random.default_rng(5)
    q = rng.uniform(-2.0, 2.0, (300, 10))
    q[:, 6:][rng.random((300, 4)) < 0.2] = np.nan
    q[:4, 6], q[:4, 7], q[4:8, 8], q[8:12, 5] = np.inf, 0.1, -np.inf, 0.0
    got = _buckets(cfg, q)
    with np.errstate(over="ignore"):
        front = np.floor(np.nan_to_num(0.5 * (q[:, 6] + q[:, 7])) / cfg.bucket_flipper)
        rear = np.floor(np.nan_to_num(0.5 * (q[:, 8] + q[:, 9])) / cfg.bucket_flipper)
    assert np.array_equal(got[:, 4], front) and np.array_equal(got[:, 5], rear)
    assert np.isinf(got[:4, 4]).all() and (got[:, 4] == 0).any()
