"""The compiled stability margins (``shared.stability_kernels``) against the reference
``shared.checks.exact_margin`` (numpy's unique rows and scipy's ConvexHull): seeded random
point sets, including the degenerate ones (no point, one point, points on one line, on two
parallel lines as two tracks give, duplicates after rounding) and centres inside, outside and
on the hull."""

from __future__ import annotations

import numpy as np
import pytest

from shared.checks import exact_margin
from shared.stability_kernels import margins_kernel


def _points(rng: np.random.Generator, kind: int, n: int) -> np.ndarray:
    if kind == 0:  # general position
        return rng.uniform(-0.2, 0.2, (n, 2))
    if kind == 1:  # one line along x
        return np.column_stack([rng.uniform(-0.2, 0.2, n), np.full(n, 0.06)])
    if kind == 2:  # two parallel lines (the tracks)
        side = np.where(rng.random(n) < 0.5, 0.06, -0.06)
        return np.column_stack([rng.uniform(0.0, 0.145, n), side])
    if kind == 3:  # few distinct points after rounding to 1e-6
        return rng.integers(-2, 3, (n, 2)) * 0.003 + 1e-8 * rng.normal(size=(n, 2))
    t = rng.uniform(0.0, 1.0, n)  # one oblique line: collinear only up to rounding
    return np.column_stack([0.1 + 0.3 * t, -0.05 + 0.2 * t])


@pytest.mark.parametrize("seed", range(6))
def test_margins_kernel_equals_exact_margin(seed: int) -> None:
    rng = np.random.default_rng(300 + seed)
    u, p = 400, 14
    xy = np.empty((u, p, 2))
    mask = rng.random((u, p)) < 0.7
    cog = rng.uniform(-0.25, 0.25, (u, 2))
    for i in range(u):
        xy[i] = _points(rng, i % 5, p)
        if i % 7 == 0:  # the centre on a hull vertex, or the centroid of the points
            pts = xy[i, mask[i]]
            if pts.shape[0]:
                cog[i] = pts[0] if i % 2 else pts.mean(axis=0)
    mask[::23] = False  # no point at all
    got = np.empty(u)
    margins_kernel(xy, mask, cog, got)
    ref = np.array([exact_margin(xy[i, mask[i]], cog[i]) for i in range(u)])
    assert (np.isinf(ref) == np.isinf(got)).all()
    fin = np.isfinite(ref)
    assert (ref[~fin] == got[~fin]).all()
    assert np.abs(ref[fin] - got[fin]).max() <= 1e-12
    # the signs agree away from zero: a centre on a degenerate hull (points on one line up to
    # rounding) is +-1e-17 from qhull's facets and 0 from the exact line here
    clear = np.abs(ref) > 1e-12
    assert (np.sign(ref[clear]) == np.sign(got[clear])).all()
    assert (got > 0).any() and (got < 0).any()  # both inside and outside were drawn


@pytest.mark.parametrize("seed", range(4))
def test_support_equals_reduceat(seed: int) -> None:
    """The checker's support function (compiled grouped maximum) against numpy's reduceat,
    bit for bit: parts with no, one and many touching points, ties and -inf rows."""
    from shared.checks import Checker
    from shared.contact import Grid
    from shared.planner_config import PlannerConfig
    from shared.robot import load_robot

    rng = np.random.default_rng(400 + seed)
    ck = Checker(Grid(np.zeros((4, 4)), 0.003, (0.0, 0.0)), load_robot(), PlannerConfig())
    u, p = 300, 6
    xy = rng.uniform(-0.3, 0.3, (u, p, 2))
    xy[::5, 1] = xy[::5, 0]  # repeated points: exact ties
    xy[::7] = np.round(xy[::7], 2)
    mask = rng.random((u, p)) < rng.uniform(0.0, 1.0, (u, 1))
    mask[::11] = False
    got = ck._support(xy, mask)
    ref = ck._support_numpy(xy, mask)
    assert np.array_equal(got, ref)
    assert np.isneginf(got).all(axis=1).any() and np.isfinite(got).all(axis=1).any()
