"""Tests of shared.inflation: exact hemispherical max-plus dilation (METHOD section 3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from shared import inflation
from shared.elevation import ElevationMap
from shared.inflation import (
    Method,
    inflate,
    inflate_map,
    structuring_element,
    update_inflated,
)

METHODS: tuple[Method, ...] = ("dense", "sparse", "auto")


# --------------------------------------------------------------------------------------------
# reference


def brute_force(h: np.ndarray, res: float, r: float) -> np.ndarray:
    """D(q) = max over cells p with |q - p| <= r of h(p) + sqrt(r^2 - |q - p|^2), written as a
    plain loop over cells and offsets. Cells outside the grid do not exist; a NaN cell within r
    makes the output NaN."""
    n, m = h.shape
    reach = int(r / res) + 1
    offsets = []
    for di in range(-reach, reach + 1):
        for dj in range(-reach, reach + 1):
            d2 = (di * di + dj * dj) * res * res
            if d2 <= r * r * (1 + 1e-9):
                offsets.append((di, dj, math.sqrt(max(r * r - d2, 0.0))))
    out = np.empty((n, m))
    for i in range(n):
        for j in range(m):
            best = -math.inf
            unknown = False
            for di, dj, c in offsets:
                p, q = i + di, j + dj
                if 0 <= p < n and 0 <= q < m:
                    v = h[p, q]
                    if math.isnan(v):
                        unknown = True
                    elif v + c > best:
                        best = v + c
            out[i, j] = math.nan if unknown else best
    return out


def make_map(kind: str, shape: tuple[int, int], seed: int) -> np.ndarray:
    """Seeded test maps: 'blocks' (piecewise constant), 'steps', 'noisy', 'blocks+noise', and
    'fine': small steps of the order of r - sqrt(r^2 - res^2), where the bounds are tight."""
    rng = np.random.default_rng(seed)
    n, m = shape
    h = np.zeros(shape)
    if kind in ("blocks", "blocks+noise", "noisy"):
        for _ in range(3):
            i0, j0 = rng.integers(0, n), rng.integers(0, m)
            di, dj = rng.integers(2, max(3, n // 2)), rng.integers(2, max(3, m // 2))
            h[i0 : i0 + di, j0 : j0 + dj] = rng.choice([-0.04, 0.02, 0.05, 0.095])
    if kind == "steps":
        h += 0.02 * (np.arange(m)[None, :] // 5) + 0.01 * (np.arange(n)[:, None] // 7)
    if kind == "blocks+noise":
        h += np.where(rng.random(shape) < 0.2, rng.normal(0.0, 0.003, shape), 0.0)
    if kind == "noisy":
        h += rng.normal(0.0, 0.01, shape)
    if kind == "fine":
        for _ in range(8):
            i0, j0 = rng.integers(0, n), rng.integers(0, m)
            di, dj = rng.integers(1, max(2, n // 3)), rng.integers(1, max(2, m // 3))
            h[i0 : i0 + di, j0 : j0 + dj] += rng.integers(1, 5) * 0.0004
    return h


def add_nan(h: np.ndarray, how: str, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed + 1000)
    h = h.copy()
    if how == "few":
        h[rng.random(h.shape) < 0.01] = np.nan
    elif how == "many":  # a rectangle of unknown cells (the mask's segment path) plus a few
        n, m = h.shape
        i0, j0 = rng.integers(0, n - n // 4), rng.integers(0, m - m // 4)
        h[i0 : i0 + n // 4, j0 : j0 + m // 4] = np.nan
        h[rng.random(h.shape) < 0.005] = np.nan
    elif how == "edge":
        h[0, rng.integers(0, h.shape[1])] = np.nan
        h[rng.integers(0, h.shape[0]), -1] = np.nan
    elif how == "corner":
        h[-1, 0] = np.nan
    return h


def assert_same(actual: np.ndarray, expected: np.ndarray) -> None:
    assert actual.shape == expected.shape
    assert actual.dtype == np.float64
    np.testing.assert_array_equal(np.isnan(actual), np.isnan(expected))
    np.testing.assert_allclose(actual, expected, rtol=0.0, atol=1e-12, equal_nan=True)


# --------------------------------------------------------------------------------------------
# structuring element


def test_structuring_element_counts_and_order() -> None:
    di, dj, c = structuring_element(0.003, 0.035)
    assert di.size == dj.size == c.size == 429
    di, dj, c = structuring_element(0.01, 0.035)
    assert c.size == 37
    assert (di[0], dj[0]) == (0, 0) and c[0] == 0.035
    assert np.all(np.diff(c) <= 0.0)
    pts = set(zip(di.tolist(), dj.tolist(), strict=True))
    assert len(pts) == 37
    assert pts == {(-a, b) for a, b in pts} == {(b, a) for a, b in pts}
    np.testing.assert_allclose(c, np.sqrt(0.035**2 - (di**2 + dj**2) * 0.01**2), atol=1e-15)


def test_structuring_element_keeps_exact_boundary_points() -> None:
    di, dj, c = structuring_element(0.01, 0.05)  # (5, 0), (3, 4) lie on the rim
    pts = dict(zip(zip(di.tolist(), dj.tolist(), strict=True), c.tolist(), strict=True))
    assert (5, 0) in pts and (4, 3) in pts and (-3, -4) in pts and (5, 1) not in pts
    assert pts[(5, 0)] == pytest.approx(0.0, abs=1e-9)
    assert c.size == 81
    di, dj, c = structuring_element(0.01, 0.0)
    assert c.tolist() == [0.0]


# --------------------------------------------------------------------------------------------
# inflate == brute force

CASES = [
    # (res, r, shape, kind, nan, seed)
    (0.003, 0.035, (17, 23), "blocks", "none", 0),
    (0.003, 0.035, (17, 23), "noisy", "few", 1),
    (0.003, 0.02, (31, 29), "blocks+noise", "edge", 2),
    (0.005, 0.035, (17, 23), "steps", "many", 3),
    (0.005, 0.02, (40, 37), "blocks", "few", 4),
    (0.01, 0.035, (17, 23), "blocks", "corner", 5),
    (0.01, 0.035, (45, 52), "blocks+noise", "none", 6),
    (0.01, 0.035, (45, 52), "noisy", "many", 7),
    (0.01, 0.035, (38, 41), "steps", "edge", 8),
    (0.02, 0.05, (17, 23), "blocks", "many", 9),
    (0.02, 0.05, (33, 35), "noisy", "none", 10),
    (0.02, 0.035, (5, 4), "blocks+noise", "few", 11),
    (0.003, 0.035, (40, 37), "fine", "none", 14),
    (0.005, 0.035, (36, 33), "fine", "edge", 15),
    (0.01, 0.035, (45, 52), "fine", "few", 16),
    (0.02, 0.05, (40, 45), "fine", "none", 17),
    (0.01, 0.004, (9, 11), "noisy", "few", 12),  # r < res: only the centre
    (0.01, 0.1, (6, 7), "blocks", "none", 13),  # disc larger than the map
]


@pytest.mark.parametrize(("res", "r", "shape", "kind", "nan", "seed"), CASES)
def test_inflate_matches_brute_force(
    res: float, r: float, shape: tuple[int, int], kind: str, nan: str, seed: int
) -> None:
    h = add_nan(make_map(kind, shape, seed), nan, seed)
    expected = brute_force(h, res, r)
    if nan == "none":
        assert not np.isnan(expected).any()
    else:
        assert np.isnan(expected).any()
        if nan == "many":
            assert not np.isnan(expected).all()
    for method in METHODS:
        assert_same(inflate(h, res, r, method=method), expected)


@pytest.mark.parametrize(
    ("res", "r", "seed"), [(0.01, 0.035, 0), (0.005, 0.035, 1), (0.003, 0.02, 2)]
)
def test_near_ties(res: float, r: float, seed: int) -> None:
    # Height differences at and around r - c_k, where every bound of the sparse path (cold
    # tiles, initially active cells, skip radius, dropping) is tight.
    rng = np.random.default_rng(seed)
    _, _, c = structuring_element(res, r)
    gaps = np.unique(c[0] - c)[1:6]
    levels = np.concatenate([gaps + e for e in (-1e-6, -1e-12, 0.0, 1e-12, 1e-6, 2e-5)])
    h = np.zeros((40, 44))
    for _ in range(40):
        i0, j0 = rng.integers(0, 40), rng.integers(0, 44)
        di, dj = rng.integers(1, 8, size=2)
        h[i0 : i0 + di, j0 : j0 + dj] = rng.choice(levels) * rng.choice([1.0, 1.0, 2.0])
    expected = brute_force(h, res, r)
    for method in METHODS:
        assert_same(inflate(h, res, r, method=method), expected)


@pytest.mark.parametrize(("res", "r"), [(0.01, 0.035), (0.003, 0.035)])
@pytest.mark.parametrize("k", [1, 2, 4])
def test_two_levels_near_tie(res: float, r: float, k: int) -> None:
    # A flat map with one block raised by about r - c_k: whole tiles are (nearly) cold.
    _, _, c = structuring_element(res, r)
    gap = np.unique(c[0] - c)[k]
    for eps in (-1e-9, -1e-11, 0.0, 1e-11, 1e-9, 1e-6):
        h = np.zeros((48, 50))
        h[20:31, 17:40] = gap + eps
        expected = brute_force(h, res, r) if res > 0.005 else None
        dense = inflate(h, res, r, method="dense")
        if expected is not None:
            assert_same(dense, expected)
        np.testing.assert_array_equal(inflate(h, res, r, method="sparse"), dense)
        np.testing.assert_array_equal(inflate(h, res, r, method="auto"), dense)


def test_edges_do_not_pad_with_zeros() -> None:
    # Negative terrain: zero padding would raise every cell near the edge to at least c.
    h = np.full((12, 13), -0.2)
    h[5, 6] = -0.1
    expected = brute_force(h, 0.01, 0.035)
    assert expected.max() < 0.0
    for method in METHODS:
        assert_same(inflate(h, 0.01, 0.035, method=method), expected)


def test_reference_is_sensitive() -> None:
    # The comparison can fail: a slightly larger radius or a shifted map is detected.
    h = make_map("blocks", (17, 23), 0)
    expected = brute_force(h, 0.005, 0.035)
    assert not np.allclose(inflate(h, 0.005, 0.0351), expected, atol=1e-12)
    assert not np.allclose(inflate(np.roll(h, 1, axis=1), 0.005, 0.035), expected, atol=1e-12)


def test_nan_blocks_exactly_within_r() -> None:
    h = np.zeros((21, 21))
    h[10, 10] = np.nan
    for method in METHODS:
        out = inflate(h, 0.01, 0.035, method=method)
        di, dj = np.nonzero(np.isnan(out))
        d2 = (di - 10) ** 2 + (dj - 10) ** 2
        assert np.isnan(out).sum() == 37 and d2.max() == 10
        assert np.all(out[~np.isnan(out)] == 0.035)


@pytest.mark.parametrize("kind", ["blocks", "blocks+noise", "noisy", "steps", "fine"])
def test_methods_agree_on_large_maps(kind: str) -> None:
    # Large enough for "auto" to sample rows and for many tiles in the sparse path.
    h = make_map(kind, (300, 280), 21)
    h[40:60, 200:203] = np.nan
    dense = inflate(h, 0.005, 0.035, method="dense")
    np.testing.assert_array_equal(inflate(h, 0.005, 0.035, method="sparse"), dense)
    np.testing.assert_array_equal(inflate(h, 0.005, 0.035), dense)


def test_matches_scipy_grey_dilation() -> None:
    res, r = 0.005, 0.035
    h = make_map("blocks+noise", (70, 90), 3)
    di, dj, c = structuring_element(res, r)
    R = int(np.abs(di).max())
    footprint = np.zeros((2 * R + 1, 2 * R + 1), dtype=bool)
    structure = np.zeros((2 * R + 1, 2 * R + 1))
    footprint[di + R, dj + R] = True
    structure[di + R, dj + R] = c
    expected = ndimage.grey_dilation(
        h, footprint=footprint, structure=structure, mode="constant", cval=-np.inf
    )
    for method in METHODS:
        assert_same(inflate(h, res, r, method=method), expected)


def test_radius_zero_returns_copy() -> None:
    h = add_nan(make_map("noisy", (8, 9), 0), "few", 0)
    h[0, 0] = np.nan
    out = inflate(h, 0.01, 0.0)
    assert out is not h and not np.shares_memory(out, h)
    np.testing.assert_array_equal(out, h)


def test_integer_heights_are_accepted() -> None:
    h = np.zeros((6, 7), dtype=np.int32)
    h[2, 3] = 1
    assert_same(inflate(h, 0.01, 0.02), brute_force(h.astype(float), 0.01, 0.02))


# --------------------------------------------------------------------------------------------
# inflate_map


def test_inflate_map() -> None:
    h = add_nan(make_map("blocks", (30, 40), 2), "edge", 2)
    emap = ElevationMap(h, 0.01, (1.5, -2.0), source="step_20.png")
    out = inflate_map(emap, 0.035)
    assert isinstance(out, ElevationMap)
    assert out.resolution == emap.resolution and out.origin == emap.origin
    assert out.source.startswith("step_20.png") and "inflated" in out.source
    np.testing.assert_array_equal(out.heights, inflate(h, 0.01, 0.035))


# --------------------------------------------------------------------------------------------
# update_inflated


def _check_update(
    old: np.ndarray, new: np.ndarray, res: float, r: float, rows: slice, cols: slice
) -> None:
    inflated = inflate(old, res, r)
    before = inflated.copy()
    rs, cs = update_inflated(new, inflated, res, r, rows, cols)
    np.testing.assert_array_equal(inflated, inflate(new, res, r))
    R = int(r / res)
    n, m = new.shape
    r0, r1, _ = rows.indices(n)
    c0, c1, _ = cols.indices(m)
    assert rs.start >= max(r0 - R, 0) and rs.stop <= min(r1 + R, n)
    assert cs.start >= max(c0 - R, 0) and cs.stop <= min(c1 + R, m)
    outside = np.ones(new.shape, dtype=bool)
    outside[rs, cs] = False
    np.testing.assert_array_equal(inflated[outside], before[outside])


@pytest.mark.parametrize(("res", "r"), [(0.01, 0.035), (0.005, 0.035), (0.003, 0.02)])
def test_update_inflated_random_patches(res: float, r: float) -> None:
    rng = np.random.default_rng(42)
    shape = (60, 70)
    old = add_nan(make_map("blocks+noise", shape, 5), "few", 5)
    for k in range(12):
        ph, pw = int(rng.integers(1, 20)), int(rng.integers(1, 20))
        if k % 4 == 0:  # touching the top-left edge
            i0, j0 = 0, 0
        elif k % 4 == 1:  # touching the bottom-right edge
            i0, j0 = shape[0] - ph, shape[1] - pw
        else:
            i0, j0 = int(rng.integers(0, shape[0] - ph)), int(rng.integers(0, shape[1] - pw))
        rows, cols = slice(i0, i0 + ph), slice(j0, j0 + pw)
        new = old.copy()
        patch = new[rows, cols]
        if k % 3 == 0:  # remove unknown cells
            patch[np.isnan(patch)] = 0.01
        patch += rng.normal(0.0, 0.02, patch.shape)
        if k % 3 == 1:  # introduce unknown cells
            patch[rng.random(patch.shape) < 0.2] = np.nan
        if k % 5 == 4:
            patch[...] = 0.095  # a block
        _check_update(old, new, res, r, rows, cols)
        old = new


def test_update_inflated_sequence_in_place() -> None:
    rng = np.random.default_rng(7)
    h = make_map("noisy", (50, 60), 1)
    inflated = inflate(h, 0.01, 0.035)
    for _ in range(10):
        i0, j0 = rng.integers(0, 45), rng.integers(0, 55)
        h[i0 : i0 + 5, j0 : j0 + 5] = rng.normal(0.0, 0.03, (5, 5))
        if rng.random() < 0.3:
            h[i0, j0] = np.nan
        update_inflated(h, inflated, 0.01, 0.035, slice(i0, i0 + 5), slice(j0, j0 + 5))
    np.testing.assert_array_equal(inflated, inflate(h, 0.01, 0.035))


def test_update_inflated_removes_nan_fully() -> None:
    old = np.zeros((30, 30))
    old[15, 15] = np.nan
    new = old.copy()
    new[15, 15] = 0.02
    _check_update(old, new, 0.01, 0.035, slice(15, 16), slice(15, 16))
    inflated = inflate(old, 0.01, 0.035)
    update_inflated(new, inflated, 0.01, 0.035, slice(15, 16), slice(15, 16))
    assert not np.isnan(inflated).any()


def test_update_inflated_whole_map_and_empty_patch() -> None:
    old = make_map("blocks", (20, 25), 3)
    new = make_map("noisy", (20, 25), 4)
    _check_update(old, new, 0.01, 0.035, slice(None), slice(None))
    inflated = inflate(old, 0.01, 0.035)
    before = inflated.copy()
    rs, cs = update_inflated(old, inflated, 0.01, 0.035, slice(5, 5), slice(0, 10))
    assert rs.stop - rs.start == 0
    np.testing.assert_array_equal(inflated, before)


def test_update_inflated_radius_zero() -> None:
    old = make_map("noisy", (10, 10), 0)
    new = old.copy()
    new[2:4, 3:6] = 1.0
    _check_update(old, new, 0.01, 0.0, slice(2, 4), slice(3, 6))


# --------------------------------------------------------------------------------------------
# bad inputs


@pytest.mark.parametrize(
    ("heights", "res", "r"),
    [
        (np.zeros(5), 0.01, 0.035),
        (np.zeros((2, 3, 4)), 0.01, 0.035),
        (np.zeros((4, 4)), 0.0, 0.035),
        (np.zeros((4, 4)), -0.01, 0.035),
        (np.zeros((4, 4)), math.nan, 0.035),
        (np.zeros((4, 4)), math.inf, 0.035),
        (np.zeros((4, 4)), 0.01, -0.001),
        (np.zeros((4, 4)), 0.01, math.nan),
        (np.zeros((4, 4)), 0.01, math.inf),
        (np.zeros((4, 4)), "a", 0.035),
        (np.array([[0.0, math.inf], [0.0, 0.0]]), 0.01, 0.035),
        (np.array([[0.0, -math.inf], [math.nan, 0.0]]), 0.01, 0.035),
        (np.zeros((4, 4), dtype=complex), 0.01, 0.035),
        (np.array([["a", "b"], ["c", "d"]]), 0.01, 0.035),
    ],
)
def test_inflate_rejects_bad_input(heights: np.ndarray, res: float, r: float) -> None:
    with pytest.raises(ValueError):
        inflate(heights, res, r)


def test_bad_method_and_element_inputs() -> None:
    with pytest.raises(ValueError, match="method"):
        inflate(np.zeros((4, 4)), 0.01, 0.035, method="fast")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="resolution"):
        structuring_element(0.0, 0.035)
    with pytest.raises(ValueError, match="radius"):
        structuring_element(0.01, -1.0)
    # absurd resolutions: a clear refusal, not an overflow's warning or a giant element
    with pytest.raises(ValueError, match="too large"):
        structuring_element(1e200, 0.035)
    with pytest.raises(ValueError, match="at most 2000 cells"):
        structuring_element(1e-200, 0.035)
    with pytest.raises(ValueError, match="at most 2000 cells"):
        structuring_element(0.035 / 2001, 0.035)


def test_update_inflated_rejects_bad_input() -> None:
    h = np.zeros((10, 10))
    good = inflate(h, 0.01, 0.035)
    s = slice(2, 4)
    with pytest.raises(ValueError, match="shape"):
        update_inflated(h, good[:5], 0.01, 0.035, s, s)
    with pytest.raises(ValueError, match="float64"):
        update_inflated(h, good.astype(np.float32), 0.01, 0.035, s, s)
    with pytest.raises(ValueError, match="step"):
        update_inflated(h, good, 0.01, 0.035, slice(0, 6, 2), s)
    with pytest.raises(ValueError, match="slice"):
        update_inflated(h, good, 0.01, 0.035, 3, s)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="radius"):
        update_inflated(h, good, 0.01, -0.1, s, s)
    readonly = good.copy()
    readonly.setflags(write=False)
    with pytest.raises(ValueError, match="writable"):
        update_inflated(h, readonly, 0.01, 0.035, s, s)
    bad = h.copy()
    bad[3, 3] = math.inf
    with pytest.raises(ValueError, match="infinite"):
        update_inflated(bad, good, 0.01, 0.035, s, s)


def test_private_paths_are_exercised() -> None:
    # The NaN mask has a scatter path (few unknown cells) and a segment path (many); the
    # brute-force cases above hit both, which this checks so that a refactor keeps them.
    el = inflation._element(0.005, 0.035)
    few = np.zeros((40, 40), dtype=bool)
    few[3, 4] = True
    many = np.random.default_rng(0).random((40, 40)) < 0.3
    for mask in (few, many):
        padded = np.pad(mask, el.R)
        got = inflation._dilate_mask(padded, el)
        fp = np.zeros((2 * el.R + 1,) * 2, dtype=bool)
        fp[el.di + el.R, el.dj + el.R] = True
        np.testing.assert_array_equal(got, ndimage.binary_dilation(mask, structure=fp))
