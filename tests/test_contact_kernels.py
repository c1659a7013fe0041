"""The compiled contact kernels (``shared.contact_kernels``) against the vectorised numpy
references in ``shared.contact`` (themselves checked against brute force in test_contact):
seeded random terrains with unknown cells, map edges, points on cell boundaries, vertical
and degenerate segments, pivots near drop-offs."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shared.contact import (
    Grid,
    _grid_args,
    _points,
    block_level,
    block_level_numpy,
    block_max,
    cost_terms,
    cost_terms_numpy,
    roll_first_contact,
    roll_first_contact_numpy,
    segment_gaps,
    segment_gaps_numpy,
    segments_clear,
    tilted_first_contact,
    tilted_first_contact_numpy,
    vertical_first_contact,
    vertical_first_contact_numpy,
)
from shared.contact_kernels import (
    roll_first_contact_kernel,
    segment_gaps_kernel,
    segments_clear_kernel,
    tilted_first_contact_kernel,
    vertical_candidates_kernel,
)
from shared.kinematics import rotation


def _points_over(
    rng: np.random.Generator, g: Grid, n: int, margin: float, top: float
) -> np.ndarray:
    """(n, 3) random points over grid ``g``: x, y from ``margin`` m before its first cell to
    its last, z in [0, ``top``)."""
    rows, cols = g.d.shape
    h = g.resolution
    return np.column_stack(
        [
            rng.uniform(-margin, cols * h, n),
            rng.uniform(-margin, rows * h, n),
            rng.uniform(0, top, n),
        ]
    )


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


def _plateaus(rng: np.random.Generator) -> Grid:
    """Terrain of level plateaus (whole blocks and more of one height, as the inflated map of
    flat ground and block tops), a ramp between two of them, and a few unknown cells."""
    h = 0.003
    d = np.full((64, 80), 0.035)
    d[:, 40:] = 0.095  # a step up along x
    d[20:44, 16:30] = 0.06  # a box
    d[:, 30:40] = np.linspace(0.035, 0.095, 10)[None, :]  # a ramp up to the step
    d[50:53, 60:62] = np.nan
    d[rng.integers(0, 64, 5), rng.integers(0, 80, 5)] += 0.001  # a few bumps
    return Grid(d, h, (float(rng.uniform(-0.1, 0.1)), float(rng.uniform(-0.1, 0.1))))


def _plateau_segments(rng: np.random.Generator, g: Grid, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Segments over a plateau grid: resting on it, just above and below, tilted so that
    z crosses D + eps, nearly level through D + eps, along the axes, vertical, ending on
    cell lines, off the map."""
    h = g.resolution
    rows, cols = g.d.shape
    a = np.column_stack(
        [
            g.origin[0] + rng.uniform(-2, cols + 2, n) * h,
            g.origin[1] + rng.uniform(-2, rows + 2, n) * h,
            np.zeros(n),
        ]
    )
    length = rng.uniform(0.0, 0.15, n)
    ang = rng.uniform(-np.pi, np.pi, n)
    ang[: n // 4] = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2], n // 4)  # along the axes
    b = a + np.column_stack([length * np.cos(ang), length * np.sin(ang), np.zeros(n)])
    b[n // 4 : n // 4 + 10, :2] = a[n // 4 : n // 4 + 10, :2]  # vertical
    on_line = slice(n // 2, n // 2 + n // 8)  # ends on a cell line (as flipper tips may)
    b[on_line, 0] = g.origin[0] + (np.floor((b[on_line, 0] - g.origin[0]) / h) + 0.5) * h
    base = g.at(a[:, 0], a[:, 1])
    base = np.where(np.isnan(base), 0.035, base)
    a[:, 2] = base + rng.choice([0.0, 0.0, 1e-12, -1e-12, 0.002, -0.002, 0.004, 0.01], n)
    b[:, 2] = a[:, 2] + rng.choice([0.0, 0.0, 0.003, -0.003, 0.02, -0.02], n) * rng.random(n)
    level = slice(n - n // 8, n)  # nearly level, through D + eps
    a[level, 2] = base[level] + 0.005 - rng.uniform(1e-12, 1e-9, n // 8)
    b[level, 2] = base[level] + 0.005 + rng.uniform(1e-12, 1e-9, n // 8)
    return a, b


def _walked(g: Grid, a: np.ndarray, b: np.ndarray, eps: float, level: np.ndarray) -> tuple:
    """``segment_gaps_kernel``'s outputs with the given block levels, ``shortcut`` on
    (NaN levels: the walk of every segment)."""
    n = a.shape[0]
    outs = (
        np.empty(n),
        np.empty(n, bool),
        np.empty(n, bool),
        np.empty((n, 2, 2)),
        np.empty(n, bool),
    )
    segment_gaps_kernel(*_grid_args(g), level, 8, True, _points(a), _points(b), eps, *outs)
    return outs


@pytest.mark.parametrize("seed", range(6))
def test_segment_gaps_level_blocks_equal_numpy(seed: int) -> None:
    """Over level plateaus, where most segments take the closed form (``Grid.levels``),
    ``segment_gaps`` still equals the numpy reference's walk: the gaps within 1e-12 m, the
    touching points within 1e-12 m but for nearly level segments through D + eps (whose
    crossing the walk interpolates), the flags exactly; and the closed form is what is taken
    there: level heights falsified by 1 mm change the gaps."""
    rng = np.random.default_rng(900 + seed)
    g = _plateaus(rng)
    a, b = _plateau_segments(rng, g, 800)
    eps = 0.005
    ref = segment_gaps_numpy(g, a, b, eps)
    got = segment_gaps(g, a, b, eps)
    _same(ref.min_gap, got.min_gap, 1e-12)
    steep = np.abs(b[:, 2] - a[:, 2]) > 1e-5 * np.hypot(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1])
    _same(ref.touch_xy[steep], got.touch_xy[steep], 1e-12)
    for name in ("unknown", "outside", "touch"):
        assert (getattr(ref, name) == getattr(got, name)).all(), name
    assert got.touch.any() and not got.touch.all()
    assert (got.min_gap < 0).any() and (got.min_gap > 0).any()
    falsified = _walked(g, a, b, eps, g.levels() + 0.001)
    assert not np.allclose(falsified[0], got.min_gap)


@pytest.mark.parametrize("seed", range(6))
def test_segment_gaps_level_blocks_against_the_walk(seed: int) -> None:
    """The closed form against the kernel's own walk, as ``_level_segment_gap`` states it:
    the gap to the bit and the touching flag exactly where b is off the cell lines, else
    the gap within 1 ulp of z; the touching points within ulp(D + eps) / |slope| (the nearly
    level segments' crossing) plus 1e-15 m; the flags exactly; ``segments_clear`` the same
    but where the gap is within an ulp of -tol. An infinite end is outside, as the walk
    says."""
    rng = np.random.default_rng(950 + seed)
    g = _plateaus(rng)
    a, b = _plateau_segments(rng, g, 1000)
    # and descending segments of random slopes within the low plateau (x < 16 cells)
    m = 6000
    h = g.resolution
    da = np.column_stack(
        [
            g.origin[0] + rng.uniform(2, 14, m) * h,
            g.origin[1] + rng.uniform(2, 62, m) * h,
            0.035 + rng.uniform(0.0, 0.02, m),
        ]
    )
    db = da + np.column_stack(
        [rng.uniform(-1.5, 1.5, m) * h, rng.uniform(-1.5, 1.5, m) * h, -rng.uniform(0, 0.02, m)]
    )
    a, b = np.concatenate([a, da]), np.concatenate([b, db])
    eps = 0.005
    got = segment_gaps(g, a, b, eps)
    walk = _walked(g, a, b, eps, np.full_like(g.levels(), np.nan))
    off = np.ones(a.shape[0], bool)
    for axis in (0, 1):
        f = (b[:, axis] - g.origin[axis]) / h + 0.5
        off &= np.abs(f - np.rint(f)) > 1e-6
    assert (~off).sum() >= 50  # ends on cell lines are there
    # the walk's z at its last point, az + slope * length, rounds below b's own z at times:
    # those cases are there, so the gap's equality below tests that the closed form has it
    length = np.hypot(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        z_end = a[:, 2] + ((b[:, 2] - a[:, 2]) / length) * length
    assert (off & (z_end < np.minimum(a[:, 2], b[:, 2])) & (got.min_gap < 1.0)).sum() >= 3
    assert np.array_equal(got.min_gap[off], walk[0][off])
    assert np.array_equal(got.touch[off, 0], walk[4][off])
    same = got.min_gap == walk[0]  # infinite gaps (no cell) included
    ulp_z = np.spacing(np.maximum(np.abs(a[:, 2]), np.abs(b[:, 2])))  # z's rounding
    with np.errstate(invalid="ignore"):  # inf - inf where both are inf (no cell)
        near = np.abs(np.where(same, 0.0, got.min_gap - walk[0])) <= ulp_z
    assert (same | near).all()
    assert np.array_equal(got.unknown, walk[1]) and np.array_equal(got.outside, walk[2])
    both = got.touch[:, 0] & walk[4]
    slope = np.abs(b[:, 2] - a[:, 2]) / np.maximum(length, 1e-300)
    bound = 4 * np.spacing(0.2) / np.maximum(slope, 1e-300) + 1e-15
    err = np.abs(got.touch_xy - walk[3]).max(axis=(1, 2))
    assert (err[both] <= bound[both]).all()
    assert (err[both] > 1e-13).any()  # the nearly level crossings are there
    tol = 0.002
    clear = segments_clear(g, a, b, eps, tol)
    walked_clear = ~((walk[0] < -tol) | walk[1] | walk[2])
    tie = np.abs(walk[0] + tol) <= np.spacing(tol)
    assert np.array_equal(clear[~tie], walked_clear[~tie])
    # an infinite end: the walk decides, outside the map
    p = np.array([[g.origin[0] + 0.03, g.origin[1] + 0.03, 0.05]])
    q = p.copy()
    q[0, 0] = np.inf
    assert bool(segment_gaps(g, p, q, eps).outside[0])
    assert not bool(segments_clear(g, p, q, eps, tol)[0])


def test_block_level_equals_brute_force() -> None:
    """The compiled block levels equal numpy's and the brute force: level, uneven, unknown
    and past-the-edge blocks, sizes that do and do not divide."""
    rng = np.random.default_rng(8)
    d = np.round(rng.uniform(0.0, 0.1, (37, 50)), 1)
    d[:16, :24] = 0.05
    d[3, 3] = np.nan
    d[20:, 30:] = -np.inf
    for size in (1, 3, 8, 64):
        got = block_level(d, size)
        np.testing.assert_array_equal(got, block_level_numpy(d, size))
        for i in range(got.shape[0]):
            for j in range(got.shape[1]):
                cells = d[i * size : (i + 1) * size, j * size : (j + 1) * size]
                level = cells.shape == (size, size) and bool((cells == cells.flat[0]).all())
                assert (got[i, j] == cells.flat[0]) if level else np.isnan(got[i, j])
    assert np.isfinite(block_level(d, 8)).any()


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


def test_block_max_equals_brute_force() -> None:
    """The compiled block maxima equal the brute force and numpy's padded reshape, with
    unknown cells, infinities, blocks past the edge and sizes that do and do not divide."""
    from shared.contact import block_max_numpy

    rng = np.random.default_rng(7)
    d = rng.uniform(-0.1, 0.1, (37, 50))
    d[rng.random(d.shape) < 0.05] = np.nan
    d[rng.random(d.shape) < 0.01] = -np.inf
    d[5, 7] = np.inf
    for size in (1, 3, 8, 64):
        got = block_max(d, size)
        assert np.array_equal(got, block_max_numpy(d, size))
        assert got.shape == (-(-37 // size), -(-50 // size))
        for i in range(got.shape[0]):
            for j in range(got.shape[1]):
                cells = d[i * size : (i + 1) * size, j * size : (j + 1) * size]
                pad = cells.shape != (size, size)  # past the edge: blocking
                known = np.where(np.isnan(cells), 1.0e3, cells).max()
                want = max(known, 1.0e3) if pad else known
                assert got[i, j] == want


def _roll_inputs(
    rng: np.random.Generator, g: Grid, n: int, on_plane: tuple[float, float, float] | None
) -> tuple[np.ndarray, ...]:
    """Pivots, axes, across vectors and upper limits over grid ``g``; with ``on_plane``
    (c, gx, gy: D = c + gx x + gy y), pivots on the plane and axes in it, so that every cell's
    elevation is zero up to rounding (the pruning's bound is as tight as it gets)."""
    h = g.resolution
    rows, cols = g.d.shape
    # mostly far enough inside for the body to stay on the grid, some near the edges
    x = g.origin[0] + cols * h * np.where(
        rng.random(n) < 0.8, rng.uniform(0.4, 0.6, n), rng.random(n)
    )
    y = g.origin[1] + rows * h * np.where(
        rng.random(n) < 0.8, rng.uniform(0.4, 0.6, n), rng.random(n)
    )
    yaw = rng.uniform(0, 2 * math.pi, n)
    yaw[: n // 4] = rng.choice([0.0, 0.5 * math.pi, math.pi, -0.5 * math.pi], n // 4)
    hx, hy = np.cos(yaw), np.sin(yaw)
    if on_plane is None:
        z = rng.uniform(0.0, 0.12, n)
        pitch = rng.uniform(-0.6, 0.6, n)
        pitch[:5] = 0.0
    else:
        c, gx, gy = on_plane
        z = c + gx * x + gy * y
        z[::3] += rng.choice([0.0, 0.003, 0.01], z[::3].size)
        pitch = -np.arctan(gx * hx + gy * hy)  # nose down when the plane falls ahead
    u = rotation(yaw, pitch, np.zeros(n))[:, :, 0]
    v = np.column_stack([np.sin(yaw), -np.cos(yaw), np.zeros(n)])  # toward the right side
    v[::2] *= -1.0
    up = rng.uniform(0.3, 0.9, n)
    up[::5] = 0.0  # blocked already at a level body
    return np.column_stack([x, y, z]), u, v, up


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("block", [1, 3, 8])
def test_roll_kernel_pruning_equals_numpy(seed: int, block: int) -> None:
    """The block pruning on terrains where it is tight: flat and planar ground with the
    body resting on it (every cell's elevation ties up to rounding), terraces (exact ties)
    and random bumps, at block sizes that do and do not divide the grid."""
    rng = np.random.default_rng(120 + seed)
    h = 0.003
    rows, cols = 150, 170
    yy, xx = np.mgrid[0:rows, 0:cols] * h
    kind = seed % 3
    plane = None
    if kind == 0:  # flat or planar
        plane = (0.02, float(rng.choice([0.0, 0.2])), float(rng.choice([0.0, -0.1])))
        d = plane[0] + plane[1] * xx + plane[2] * yy
    elif kind == 1:  # terraces: exact ties between many cells
        d = np.floor(xx / 0.05) * 0.005 + np.floor(yy / 0.07) * 0.003
    else:
        d = rng.uniform(0.0, 0.03, (rows, cols))
    d[:12, :12][rng.random((12, 12)) < 0.3] = np.nan  # unknown cells in one corner only
    g = Grid(d, h, (0.0, 0.0))
    p, u, v, up = (np.ascontiguousarray(a) for a in _roll_inputs(rng, g, 80, plane))
    ref = roll_first_contact_numpy(g, p, u, v, 0.145, 0.12, up, 2 * h)
    got = roll_first_contact(g, p, u, v, 0.145, 0.12, up, 2 * h, block=block)
    # bit for bit what the kernel gives when it visits every cell, and as close to the numpy
    # reference as the plain scan always was
    every = np.empty(p.shape[0])
    roll_first_contact_kernel(
        *_grid_args(g),
        g.blocks(block),
        block,
        False,
        p,
        u,
        v,
        0.145,
        0.12,
        up,
        2 * h,
        every,
    )
    assert np.array_equal(every, got)
    _same(ref, got, 1e-9)
    assert np.isfinite(ref).any() and np.isposinf(ref).any()
    # the pruning is at work here: block maxima too low by 1 cm change results
    low = np.empty(p.shape[0])
    roll_first_contact_kernel(
        *_grid_args(g), g.blocks(block) - 0.01, block, True, p, u, v, 0.145, 0.12, up, 2 * h, low
    )
    assert not np.array_equal(low, got)


@pytest.mark.parametrize("seed", range(4))
def test_roll_kernel_skips_equal_every_cell_at_the_sweeps_edges(seed: int) -> None:
    """The cell and block skips (outside the swept solid, below the maximum) where they
    are tight: ground just around the swept cylinder's lowest reach below the axis (a body
    over a drop-off, the maximum near -90 deg), steep axes (the along slab decides) and
    columns that rise through it; bit for bit what visiting every cell gives."""
    rng = np.random.default_rng(900 + seed)
    h, width, length = 0.003, 0.12, 0.145
    rows, cols = 160, 160
    d = np.full((rows, cols), 0.0)
    d += rng.choice([0.0, 0.003], (rows, cols)) * (seed % 2)
    posts = rng.random((rows, cols)) < 0.0005
    d[posts] = rng.uniform(0.0, 0.05, posts.sum())  # a few posts
    g = Grid(d, h, (0.0, 0.0))
    n = 300
    x = rng.uniform(0.2, 0.28, n)
    y = rng.uniform(0.2, 0.28, n)
    # the axis from just above the ground to just past the cylinder's reach above it, half
    # of them where the ground grazes the cylinder's bottom (its lowest counted point,
    # vt = eps, is sqrt(width^2 - eps^2) below the axis)
    z = rng.uniform(0.0, width + 0.01, n)
    z[: n // 2] = math.sqrt(width**2 - (2 * h) ** 2) + rng.uniform(-1e-3, 1e-3, n // 2)
    yaw = rng.uniform(0, 2 * math.pi, n)
    pitch = rng.uniform(-1.2, 1.2, n)
    pitch[::4] = 0.0
    u = rotation(yaw, pitch, np.zeros(n))[:, :, 0]
    v = np.column_stack([np.sin(yaw), -np.cos(yaw), np.zeros(n)])
    v[::2] *= -1.0
    up = rng.uniform(0.3, 1.2, n)
    p = np.ascontiguousarray(np.column_stack([x, y, z]))
    u, v = np.ascontiguousarray(u), np.ascontiguousarray(v)
    out = {}
    for prune in (True, False):
        out[prune] = np.empty(n)
        roll_first_contact_kernel(
            *_grid_args(g), g.blocks(8), 8, prune, p, u, v, length, width, up, 2 * h, out[prune]
        )
    assert np.array_equal(out[True], out[False])
    assert np.isfinite(out[False]).sum() > n // 2
    assert (out[False] < -1.0).any()  # maxima near the cylinder's lowest reach


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("block", [1, 3, 8])
def test_tilted_kernel_pruning_equals_numpy(seed: int, block: int) -> None:
    """The block pruning of the flipper contact where it is tight: flippers of a body resting
    on flat or planar ground (the cells ahead tie up to rounding or exactly), on terraces and
    on random bumps, front and rear, level and rolled, at several block sizes."""
    rng = np.random.default_rng(200 + seed)
    h = 0.003
    rows, cols = 120, 130
    yy, xx = np.mgrid[0:rows, 0:cols] * h
    kind = seed % 3
    if kind == 0:
        gx = float(rng.choice([0.0, 0.25]))
        d = 0.02 + gx * xx
    elif kind == 1:
        d = np.floor(xx / 0.04) * 0.01 + np.floor(yy / 0.09) * 0.004
    else:
        d = rng.uniform(0.0, 0.04, (rows, cols))
    d[:10, :10][rng.random((10, 10)) < 0.3] = np.nan  # unknown cells in one corner only
    g = Grid(d, h, (0.0, 0.0))
    n = 120
    frac = np.where(rng.random((n, 2)) < 0.85, rng.uniform(0.3, 0.7, (n, 2)), rng.random((n, 2)))
    x, y = frac[:, 0] * cols * h, frac[:, 1] * rows * h
    yaw = rng.uniform(0, 2 * math.pi, n)
    yaw[: n // 3] = rng.choice([0.0, 0.5 * math.pi, math.pi], n // 3)
    slope = 0.25 if kind == 0 else 0.0
    pitch = -np.arctan(slope * np.cos(yaw))  # along the ground when it is planar
    pitch[n // 2 :] += rng.uniform(-0.4, 0.4, n - n // 2)
    roll = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(-0.5, 0.5, n))
    i = np.clip(np.rint(y / h).astype(int), 0, rows - 1)
    j = np.clip(np.rint(x / h).astype(int), 0, cols - 1)
    z = np.nan_to_num(d[i, j], nan=0.05) + np.where(rng.random(n) < 0.6, 0.0, 0.01)
    r = rotation(yaw, pitch, roll)
    sign = np.where(rng.random(n) < 0.5, 1.0, -1.0)[:, None]  # front or rear flipper
    p = np.column_stack([x, y, z])
    e1 = np.ascontiguousarray(sign * r[:, :, 0])
    e2 = np.ascontiguousarray(r[:, :, 2])
    lo = np.full(n, math.radians(-90))
    hi = np.full(n, math.radians(56))
    hi[::4] = rng.uniform(0.2, 1.2, n // 4)
    ref = tilted_first_contact_numpy(g, p, e1, e2, 0.135, lo, hi)
    got = tilted_first_contact(g, p, e1, e2, 0.135, lo, hi, block=block)
    every = np.empty(n)
    tilted_first_contact_kernel(
        *_grid_args(g), g.blocks(block), block, False, p, e1, e2, 0.135, lo, hi, every
    )
    assert np.array_equal(every, got)
    _same(ref, got, 1e-9)
    assert np.isfinite(ref).sum() > n // 4
    # the pruning is at work here: block maxima too low by 1 cm change results
    low = np.empty(n)
    tilted_first_contact_kernel(
        *_grid_args(g), g.blocks(block) - 0.01, block, True, p, e1, e2, 0.135, lo, hi, low
    )
    assert not np.array_equal(low, got)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("block", [1, 3, 8])
def test_segments_clear_equals_segment_gaps(seed: int, block: int) -> None:
    """``segments_clear`` against ``segment_gaps``' min_gap >= -tol with no unknown or outside
    cell, and bit for bit against the kernel evaluating every segment: random terrains with
    holes and edges, and flat ground with segments exactly at, just above and just below the
    clearance tolerance (where the pruning's bound is tight)."""
    rng = np.random.default_rng(600 + seed)
    tol, eps = 0.002, 0.005
    if seed % 2:
        g = _grid(rng, stepped=seed % 3 == 0)
    else:
        g = Grid(np.full((60, 70), 0.03), 0.003, (0.0, 0.0))
        g.d[:5, :5] = np.nan
    h = g.resolution
    n = 600
    a = _points_over(rng, g, n, 0.02, 0.12)
    b = a + np.column_stack(
        [rng.normal(0, 0.08, n), rng.normal(0, 0.08, n), rng.normal(0, 0.03, n)]
    )
    b[:30, :2] = a[:30, :2]  # vertical segments
    b[30:90, 1] = a[30:90, 1]  # along x, as the tracks of a body heading along x
    # ends on a cell boundary: the cell behind the end counts (its closed square holds it)
    a[400:500, 0] = g.origin[0] + (np.rint((a[400:500, 0] - g.origin[0]) / h) + 0.5) * h
    b[450:550, 1] = g.origin[1] + (np.rint((b[450:550, 1] - g.origin[1]) / h) - 0.5) * h
    # steep descents over several blocks, from clear for certain into the ground: the cell
    # that holds the end of a clear run is where the walk picks up again
    steep = slice(550, 600)
    b[steep, :2] = a[steep, :2] + rng.uniform(2.0, 4.0, (50, 1)) * block * h * np.array([1.0, 0.3])
    b[steep, 2] = a[steep, 2] - rng.uniform(0.05, 0.15, 50)
    if seed % 2 == 0:  # level segments at the tolerance
        level = 0.03 - tol + rng.choice([0.0, 1e-12, -1e-12, 1e-9, 2e-9, -1e-9], n)
        a[90:400, 2] = level[90:400]
        b[90:400, 2] = level[90:400]
    sg = segment_gaps(g, a, b, eps)
    ref = ~((sg.min_gap < -tol) | sg.unknown | sg.outside)
    got = segments_clear(g, a, b, eps, tol, block=block)
    every = np.empty(n, bool)
    segments_clear_kernel(
        *_grid_args(g),
        g.blocks(block),
        g.levels(block),
        block,
        False,
        _points(a),
        _points(b),
        eps,
        tol,
        every,
    )
    assert np.array_equal(ref, got)
    assert np.array_equal(every, got)
    assert got.any() and not got.all()
    if seed % 2:
        return  # holes almost everywhere: segments are rarely clear, by bound or exactly
    # on the flat ground the pruning is at work: block maxima too low by 1 cm clear some that
    # are not
    low = np.empty(n, bool)
    segments_clear_kernel(
        *_grid_args(g),
        g.blocks(block) - 0.01,
        g.levels(block),
        block,
        True,
        _points(a),
        _points(b),
        eps,
        tol,
        low,
    )
    assert not np.array_equal(low, got)


@pytest.mark.parametrize("block", [1, 3, 8])
def test_segments_clear_walk_resumes_where_the_whole_walk_is(block: int) -> None:
    """The clearance verdict's walk passes over the cells of pieces clear for certain and
    resumes in the cell that holds the end of their run (partly in a piece that is not):
    bit for bit the verdict of walking every cell, on quantised bumps (many pieces of each
    kind, steep segments whose z leaves a piece's bound within one cell), heights chosen
    off the tolerance's ties."""
    rng = np.random.default_rng(1400 + block)
    h = 0.005
    d = np.round(rng.uniform(0.0, 0.1, (60, 70)) / 0.05) * 0.05
    g = Grid(d, h, (0.0, 0.0))
    n = 4000
    a = np.column_stack(
        [rng.uniform(0.0, 70 * h, n), rng.uniform(0.0, 60 * h, n), rng.uniform(0.0, 0.2, n)]
    )
    length = rng.uniform(0.5, 8.0, n) * block * h
    ang = rng.uniform(-np.pi, np.pi, n)
    ang[::4] = rng.choice([0.0, 0.5 * np.pi, np.pi], n // 4)
    b = a + np.column_stack(
        [length * np.cos(ang), length * np.sin(ang), rng.uniform(-0.3, 0.1, n) * length / h * 0.01]
    )
    got, every = np.empty(n, bool), np.empty(n, bool)
    for prune, out in ((True, got), (False, every)):
        segments_clear_kernel(
            *_grid_args(g), g.blocks(block), g.levels(block), block, prune,
            _points(a), _points(b), 0.005, 0.002, out,
        )  # fmt: skip
    assert np.array_equal(got, every)
    assert 0.1 < got.mean() < 0.9


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("slots", [0, 1, 8])
def test_vertical_first_contact_equals_numpy_bit_for_bit(
    seed: int, slots: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``vertical_first_contact`` (the compiled walk, numpy's arctan2 and arccos on its kept
    candidates) against ``vertical_first_contact_numpy`` exactly: random and stepped terrains
    with holes, map edges, axis-aligned planes, pivots on cell boundaries, above everything
    and below the ground. With fewer slots the kernel drops and overflows candidates (0
    slots: every pivot with a candidate goes to the reference), the answers must not
    change."""
    import shared.contact_kernels as ck

    monkeypatch.setattr(ck, "VERTICAL_SLOTS", slots)
    rng = np.random.default_rng(900 + seed)
    g = _grid(rng, stepped=seed % 2 == 0)
    h = g.resolution
    n = 300
    p = _points_over(rng, g, n, 0.02, 0.15)
    ang = rng.uniform(0, 2 * math.pi, n)
    ang[:40] = rng.choice([0.0, 0.5 * math.pi, math.pi, -0.5 * math.pi], 40)  # along the grid
    d = np.column_stack([np.cos(ang), np.sin(ang)])
    cells = np.rint((p[40:80, 0] - g.origin[0]) / h)
    p[40:80, 0] = g.origin[0] + (cells + 0.5) * h  # on a cell boundary
    p[80:100, 2] = 1.0  # above everything within reach: nothing constrains
    p[100:120, 2] = -0.2  # below the ground: the whole reach blocked
    for length in (0.135, 0.145, 0.28):
        ref = vertical_first_contact_numpy(g, p, d, length, h)
        got = vertical_first_contact(g, p, d, length, h)
        assert np.array_equal(ref, got)
        one = vertical_first_contact(g, p, d[7], length, h)  # one direction for all
        assert np.array_equal(vertical_first_contact_numpy(g, p, d[7], length, h), one)
        assert np.unique(got).size > 50  # not one answer for all
    clean = Grid(np.zeros((200, 200)), h, (0.0, 0.0))
    mid = np.column_stack([np.full(20, 100 * h), np.full(20, 100 * h), p[80:100, 2]])
    high = vertical_first_contact(clean, mid, d[80:100], 0.135, h)
    assert (high == -np.inf).all()  # nothing within reach


def test_vertical_candidates_kernel_keeps_the_largest() -> None:
    """On flat ground below the pivot every cell of the reach is a candidate: with one slot
    the kernel keeps only the largest (the last cell before the rim), and the answer still
    equals the reference's."""
    g = Grid(np.zeros((40, 80)), 0.005, (0.0, 0.0))
    p = np.array([[0.05, 0.1, 0.05]])
    d = np.array([[1.0, 0.0]])
    kind = np.empty((1, 1), np.int8)
    ys, xs = np.empty((1, 1)), np.empty((1, 1))
    overflow = np.empty(1, bool)
    n_lines = int(np.ceil(0.135 / 0.005)) + 2
    vertical_candidates_kernel(
        *_grid_args(g),
        _points(p),
        d.copy(),
        0.005,
        np.full(1, 0.135),
        n_lines,
        kind,
        ys,
        xs,
        overflow,
    )
    assert not overflow[0] and kind[0, 0] == 1
    want = vertical_first_contact_numpy(g, p, d, 0.135, 0.005)[0]
    assert math.atan2(ys[0, 0], xs[0, 0]) == pytest.approx(want, abs=1e-15)
    assert want > -math.pi / 2 and want < 0


def test_vertical_candidates_kernel_level_ground_is_one_candidate() -> None:
    """A pivot on level ground: every cell gives the angle 0 (arctan2(0, t)), kept once, so
    two slots never overflow, and the answer is the reference's 0."""
    g = Grid(np.full((40, 80), 0.02), 0.005, (0.0, 0.0))
    p = _points(np.array([[0.05, 0.1, 0.02], [0.0525, 0.0525, 0.02]]))
    d = np.array([[1.0, 0.0], [math.sqrt(0.5), math.sqrt(0.5)]])
    kind = np.empty((2, 2), np.int8)
    ys, xs = np.empty((2, 2)), np.empty((2, 2))
    overflow = np.empty(2, bool)
    n_lines = int(np.ceil(0.135 / 0.005)) + 2
    vertical_candidates_kernel(
        *_grid_args(g), p, d, 0.005, np.full(2, 0.135), n_lines, kind, ys, xs, overflow
    )
    assert not overflow.any()
    assert (kind[:, 0] == 3).all() and (kind[:, 1] == 0).all()
    ref = vertical_first_contact_numpy(g, p, d, 0.135, 0.005)
    assert np.array_equal(ref, np.zeros(2))
    assert np.array_equal(vertical_first_contact(g, p, d, 0.135, 0.005), ref)


def test_owned_copies_are_fresh_c_contiguous_float64() -> None:
    """The kernels' input copies: broadcast or not, from views, transposes and integers, a
    fresh writable C-contiguous float64 array of the broadcast values."""
    from shared.contact import _owned

    base = np.arange(12.0).reshape(3, 4)
    for x, shape in (
        (base.T, (4, 3)),  # same shape, not C-contiguous
        (base[:, 1], (3,)),  # a strided view
        (np.arange(3), (3,)),  # integers
        (base[0], (5, 4)),  # broadcast rows
        (2.5, (4,)),  # a scalar
    ):
        got = _owned(x, shape)
        assert got.shape == shape and got.dtype == np.float64
        assert got.flags.c_contiguous and got.flags.writeable and got.flags.owndata
        assert np.array_equal(got, np.broadcast_to(np.asarray(x, np.float64), shape))
        got[...] = -1.0
    assert np.array_equal(base, np.arange(12.0).reshape(3, 4))  # inputs untouched


@pytest.mark.parametrize("seed", range(3))
def test_below_angle_is_certain(seed: int) -> None:
    """The roll kernel's skip test: whenever it says atan2(y, x) is below an angle (given by
    its tangent, as the kernel keeps it), the C library's and numpy's atan2 agree that it is
    not above; checked on near ties (y / x within a few margins of the tangent), zeros of
    either sign and angles up to the largest the kernel skips at."""
    from shared.contact_kernels import _ROLL_SKIP_MAX, _ROLL_SKIP_REL, _below_angle

    rng = np.random.default_rng(210 + seed)
    n = 20000
    best = rng.uniform(-_ROLL_SKIP_MAX, _ROLL_SKIP_MAX, n)
    best[: n // 10] = rng.choice([0.0, -0.0, 1e-17, -1e-17], n // 10)
    x = rng.uniform(1e-3, 0.2, n)
    tan_best = np.tan(best)
    rel = rng.uniform(-5.0, 5.0, n) * _ROLL_SKIP_REL
    y = x * tan_best * (1.0 + rel) + rng.choice([0.0, 1e-300, -1e-300], n)
    y[::7] = rng.choice([0.0, -0.0], y[::7].size)
    skipped = 0
    for yi, xi, ti, bi in zip(y, x, tan_best, best, strict=True):
        if _below_angle(yi, xi, ti):
            skipped += 1
            assert math.atan2(yi, xi) <= bi and float(np.arctan2(yi, xi)) <= bi
    assert 0.2 * n < skipped < 0.8 * n
    assert not _below_angle(-1.0, 1.0, math.nan)  # no angle yet: never skipped


def _run_ok_in_child(code: str) -> None:
    """Run ``code`` in a child Python (from the project's root), which must print "ok" and
    end within 300 s: a kernel that hangs or crashes fails the test, not the suite."""
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stdout + out.stderr


def test_tilted_kernel_ends_on_huge_and_infinite_ranges() -> None:
    """Angle ranges far from the flippers' (centred at 200 rad or at 1e17, or unbounded)
    end, and the finite ones agree with the reference: the whole-turn wrap of
    ``_tilted_cell`` leaves such angles to arctan2 (a loop of 2 pi steps would not end on an
    infinite angle). ``tilted_first_contact`` refuses the unbounded range; the kernel itself
    is called with it. In a child process, so that a hang fails the test instead of
    stopping the suite."""
    code = (
        "import numpy as np\n"
        "from shared.contact import Grid, _grid_args, tilted_first_contact\n"
        "from shared.contact import tilted_first_contact_numpy\n"
        "from shared.contact_kernels import tilted_first_contact_kernel\n"
        "g = Grid(np.full((60, 60), 0.02), 0.005, (0.0, 0.0))\n"
        "p = np.array([[0.15, 0.15, 0.02]] * 3)\n"
        "e1 = np.array([[1.0, 0.0, 0.0]] * 3)\n"
        "e2 = np.array([[0.0, 0.0, 1.0]] * 3)\n"
        "lo = np.array([200.0, 1e17, -np.inf])\n"
        "hi = np.array([200.5, 1e17, 0.5])\n"
        "got = tilted_first_contact(g, p[:2], e1[:2], e2[:2], 0.135, lo[:2], hi[:2])\n"
        "ref = tilted_first_contact_numpy(g, p[:1], e1[:1], e2[:1], 0.135, lo[:1], hi[:1])\n"
        "assert abs(got[0] - ref[0]) <= 1e-9 or got[0] == ref[0], (got, ref)\n"
        "try:\n"
        "    tilted_first_contact(g, p, e1, e2, 0.135, lo, hi)\n"
        "    raise SystemExit('an unbounded range was accepted')\n"
        "except ValueError:\n"
        "    pass\n"
        "out = np.empty(3)\n"
        "tilted_first_contact_kernel(*_grid_args(g), g.blocks(8), 8, True, p, e1, e2, 0.135,"
        " lo, hi, out)\n"
        "print('ok')\n"
    )
    _run_ok_in_child(code)


def test_tilted_first_contact_refuses_ranges_of_half_a_turn_or_more() -> None:
    """A range of half a turn or more (or reversed, or NaN) is a ValueError; one just under
    half a turn is searched."""
    g = Grid(np.full((20, 20), 0.02), 0.005, (0.0, 0.0))
    p = np.array([[0.05, 0.05, 0.02]])
    e1, e2 = np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]])
    for lo, hi in ((-2.0, 2.0), (-1.5, -1.5 + np.pi), (0.5, 0.4), (np.nan, 0.0)):
        with pytest.raises(ValueError, match="upper - lower"):
            tilted_first_contact(g, p, e1, e2, 0.135, np.array([lo]), np.array([hi]))
    got = tilted_first_contact(g, p, e1, e2, 0.135, np.array([-1.5]), np.array([1.5]))
    ref = tilted_first_contact_numpy(g, p, e1, e2, 0.135, np.array([-1.5]), np.array([1.5]))
    _same(ref, got, 1e-9)


def test_segments_with_ends_far_off_the_map_or_not_finite_end_and_leave_it() -> None:
    """Segments with an end not finite (NaN or infinite x, y or z), or far outside the map
    (1e30 m, 1e20 m, 3e9 m: their cell walks would take ~length / h steps or never end),
    end: ``segment_gaps`` says they leave the map (outside, nothing measured: min_gap NaN,
    no touching point) and ``segments_clear`` that they are not clear; a segment a few
    metres off the map is still walked, as the reference walks it. In a child process, so
    that a hang fails the test instead of stopping the suite."""
    code = (
        "import numpy as np\n"
        "from shared.contact import Grid, segment_gaps, segment_gaps_numpy, segments_clear\n"
        "g = Grid(np.zeros((200, 500)), 0.005, (-0.5, -0.5))\n"
        "o = [0.2, 0.0, 0.3]\n"
        "far = [[1e30, 0, 0], [-1e30, 0, 0], [0.2, 1e20, 0.1], [3e9, 3e9, 0.1], [np.inf, 0, 0],\n"
        "       [np.nan, 0, 0], [0.2, 0, np.nan], [0.2, 0, np.inf], [0.2, 0, -np.inf]]\n"
        "a = np.array([o] * len(far) + far)\n"
        "b = np.array(far + far)\n"
        "sg = segment_gaps(g, a, b, 0.005)\n"
        "assert sg.outside.all() and np.isnan(sg.min_gap).all() and not sg.touch.any(), sg\n"
        "assert not segments_clear(g, a, b, 0.005, 0.002).any()\n"
        "near_a, near_b = np.array([o]), np.array([[4.0, 0.0, 0.3]])\n"
        "got = segment_gaps(g, near_a, near_b, 0.005)\n"
        "ref = segment_gaps_numpy(g, near_a, near_b, 0.005)\n"
        "assert got.outside[0] and ref.outside[0]\n"
        "assert abs(got.min_gap[0] - ref.min_gap[0]) < 1e-12\n"
        "print('ok')\n"
    )
    _run_ok_in_child(code)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e30])
def test_contact_functions_refuse_pivots_not_finite_or_absurdly_far(bad: float) -> None:
    """A pivot or direction with a NaN, infinite or absurdly large (1e30 m) coordinate is
    a ValueError for the three first-contact functions (the roll kernel crashed the process
    on a NaN pivot; the vertical one answered 1.53 rad)."""
    g = Grid(np.zeros((40, 40)), 0.005, (0.0, 0.0))
    good = np.array([[0.1, 0.1, 0.05]])
    x, y, z = np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]), np.array([[0.0, 0.0, 1.0]])
    for k in range(3):
        p = good.copy()
        p[0, k] = bad
        with pytest.raises(ValueError, match="finite"):
            vertical_first_contact(g, p, np.array([1.0, 0.0]), 0.135, 0.005)
        with pytest.raises(ValueError, match="finite"):
            roll_first_contact(g, p, x, y, 0.145, 0.12, np.array([0.78]), 0.01)
        with pytest.raises(ValueError, match="finite"):
            tilted_first_contact(g, p, x, z, 0.135, np.array([-1.5]), np.array([0.97]))
    tilted = x.copy()
    tilted[0, 1] = bad
    with pytest.raises(ValueError, match="finite"):
        tilted_first_contact(g, good, tilted, z, 0.135, np.array([-1.5]), np.array([0.97]))
    with pytest.raises(ValueError, match="finite"):
        roll_first_contact(g, good, tilted, y, 0.145, 0.12, np.array([0.78]), 0.01)


@pytest.mark.parametrize("seed", range(4))
def test_cost_terms_equal_numpy_bit_for_bit(seed: int) -> None:
    """The cost's squared height differences along the base's middle line, compiled,
    against the numpy form exactly: random and stepped terrains with holes, lines leaving
    the map, points on cell boundaries, non-finite and absurdly far points (outside)."""
    rng = np.random.default_rng(1300 + seed)
    g = _grid(rng, stepped=seed % 2 == 0)
    h = g.resolution
    n = 400
    o = _points_over(rng, g, n, 0.05, 0.1)
    yaw, pitch = rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.6, 0.6, n)
    xb = np.column_stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
    o[:40, 0] = g.origin[0] + (np.rint((o[:40, 0] - g.origin[0]) / h) + 0.5) * h  # cell lines
    o[40:45, 0] = np.nan
    o[45:50, 1] = np.inf
    o[50:55, 0] = 1e300
    c = np.linspace(0.0, 1.0, 11) * 0.145
    got = cost_terms(g, o, xb, c)
    with np.errstate(invalid="ignore"):
        want = cost_terms_numpy(g, o, xb, c)
    assert np.array_equal(got, want, equal_nan=True)
    assert np.isnan(got).any() and np.isfinite(got).mean() > 0.1
    assert np.isnan(got[40:55]).all()
