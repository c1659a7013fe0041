"""First-contact solvers against slow, obviously-correct angular sweeps (METHOD 4.1, 4.2).

Each brute force lowers the part from the top of its range in 0.02 deg steps, samples it
densely (h/40 along segments, h/8 over the belly) and reports the first angle at which a
sample point is at or below the nearest cell's D. Agreement: 0.2 deg, or the angle that half
a cell subtends at the brute force's contact point (METHOD: "within 0.2 deg or half a cell").
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.contact import Grid, roll_first_contact, tilted_first_contact, vertical_first_contact
from shared.kinematics import rotation

H = 0.005
STEP = math.radians(0.02)


def _terrain(rng: np.random.Generator, shape: tuple[int, int] = (80, 80)) -> np.ndarray:
    d = np.zeros(shape)
    for _ in range(4):
        r0, c0 = rng.integers(0, shape[0]), rng.integers(0, shape[1])
        d[r0 : r0 + rng.integers(3, 20), c0 : c0 + rng.integers(3, 20)] = rng.uniform(-0.1, 0.15)
    return d + rng.normal(0, 0.003, shape)


def _blocked(g: Grid, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    d = g.at(x, y)
    return np.where(np.isnan(d), 1e3, d)


def brute_vertical(g: Grid, p, d, length, eps_u, top):
    s = np.arange(0.0, length + 1e-12, H / 40)
    gam = top
    while gam > -math.pi / 2:
        u = s * math.cos(gam)
        z = p[2] + s * math.sin(gam)
        m = u > eps_u
        hit = z[m] <= _blocked(g, p[0] + u[m] * d[0], p[1] + u[m] * d[1])
        if hit.any():
            return gam, float(s[m][hit][0])
        gam -= STEP
    return -math.inf, math.inf


def brute_tilted(g: Grid, p, e1, e2, length, lo, hi):
    s = np.arange(0.0, length + 1e-12, H / 40)
    r0 = round((p[1] - g.origin[1]) / H)
    c0 = round((p[0] - g.origin[0]) / H)
    a = hi
    while a > lo:
        pts = p + s[:, None] * (math.cos(a) * e1 + math.sin(a) * e2)
        r = np.rint((pts[:, 1] - g.origin[1]) / H)
        c = np.rint((pts[:, 0] - g.origin[0]) / H)
        m = ~((np.abs(r - r0) <= 1) & (np.abs(c - c0) <= 1))
        hit = pts[m, 2] <= _blocked(g, pts[m, 0], pts[m, 1])
        if hit.any():
            return a, float(s[m][hit][0])
        a -= STEP
    return -math.inf, math.inf


def brute_roll(g: Grid, p, u, v, base_length, width, upper, eps):
    nrm = np.cross(v, u)
    nrm = nrm if nrm[2] > 0 else -nrm
    aa, bb = np.meshgrid(
        np.arange(0, base_length + 1e-12, H / 8), np.arange(0, width + 1e-12, H / 8), indexing="ij"
    )
    aa, bb = aa.ravel(), bb.ravel()
    e = upper
    while e > -upper:
        pts = p + aa[:, None] * u + bb[:, None] * (math.cos(e) * v + math.sin(e) * nrm)
        m = bb * math.cos(e) > eps
        hit = pts[m, 2] <= _blocked(g, pts[m, 0], pts[m, 1])
        if hit.any():
            return e, float(bb[m][hit].min())
        e -= STEP
    return -math.inf, math.inf


def _agree(got: float, ref: float, radius: float, top: float) -> bool:
    got = min(got, top)  # +inf means "touching at the top of the range"
    if not math.isfinite(got) and not math.isfinite(ref):
        return True
    tol = max(math.radians(0.2), math.atan2(0.5 * H, max(radius, 1e-9)))
    return abs(got - ref) <= tol + STEP


@pytest.mark.parametrize("seed", range(12))
def test_vertical_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    g = Grid(_terrain(rng), H, (0.0, 0.0))
    for _ in range(3):
        p = np.array([rng.uniform(0.12, 0.28), rng.uniform(0.12, 0.28), rng.uniform(-0.05, 0.1)])
        a = rng.uniform(0, 2 * math.pi)
        d = np.array([math.cos(a), math.sin(a)])
        length = float(rng.choice([0.135, 0.145, 0.28]))
        got = float(vertical_first_contact(g, p[None], d, length, H)[0])
        top = math.radians(89.9)
        ref, rad = brute_vertical(g, p, d, length, H, top)
        assert _agree(got, ref, rad, math.inf), (math.degrees(got), math.degrees(ref))


def test_vertical_drop_off_reaches_past_the_edge() -> None:
    """A segment over the edge of a block must reach down past the edge."""
    d = np.zeros((40, 120))
    d[:, :40] = 0.1  # block up to x = 0.195 m, then a 10 cm drop
    g = Grid(d, H, (0.0, 0.0))
    # pivot on the block's last cell, so the segment (beyond eps_u) is wholly over the drop
    p = np.array([[0.1965, 0.1, 0.1]])
    got = float(vertical_first_contact(g, p, np.array([1.0, 0.0]), 0.135, H)[0])
    # the tip reaches the lower ground: sin(gamma) = -0.1 / 0.135, not level with the edge
    assert got == pytest.approx(math.asin(-0.1 / 0.135), abs=math.radians(0.2))
    ref, _ = brute_vertical(g, p[0], np.array([1.0, 0.0]), 0.135, H, math.radians(89.9))
    assert abs(got - ref) < math.radians(0.2)


def test_vertical_column_beyond_reach_blocks_rim() -> None:
    d = np.zeros((40, 120))
    d[:, 30:] = 0.5  # a wall whose face is 0.15 - 0.01 m ahead, far above the reach circle
    g = Grid(d, H, (0.0, 0.0))
    p = np.array([[0.02, 0.1, 0.0]])
    got = float(vertical_first_contact(g, p, np.array([1.0, 0.0]), 0.135, H)[0])
    u_in = 0.5 * (29 + 30) * H - 0.02  # the wall's first cell boundary
    assert got == pytest.approx(math.acos(u_in / 0.135), abs=1e-9)


def test_vertical_nothing_touched_is_minus_inf() -> None:
    g = Grid(np.full((80, 80), -1.0), H, (0.0, 0.0))
    got = vertical_first_contact(g, np.array([[0.1, 0.1, 0.0]]), np.array([0.0, 1.0]), 0.1, H)
    assert got[0] == -math.inf


@pytest.mark.parametrize("seed", range(10))
def test_tilted_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    g = Grid(_terrain(rng), H, (0.0, 0.0))
    lo, hi = math.radians(-90), math.radians(56)
    for _ in range(2):
        p = np.array([rng.uniform(0.15, 0.25), rng.uniform(0.15, 0.25), rng.uniform(0.0, 0.12)])
        r = rotation(rng.uniform(0, 2 * math.pi), rng.uniform(-0.5, 0.5), rng.uniform(-0.6, 0.6))
        e1 = r[:, 0] * (1 if rng.random() < 0.5 else -1)  # front or rear flipper
        e2 = r[:, 2]
        got = float(tilted_first_contact(g, p[None], e1[None], e2[None], 0.135, lo, hi)[0])
        ref, rad = brute_tilted(g, p, e1, e2, 0.135, lo, hi)
        assert _agree(got, ref, rad, hi), (math.degrees(got), math.degrees(ref))


def test_tilted_on_flat_ground_rests_level() -> None:
    g = Grid(np.zeros((60, 60)), H, (0.0, 0.0))
    r = rotation(0.3, 0.0, math.radians(5))
    p = np.array([[0.15, 0.15, 0.0]])
    got = tilted_first_contact(g, p, r[None, :, 0], r[None, :, 2], 0.135, -1.5, 0.9)
    # the flipper plane is rolled 5 deg: a level segment lies in the ground plane
    assert got[0] == pytest.approx(0.0, abs=math.radians(0.3))


@pytest.mark.parametrize("seed", range(10))
def test_roll_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(200 + seed)
    g = Grid(_terrain(rng), H, (0.0, 0.0))
    up = math.radians(45)
    p = np.array([rng.uniform(0.15, 0.25), rng.uniform(0.15, 0.25), 0.0])
    z0 = g.at(p[:1], p[1:2])[0]
    p[2] = z0 if math.isfinite(z0) else 0.0
    r = rotation(rng.uniform(0, 2 * math.pi), rng.uniform(-0.5, 0.5), 0.0)
    u = r[:, 0]
    v = -r[:, 1]
    v[2] = 0.0
    v /= np.linalg.norm(v)
    got = float(roll_first_contact(g, p[None], u[None], v[None], 0.145, 0.12, up, 2 * H)[0])
    ref, rad = brute_roll(g, p, u, v, 0.145, 0.12, up, 2 * H)
    assert _agree(got, ref, rad, up), (math.degrees(got), math.degrees(ref))


def test_roll_on_a_cross_slope_equals_the_slope() -> None:
    """Ground rising across the path at 10 deg: the base rolls by the slope. Only cells
    more than 5 cm from the axis count here: nearer, the staircase of nearest-cell heights
    (corners (h/2) tan 10 deg above the plane) tilts the answer by more than the slope's
    own precision."""
    ys = np.arange(80) * H
    d = np.tile((ys * math.tan(math.radians(10)))[:, None], (1, 80))
    g = Grid(d, H, (0.0, 0.0))
    p = np.array([[0.1, 0.1, 0.1 * math.tan(math.radians(10))]])
    # reference track along +x at y = 0.1, the other side toward +y (uphill)
    got = roll_first_contact(
        g, p, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]), 0.145, 0.12, 0.8, 0.05
    )
    assert got[0] == pytest.approx(math.radians(10), abs=math.radians(0.6))
