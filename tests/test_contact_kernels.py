"""The compiled contact kernels (``shared.contact_kernels``) against the vectorised numpy
references in ``shared.contact`` (themselves checked against brute force in test_contact):
seeded random terrains with unknown cells, map edges, points on cell boundaries, vertical
and degenerate segments, pivots near drop-offs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.contact import (
    Grid,
    roll_first_contact,
    roll_first_contact_numpy,
    segment_gaps,
    segment_gaps_numpy,
    tilted_first_contact,
    tilted_first_contact_numpy,
)
from shared.kinematics import rotation


def _grid(rng: np.random.Generator, stepped: bool) -> Grid:
    h = float(rng.choice([0.003, 0.005, 0.01]))
    d = rng.uniform(0.0, 0.1, (40, 50))
    if stepped:
        d = np.round(d / 0.05) * 0.05  # flat tops: many exact ties
    d[rng.random(d.shape) < 0.03] = np.nan
    return Grid(d, h, (float(rng.uniform(-0.1, 0.1)), float(rng.uniform(-0.1, 0.1))))


def _same(ref: np.ndarray, got: np.ndarray, tol: float) -> None:
    assert ref.shape == got.shape
    assert (np.isfinite(ref) == np.isfinite(got)).all()
    inf = ~np.isfinite(ref)
    assert (ref[inf] == got[inf]).all()  # the same sign of infinity
    if (~inf).any():
        assert np.abs(ref[~inf] - got[~inf]).max() <= tol


@pytest.mark.parametrize("seed", range(12))
def test_segment_gaps_kernel_equals_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    g = _grid(rng, stepped=seed % 3 == 0)
    h = g.resolution
    n = 400
    a = np.column_stack(
        [rng.uniform(-0.05, 50 * h, n), rng.uniform(-0.05, 40 * h, n), rng.uniform(0, 0.15, n)]
    )
    b = a + np.column_stack([rng.normal(0, 0.1, n), rng.normal(0, 0.1, n), rng.normal(0, 0.05, n)])
    b[:20, :2] = a[:20, :2]  # vertical segments
    b[20:40, 0] = a[20:40, 0]  # along y only
    b[40:50, 1] = a[40:50, 1]  # along x only
    cells = np.rint((a[50:80, 0] - g.origin[0]) / h)
    a[50:80, 0] = g.origin[0] + (cells + 0.5) * h  # starting on a cell boundary
    ref = segment_gaps_numpy(g, a, b, 0.005)
    got = segment_gaps(g, a, b, 0.005)
    _same(ref.min_gap, got.min_gap, 1e-12)
    _same(ref.touch_xy, got.touch_xy, 1e-12)
    for name in ("unknown", "outside", "touch"):
        assert (getattr(ref, name) == getattr(got, name)).all(), name


@pytest.mark.parametrize("seed", range(8))
def test_tilted_kernel_equals_numpy(seed: int) -> None:
    rng = np.random.default_rng(50 + seed)
    g = _grid(rng, stepped=seed % 2 == 0)
    h = g.resolution
    n = 60
    p = np.column_stack(
        [rng.uniform(0, 50 * h, n), rng.uniform(0, 40 * h, n), rng.uniform(0.0, 0.15, n)]
    )
    r = rotation(
        rng.uniform(0, 2 * math.pi, n), rng.uniform(-0.6, 0.6, n), rng.uniform(-0.6, 0.6, n)
    )
    sign = np.where(rng.random(n) < 0.5, 1.0, -1.0)[:, None]
    e1, e2 = sign * r[:, :, 0], r[:, :, 2]
    lo = np.full(n, math.radians(-90))
    hi = rng.uniform(0.2, 1.2, n)
    ref = tilted_first_contact_numpy(g, p, e1, e2, 0.135, lo, hi)
    got = tilted_first_contact(g, p, e1, e2, 0.135, lo, hi)
    _same(ref, got, 1e-9)


@pytest.mark.parametrize("seed", range(8))
def test_roll_kernel_equals_numpy(seed: int) -> None:
    rng = np.random.default_rng(80 + seed)
    g = _grid(rng, stepped=seed % 2 == 0)
    h = g.resolution
    n = 60
    p = np.column_stack(
        [rng.uniform(0, 50 * h, n), rng.uniform(0, 40 * h, n), rng.uniform(0.0, 0.12, n)]
    )
    yaw = rng.uniform(0, 2 * math.pi, n)
    pitch = rng.uniform(-0.6, 0.6, n)
    pitch[:5] = 0.0  # level axes: the flat branch
    r = rotation(yaw, pitch, np.zeros(n))
    u = r[:, :, 0]
    v = np.column_stack([np.sin(yaw), -np.cos(yaw), np.zeros(n)])  # toward the right side
    v[::2] *= -1.0
    up = rng.uniform(0.3, 0.9, n)
    ref = roll_first_contact_numpy(g, p, u, v, 0.145, 0.12, up, 2 * h)
    got = roll_first_contact(g, p, u, v, 0.145, 0.12, up, 2 * h)
    _same(ref, got, 1e-9)
