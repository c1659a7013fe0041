"""First contact of rotating robot parts with the inflated map (METHOD section 4).

All functions are pure and vectorised over N pivots; heights are sampled by nearest cell
(each cell is a flat-topped square column of side ``resolution``). Unknown (NaN) cells and
cells outside the grid are treated as columns of unbounded height: they block.

Angles are returned as floats per pivot: ``-inf`` when nothing is touched, ``+inf`` when the
part already touches at the top of its range ("contact above the upper limit").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
_BIG = 1.0e3  # metres: height used for unknown / outside cells (a blocking column)
_EDGE = 1.0e-9  # metres: tolerance of boundary comparisons
_ON_EDGE = 1.0e-7  # cells: a point this near a cell boundary lies on it
BLOCK = 8  # cells: side of the blocks whose maxima let the contact kernels skip cells


@dataclass(frozen=True)
class Grid:
    """An inflated map for sampling: ``d`` (rows, cols), rows = y, cols = x. ``d`` must
    not change while the grid is in use (its block maxima are computed once)."""

    d: FloatArray
    resolution: float
    origin: tuple[float, float]
    _blocks: dict[int, FloatArray] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )
    _levels: dict[int, FloatArray] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )
    _args: list[tuple[FloatArray, float, float, float]] = field(
        default_factory=list, init=False, repr=False, compare=False
    )

    def blocks(self, size: int = BLOCK) -> FloatArray:
        """``block_max`` of ``d``, computed on first use for each block size."""
        if size not in self._blocks:
            self._blocks[size] = block_max(self.d, size)
        return self._blocks[size]

    def levels(self, size: int = BLOCK) -> FloatArray:
        """``block_level`` of ``d``, computed on first use for each block size."""
        if size not in self._levels:
            self._levels[size] = block_level(self.d, size)
        return self._levels[size]

    def lookup(self, row: NDArray[np.intp], col: NDArray[np.intp]) -> FloatArray:
        """D at integer cells; +_BIG for unknown or outside cells. Any shape."""
        rows, cols = self.d.shape
        inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
        v = self.d[np.where(inside, row, 0), np.where(inside, col, 0)]
        return np.where(inside & ~np.isnan(v), v, _BIG)

    def at(self, x: FloatArray, y: FloatArray) -> FloatArray:
        """D at world points by nearest cell; NaN where unknown or outside. Any shape."""
        col = np.rint((x - self.origin[0]) / self.resolution).astype(np.intp)
        row = np.rint((y - self.origin[1]) / self.resolution).astype(np.intp)
        rows, cols = self.d.shape
        inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
        v = self.d[np.where(inside, row, 0), np.where(inside, col, 0)]
        return np.where(inside, v, np.nan)

    def inside(self, x: FloatArray, y: FloatArray) -> NDArray[np.bool_]:
        col = np.rint((x - self.origin[0]) / self.resolution)
        row = np.rint((y - self.origin[1]) / self.resolution)
        return (row >= 0) & (row < self.d.shape[0]) & (col >= 0) & (col < self.d.shape[1])


def block_max(d: FloatArray, size: int) -> FloatArray:
    """The highest D of each ``size`` x ``size`` block of cells, (ceil(rows / size),
    ceil(cols / size)): block (i, j) holds the cells [i size, (i + 1) size) x [j size,
    (j + 1) size). Unknown cells count as the blocking height _BIG, as do the cells past the
    grid's edge in the last blocks (as every cell outside the grid does). A compiled loop
    over the cells (``shared.contact_kernels.block_max_kernel``)."""
    from shared.contact_kernels import block_max_kernel

    rows, cols = d.shape
    out = np.empty((-(-rows // size), -(-cols // size)))
    cells = np.ascontiguousarray(d, dtype=np.float64).view()
    cells.flags.writeable = False  # one array type, writable or not: one compilation
    block_max_kernel(cells, int(size), out)
    return out


def block_level(d: FloatArray, size: int) -> FloatArray:
    """The one height of each ``size`` x ``size`` block of cells (as ``block_max``'s blocks)
    whose cells are all known, inside the grid and of exactly that height; NaN for the
    others. A compiled loop (``shared.contact_kernels.block_level_kernel``)."""
    from shared.contact_kernels import block_level_kernel

    rows, cols = d.shape
    out = np.empty((-(-rows // size), -(-cols // size)))
    cells = np.ascontiguousarray(d, dtype=np.float64).view()
    cells.flags.writeable = False
    block_level_kernel(cells, int(size), out)
    return out


def block_level_numpy(d: FloatArray, size: int) -> FloatArray:
    """``block_level`` with numpy: the reference the tests compare against."""
    rows, cols = d.shape
    br, bc = -(-rows // size), -(-cols // size)
    pad = np.full((br * size, bc * size), np.nan)
    pad[:rows, :cols] = d
    blk = pad.reshape(br, size, bc, size)
    first = blk[:, :1, :, :1]
    same = (blk == first).all(axis=(1, 3))
    return np.ascontiguousarray(np.where(same, first[:, 0, :, 0], np.nan), dtype=np.float64)


def block_max_numpy(d: FloatArray, size: int) -> FloatArray:
    """``block_max`` with numpy (a padded copy reshaped into blocks): the reference the tests
    compare against."""
    rows, cols = d.shape
    br, bc = -(-rows // size), -(-cols // size)
    pad = np.full((br * size, bc * size), _BIG)
    pad[:rows, :cols] = np.where(np.isnan(d), _BIG, d)
    out = pad.reshape(br, size, bc, size).max(axis=(1, 3))
    return np.ascontiguousarray(out, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# 4.1: a segment rotating in a vertical plane


def ground_intervals(
    grid: Grid, start: FloatArray, direction: FloatArray, t_lo: FloatArray, t_hi: FloatArray
) -> tuple[FloatArray, FloatArray, NDArray[np.intp], NDArray[np.intp], NDArray[np.bool_]]:
    """Exact traversal of the cells under horizontal rays (nearest-cell squares).

    start: (N, 2) ray origins; direction: (N, 2) unit vectors; the rays span horizontal
    distances [t_lo, t_hi] (N,). Returns t_in, t_out, row, col and valid, each (N, K): the
    parameter interval of every cell crossed (invalid entries have zero length).
    """
    n = start.shape[0]
    h = grid.resolution
    t_lo = np.broadcast_to(np.asarray(t_lo, dtype=np.float64), (n,))
    t_hi = np.broadcast_to(np.asarray(t_hi, dtype=np.float64), (n,))
    k = np.arange(int(np.ceil(float(t_hi.max(initial=0.0)) / h)) + 2)
    ts = [t_lo[:, None], t_hi[:, None]]
    for axis in (0, 1):
        org = grid.origin[axis]
        comp = direction[:, axis]
        pos = start[:, axis]
        safe = np.where(np.abs(comp) < 1e-12, 1.0, comp)
        cell = np.rint((pos - org) / h)
        sgn = np.where(comp >= 0, 1.0, -1.0)
        # boundaries between cells lie at org + (c + 0.5) h; the first one ahead of the origin:
        lines = org + ((cell + 0.5 * sgn)[:, None] + sgn[:, None] * k[None, :]) * h
        t = (lines - pos[:, None]) / safe[:, None]
        ts.append(np.where(np.abs(comp)[:, None] < 1e-12, np.inf, t))
    t = np.sort(np.concatenate(ts, axis=1), axis=1)
    t = np.clip(t, t_lo[:, None], t_hi[:, None])
    t_in, t_out = t[:, :-1], t[:, 1:]
    mid = 0.5 * (t_in + t_out)
    col = np.rint((start[:, 0:1] + mid * direction[:, 0:1] - grid.origin[0]) / h).astype(np.intp)
    row = np.rint((start[:, 1:2] + mid * direction[:, 1:2] - grid.origin[1]) / h).astype(np.intp)
    return t_in, t_out, row, col, t_out > t_in + 1e-12


def vertical_first_contact(
    grid: Grid,
    pivots: FloatArray,
    direction: FloatArray,
    length: float | FloatArray,
    eps_u: float,
) -> FloatArray:
    """The elevation of first contact (see ``vertical_first_contact_numpy``, the vectorised
    reference, for the definition): a compiled walk over each pivot's cells
    (``shared.contact_kernels.vertical_candidates_kernel``) keeps the few cells whose angle
    is within 1e-9 rad of the largest, and numpy's arctan2 / arccos, the reference's own,
    take the largest of those, so the result is the reference's to the last bit. ``length``:
    one for every pivot, or one per pivot (N,)."""
    from shared.contact_kernels import VERTICAL_SLOTS, vertical_candidates_kernel

    p = _points(pivots)
    n = p.shape[0]
    if n == 0:
        return np.zeros(0)
    d = _owned(np.asarray(direction, np.float64).reshape(-1, 2), (n, 2))
    lengths = _owned(np.asarray(length, np.float64).reshape(-1), (n,))
    _check_finite("vertical_first_contact", p, d, lengths)
    n_lines = int(np.ceil(float(lengths.max()) / grid.resolution)) + 2
    kind = np.empty((n, VERTICAL_SLOTS), np.int8)
    ys = np.empty((n, VERTICAL_SLOTS))
    xs = np.empty((n, VERTICAL_SLOTS))
    overflow = np.empty(n, bool)
    vertical_candidates_kernel(
        *_grid_args(grid), p, d, float(eps_u), lengths, n_lines, kind, ys, xs, overflow
    )
    vals = np.full((n, VERTICAL_SLOTS), -np.inf)
    k1, k2 = kind == 1, kind == 2
    vals[k1] = np.arctan2(ys[k1], xs[k1])
    vals[k2] = np.arccos(xs[k2])
    vals[kind == 3] = 0.0
    out = np.asarray(vals.max(axis=1, initial=-np.inf), dtype=np.float64)
    if overflow.any():
        for ln in np.unique(lengths[overflow]):  # the reference takes one length per call
            m = overflow & (lengths == ln)
            out[m] = vertical_first_contact_numpy(grid, p[m], d[m], float(ln), eps_u)
    return out


def vertical_first_contact_numpy(
    grid: Grid, pivots: FloatArray, direction: FloatArray, length: float, eps_u: float
) -> FloatArray:
    """Elevation of first contact of a segment lowered from above in a vertical plane.

    pivots: (N, 3) world points P; direction: (2,) or (N, 2) unit horizontal vector of the
    plane; the segment spans horizontal distances (eps_u, length] from P. Each cell is an
    interval [u_in, u_out] of the ground track (exact ray-grid traversal). Returns (N,)
    gamma* in radians (elevation, > 0 = tip above P), or -inf when no cell constrains.
    """
    p = np.asarray(pivots, dtype=np.float64).reshape(-1, 3)
    n = p.shape[0]
    d = np.broadcast_to(np.asarray(direction, dtype=np.float64), (n, 2))
    t_in, t_out, row, col, valid = ground_intervals(
        grid, p[:, :2], d, np.full(n, eps_u), np.full(n, length)
    )
    delta = grid.lookup(row, col) - p[:, 2:3]
    ll = length * length
    reach = t_in * t_in + delta * delta <= ll
    up = delta >= 0
    g_up = np.where(reach, np.arctan2(delta, t_in), np.arccos(np.clip(t_in / length, -1, 1)))
    u_star = np.minimum(t_out, np.sqrt(np.maximum(ll - delta * delta, 0.0)))
    g_down = np.where(reach, np.arctan2(delta, u_star), -np.inf)
    gamma = np.where(up, g_up, g_down)
    gamma = np.where(valid, gamma, -np.inf)
    return np.asarray(gamma.max(axis=1), dtype=np.float64)


@dataclass(frozen=True)
class SegmentGaps:
    """Exact z - D along segments over nearest-cell terrain, per segment (N,), and the first
    and last touching points (N, 2, 2) with their mask (N, 2)."""

    min_gap: FloatArray
    unknown: NDArray[np.bool_]
    outside: NDArray[np.bool_]
    touch_xy: FloatArray
    touch: NDArray[np.bool_]


def _closed_cell_max(
    grid: Grid, xy: FloatArray
) -> tuple[FloatArray, NDArray[np.bool_], NDArray[np.bool_]]:
    """Highest D over the cells whose closed squares hold each point (..., 2): one cell, or
    two or four on a boundary (within _ON_EDGE cells). Also whether any is unknown / outside."""
    h = grid.resolution
    v = np.stack([(xy[..., 1] - grid.origin[1]) / h, (xy[..., 0] - grid.origin[0]) / h], -1)
    lo = np.rint(v - _ON_EDGE).astype(np.intp)
    hi = np.rint(v + _ON_EDGE).astype(np.intp)
    rows, cols = grid.d.shape
    best = np.full(xy.shape[:-1], -np.inf)
    unknown = np.zeros(xy.shape[:-1], bool)
    outside = np.zeros(xy.shape[:-1], bool)
    for r in (lo[..., 0], hi[..., 0]):
        for c in (lo[..., 1], hi[..., 1]):
            inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
            d = grid.d[np.where(inside, r, 0), np.where(inside, c, 0)]
            outside |= ~inside
            unknown |= inside & np.isnan(d)
            best = np.where(inside & ~np.isnan(d), np.maximum(best, d), best)
    return best, unknown, outside


def segment_gaps(
    grid: Grid, a: FloatArray, b: FloatArray, eps: float, block: int = BLOCK
) -> SegmentGaps:
    """Minimum of z - D over whole segments a -> b (N, 3), exactly (see ``segment_gaps_numpy``,
    the vectorised reference); a compiled loop over each segment's cells, or, where every
    ``block`` x ``block`` block under a segment is level (``Grid.levels``), its closed form."""
    from shared.contact_kernels import segment_gaps_kernel

    a, b = _points(a), _points(b)
    n = a.shape[0]
    min_gap = np.empty(n)
    unknown = np.empty(n, bool)
    outside = np.empty(n, bool)
    touch_xy = np.empty((n, 2, 2))
    touch = np.empty(n, bool)
    segment_gaps_kernel(
        *_grid_args(grid),
        grid.levels(block),
        int(block),
        True,
        a,
        b,
        float(eps),
        min_gap,
        unknown,
        outside,
        touch_xy,
        touch,
    )
    return SegmentGaps(min_gap, unknown, outside, touch_xy, np.stack([touch, touch], axis=1))


def cost_terms(grid: Grid, o: FloatArray, xb: FloatArray, c: FloatArray) -> FloatArray:
    """(D - z)^2 (N, T) at the points o + c[t] xb (o, xb (N, 3), c (T,)), D at the nearest
    cell (``Grid.at``; NaN where unknown or outside): a compiled loop
    (``shared.contact_kernels.cost_terms_kernel``), to the bit ``cost_terms_numpy``."""
    from shared.contact_kernels import cost_terms_kernel

    o_, xb_ = _points(o), _points(xb)
    cc = np.ascontiguousarray(c, np.float64).reshape(-1)
    out = np.empty((o_.shape[0], cc.size))
    cost_terms_kernel(*_grid_args(grid), o_, xb_, cc, out)
    return out


def cost_terms_numpy(grid: Grid, o: FloatArray, xb: FloatArray, c: FloatArray) -> FloatArray:
    """``cost_terms`` with numpy's broadcasting: the reference."""
    line = o[:, None, :] + c[None, :, None] * xb[:, None, :]
    return np.asarray((grid.at(line[..., 0], line[..., 1]) - line[..., 2]) ** 2)


def segments_clear(
    grid: Grid, a: FloatArray, b: FloatArray, eps: float, tol: float, block: int = BLOCK
) -> NDArray[np.bool_]:
    """Whether each segment a -> b (N, 3) is clear of the terrain and the map's holes:
    ``segment_gaps``'s min_gap >= -tol and no unknown or outside cell (N,). Segments that
    are clear by a margin over the ``block`` x ``block`` block maxima are not traversed."""
    from shared.contact_kernels import segments_clear_kernel

    a, b = _points(a), _points(b)
    ok = np.empty(a.shape[0], bool)
    segments_clear_kernel(
        *_grid_args(grid),
        grid.blocks(block),
        grid.levels(block),
        int(block),
        True,
        a,
        b,
        float(eps),
        float(tol),
        ok,
    )
    return ok


def sweep_verdicts(
    grid: Grid,
    a: FloatArray,
    b: FloatArray,
    per: int,
    n_base: int,
    owner: NDArray[np.intp],
    base_of: NDArray[np.intp],
    n: int,
    eps: float,
    tol: float,
    block: int = BLOCK,
) -> NDArray[np.bool_]:
    """Which of n transitions sweep clean (n,): their samples s (``owner[s]`` their
    transition) each have ``per`` segments a -> b (S * per, 3), the base's ``n_base`` first,
    ``base_of[s]`` the sample with the same base (to the bit); a transition is clean when
    every segment of its samples is clear (``segments_clear``'s verdict). A compiled loop
    (``shared.contact_kernels.sweep_verdicts_kernel``) that checks each distinct base once
    and stops at a transition's first segment that is not clear."""
    from shared.contact_kernels import sweep_verdicts_kernel

    bad = np.zeros(n, bool)
    sweep_verdicts_kernel(
        *_grid_args(grid),
        grid.blocks(block),
        grid.levels(block),
        int(block),
        np.ascontiguousarray(a, np.float64),  # no copy: they may be long, and are only read
        np.ascontiguousarray(b, np.float64),
        int(per),
        int(n_base),
        np.ascontiguousarray(owner, np.intp),
        np.ascontiguousarray(base_of, np.intp),
        float(eps),
        float(tol),
        bad,
    )
    return ~bad


def _grid_args(grid: Grid) -> tuple[FloatArray, float, float, float]:
    """The kernels' first four arguments: the heights as a read-only C-contiguous float64
    view (a copy only when not already so: always the same array type, so each kernel is
    compiled once), the resolution and the origin."""
    if not grid._args:  # once per grid: its heights do not change
        d = np.ascontiguousarray(grid.d, dtype=np.float64).view()
        d.flags.writeable = False
        grid._args.append((d, float(grid.resolution), float(grid.origin[0]), float(grid.origin[1])))
    return grid._args[0]


def _owned(x: FloatArray, shape: tuple[int, ...]) -> FloatArray:
    """A fresh writable C-contiguous float64 copy of ``x`` broadcast to ``shape``: the
    kernels' per-element inputs, always of one array type."""
    a = np.asarray(x, np.float64)
    if a.shape == shape:  # nothing to broadcast (the common case): a plain copy
        return np.array(a, order="C", copy=True)
    return np.array(np.broadcast_to(a, shape), order="C", copy=True)


def _points(x: FloatArray) -> FloatArray:
    """Points (N, 3) as a fresh writable C-contiguous float64 array."""
    return np.array(np.asarray(x, np.float64).reshape(-1, 3), order="C", copy=True)


_FARTHEST = 1.0e6  # m: pivots and axes beyond this (or not finite) are not geometry


def _check_finite(what: str, *arrays: FloatArray) -> None:
    """ValueError unless every value is finite and within _FARTHEST: the contact kernels
    index cells from them (a NaN or a huge coordinate gave a crash or garbage)."""
    for a in arrays:
        if a.size and not (np.abs(a) <= _FARTHEST).all():
            raise ValueError(f"{what}: pivots and directions must be finite and within 1e6 m")


def segment_gaps_numpy(grid: Grid, a: FloatArray, b: FloatArray, eps: float) -> SegmentGaps:
    """Minimum of z - D over whole segments a -> b (N, 3), exactly: within each crossed cell z
    is linear, so its minimum is at an end of the cell's interval. A segment point with
    z <= D + eps touches; the first and the last touching points are returned."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    n = a.shape[0]
    hv = b[:, :2] - a[:, :2]
    length = np.hypot(hv[:, 0], hv[:, 1])
    flat = length < 1e-12
    d = np.where(flat[:, None], np.array([1.0, 0.0]), hv / np.where(flat, 1.0, length)[:, None])
    t_in, t_out, row, col, valid = ground_intervals(grid, a[:, :2], d, np.zeros(n), length)
    # degenerate (vertical) segments: one zero-length interval at the start cell
    valid[:, 0] |= flat
    rows, cols = grid.d.shape
    inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
    dv = grid.d[np.where(inside, row, 0), np.where(inside, col, 0)]
    unknown = valid & inside & np.isnan(dv)
    outside = valid & ~inside
    slope = np.where(flat, 0.0, (b[:, 2] - a[:, 2]) / np.where(flat, 1.0, length))[:, None]
    z_in = a[:, 2:3] + slope * t_in
    z_out = a[:, 2:3] + slope * t_out
    z_out = np.where(flat[:, None], np.minimum(a[:, 2:3], b[:, 2:3]), z_out)
    z_in = np.where(flat[:, None], np.minimum(a[:, 2:3], b[:, 2:3]), z_in)
    known = valid & inside & ~np.isnan(dv)
    dk = np.where(known, dv, 0.0)
    gap = np.where(known, np.minimum(z_in, z_out) - dk, np.inf)
    thr = dk + eps
    ok_in = known & (z_in <= thr)
    ok_out = known & (z_out <= thr)
    cross = ok_in ^ ok_out
    dz = np.where(np.abs(z_out - z_in) < 1e-15, 1.0, z_out - z_in)
    t_c = t_in + np.clip((thr - z_in) / dz, 0.0, 1.0) * (t_out - t_in)
    # the end points against every cell whose closed square holds them: an end on a cell
    # boundary (first contacts put flipper tips there) counts for both cells, whichever way
    # rounding would have sent it
    end_z = np.stack([a[:, 2], b[:, 2]], axis=1)
    end_xy = np.stack([a[:, :2], b[:, :2]], axis=1)
    ed, e_unknown, e_out = _closed_cell_max(grid, end_xy)
    unknown = unknown.any(axis=1) | e_unknown.any(axis=1)
    outside = outside.any(axis=1) | e_out.any(axis=1)
    e_known = ~e_unknown & ~e_out
    gap = np.minimum(gap.min(axis=1), np.where(e_known, end_z - ed, np.inf).min(axis=1))
    e_ok = e_known & (end_z <= np.where(e_known, ed, 0.0) + eps)
    e_t = np.stack([np.zeros(n), length], axis=1)
    tt = np.concatenate([t_in, t_out, t_c, e_t], axis=1)
    ok = np.concatenate([ok_in, ok_out, cross, e_ok], axis=1)
    # on a straight segment a linear function (a support function, a hull edge) is extreme at
    # the first or the last touching point: those two stand for the whole touching set
    t_first = np.where(ok, tt, np.inf).min(axis=1)
    t_last = np.where(ok, tt, -np.inf).max(axis=1)
    touch = np.isfinite(t_first)
    ends = np.where(touch[:, None], np.stack([t_first, t_last], axis=1), 0.0)
    xy = a[:, None, :2] + ends[:, :, None] * d[:, None, :]
    return SegmentGaps(
        gap,
        unknown,
        outside,
        xy,
        np.stack([touch, touch], axis=1),
    )


# --------------------------------------------------------------------------------------------
# 4.2 for the base: rolling the belly rectangle about the reference track


def _window_cells(
    grid: Grid, centres: FloatArray, radius: float
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]:
    """Cells of a square window around each centre: rows, cols (N, C) and their centres."""
    h = grid.resolution
    w = int(np.ceil(radius / h)) + 1
    off = np.arange(-w, w + 1)
    dr, dc = np.meshgrid(off, off, indexing="ij")
    r0 = np.rint((centres[:, 1] - grid.origin[1]) / h).astype(np.intp)
    c0 = np.rint((centres[:, 0] - grid.origin[0]) / h).astype(np.intp)
    rows = r0[:, None] + dr.ravel()[None, :]
    cols = c0[:, None] + dc.ravel()[None, :]
    return rows, cols, r0, c0


def roll_first_contact(
    grid: Grid,
    p_ref: FloatArray,
    axis: FloatArray,
    side: FloatArray,
    base_length: float,
    width: float,
    upper: FloatArray,
    eps: float,
    block: int = BLOCK,
) -> FloatArray:
    """The roll of first contact (see ``roll_first_contact_numpy``, the vectorised
    reference, for the definition); a compiled loop over each pivot's cells that skips the
    ``block`` x ``block`` blocks of cells that cannot change the result."""
    from shared.contact_kernels import roll_first_contact_kernel

    p = _points(p_ref)
    n = p.shape[0]
    u = _owned(np.asarray(axis, np.float64).reshape(-1, 3), (n, 3))
    v = _owned(np.asarray(side, np.float64).reshape(-1, 3), (n, 3))
    up = _owned(np.asarray(upper, np.float64).reshape(-1), (n,))
    _check_finite("roll_first_contact", p, u, v)
    out = np.empty(n)
    roll_first_contact_kernel(
        *_grid_args(grid),
        grid.blocks(block),
        int(block),
        True,
        p,
        u,
        v,
        float(base_length),
        float(width),
        up,
        float(eps),
        out,
    )
    return out


def roll_first_contact_numpy(
    grid: Grid,
    p_ref: FloatArray,
    axis: FloatArray,
    side: FloatArray,
    base_length: float,
    width: float,
    upper: FloatArray,
    eps: float,
) -> FloatArray:
    """Elevation of the other side when the base, rolled about the reference track, first
    touches (METHOD 4.2, Algorithm 1 line 4).

    p_ref: (N, 3) the reference side's S2; axis: (N, 3) unit x_B (pitched heading, no roll);
    side: (N,) unit horizontal vector (N, 3 with z = 0) from the reference track toward the
    other side. The rotating body is the rectangle [0, base_length] along the axis by
    [0, width] across (the belly and the other track). Elevation e is measured from ``side``
    toward the upward normal; the body is lowered from ``upper`` (N,). Every cell is four
    corner lines and a centre line (vertical), solid below D. Cells nearer than ``eps``
    across the axis are skipped (the reference track's own contact).
    Returns (N,) e*: -inf if nothing is touched, +inf if touching already at ``upper``.
    """
    p = np.asarray(p_ref, dtype=np.float64).reshape(-1, 3)
    u = np.asarray(axis, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(side, dtype=np.float64).reshape(-1, 3)
    nrm = np.cross(v, u)
    nrm *= np.where(nrm[:, 2:3] < 0, -1.0, 1.0)
    centre = p + 0.5 * base_length * u + 0.5 * width * v
    radius = 0.5 * np.hypot(base_length, width) + grid.resolution
    rows, cols, _, _ = _window_cells(grid, centre, radius)
    h = grid.resolution
    xc = grid.origin[0] + cols * h - p[:, 0:1]
    yc = grid.origin[1] + rows * h - p[:, 1:2]
    # keep only cells whose square can lie under the rectangle's horizontal sweep
    uh = u[:, :2] / np.maximum(np.linalg.norm(u[:, :2], axis=1, keepdims=True), 1e-12)
    along = xc * uh[:, 0:1] + yc * uh[:, 1:2]
    across = xc * v[:, 0:1] + yc * v[:, 1:2]
    # a point at distance <= width from the axis shifts along the heading by <= width |u_z|
    slack = width * np.abs(u[:, 2:3]) + h
    keep = (
        (along >= -slack)
        & (along <= base_length + slack)
        & (across >= eps - h)
        & (across <= width + h)
    )
    pi_, ci_ = np.nonzero(keep)
    n = p.shape[0]
    if pi_.size == 0:
        return np.full(n, -np.inf)
    dd = grid.lookup(rows[pi_, ci_], cols[pi_, ci_])  # (M,)
    inset = 0.5 * h * (1.0 - 1e-6)
    sub = np.array([[0.0, 0.0], [inset, inset], [inset, -inset], [-inset, inset], [-inset, -inset]])
    lx = xc[pi_, ci_][:, None] + sub[:, 0]  # (M, 5)
    ly = yc[pi_, ci_][:, None] + sub[:, 1]
    vt = lx * v[pi_, 0, None] + ly * v[pi_, 1, None]
    # at height z: a = a0 + (z - pz) u_z ; n = n0 + (z - pz) n_z
    a0 = lx * u[pi_, 0, None] + ly * u[pi_, 1, None]
    n0 = lx * nrm[pi_, 0, None] + ly * nrm[pi_, 1, None]
    uz = u[pi_, 2, None]
    nz = nrm[pi_, 2, None]
    dz = (dd - p[pi_, 2])[:, None]  # top of the column relative to P
    m = np.sqrt(np.maximum(width * width - vt * vt, 0.0))
    # n(z) in [-m, m]  ->  dz in [(-m - n0)/nz, (m - n0)/nz]
    z_hi = np.minimum(dz, (m - n0) / nz)
    z_lo = (-m - n0) / nz
    with np.errstate(divide="ignore", invalid="ignore"):
        za1 = (0.0 - a0) / uz
        za2 = (base_length - a0) / uz
    flat = np.abs(uz) < 1e-12
    a_ok = (a0 >= 0) & (a0 <= base_length)
    za_lo = np.where(flat, np.where(a_ok, -np.inf, np.inf), np.minimum(za1, za2))
    za_hi = np.where(flat, np.where(a_ok, np.inf, -np.inf), np.maximum(za1, za2))
    top = np.minimum(z_hi, za_hi)
    bottom = np.maximum(z_lo, za_lo)
    # boundary lines (vt exactly eps or width) count the same on both sides of the robot: cell
    # centres carry last-bit rounding that differs between mirror images
    ok = (vt > eps + _EDGE) & (vt <= width + _EDGE) & (top >= bottom)
    e_hi = np.arctan2(n0 + top * nz, vt)
    e_lo = np.arctan2(n0 + bottom * nz, vt)
    up = np.broadcast_to(np.asarray(upper, dtype=np.float64).reshape(-1), (n,))[pi_, None]
    blocked = ok & (e_hi >= up) & (e_lo <= up)
    swept = ok & (e_hi < up)
    val = np.where(blocked, np.inf, np.where(swept, e_hi, -np.inf)).max(axis=1)
    out = np.full(n, -np.inf)
    np.maximum.at(out, pi_, val)
    return out


# --------------------------------------------------------------------------------------------
# 4.2 for flippers: a segment rotating in a tilted plane


_PAIRS = np.array([(i, j) for i in range(5) for j in range(i + 1, 5)])


def tilted_first_contact(
    grid: Grid,
    pivots: FloatArray,
    e1: FloatArray,
    e2: FloatArray,
    length: float,
    lower: FloatArray,
    upper: FloatArray,
    block: int = BLOCK,
) -> FloatArray:
    """First contact angle in a tilted plane (see ``tilted_first_contact_numpy``, the
    vectorised reference, for the definition); a compiled loop over each pivot's cells that
    skips the ``block`` x ``block`` blocks of cells that cannot change the result. The ranges
    [lower, upper] must be under a half turn wide (ValueError otherwise): the kernel's search
    would lose contacts reached through the lower end of a wider one."""
    from shared.contact_kernels import tilted_first_contact_kernel

    p = _points(pivots)
    n = p.shape[0]
    lo, hi = _owned(lower, (n,)), _owned(upper, (n,))
    u1, u2 = _owned(e1, (n, 3)), _owned(e2, (n, 3))
    _check_finite("tilted_first_contact", p, u1, u2)
    span = hi - lo
    if n and not ((span >= 0.0) & (span < np.pi)).all():  # NaN and infinite ones included
        raise ValueError("tilted_first_contact: every range needs 0 <= upper - lower < pi (finite)")
    out = np.empty(n)
    tilted_first_contact_kernel(
        *_grid_args(grid),
        grid.blocks(block),
        int(block),
        True,
        p,
        u1,
        u2,
        float(length),
        lo,
        hi,
        out,
    )
    return out


def tilted_first_contact_numpy(
    grid: Grid,
    pivots: FloatArray,
    e1: FloatArray,
    e2: FloatArray,
    length: float,
    lower: FloatArray,
    upper: FloatArray,
) -> FloatArray:
    """First contact angle of a segment rotating in the plane span(e1, e2) about its pivot.

    The segment points along cos(a) e1 + sin(a) e2 and is lowered from ``upper`` to ``lower``
    (N,). Each cell column (square x (-inf, D]) cuts the plane in a convex polygon; the first
    contact is the largest polar angle of (polygon ∩ disc of radius ``length``), found from
    the polygon's vertices and its edges' crossings with the rim, over all cells. The pivot's
    own cell and its 8 neighbours are skipped (the pivot's neighbourhood).
    pivots, e1, e2: (N, 3). Returns (N,) angles; -inf: no contact; +inf: touching at upper.
    """
    p = np.asarray(pivots, dtype=np.float64).reshape(-1, 3)
    n = p.shape[0]
    e1 = np.broadcast_to(np.asarray(e1, dtype=np.float64), (n, 3))
    e2 = np.broadcast_to(np.asarray(e2, dtype=np.float64), (n, 3))
    lower = np.broadcast_to(np.asarray(lower, dtype=np.float64), (n,))
    upper = np.broadcast_to(np.asarray(upper, dtype=np.float64), (n,))
    h = grid.resolution
    rows, cols, r0, c0 = _window_cells(grid, p, length + h)
    xc = grid.origin[0] + cols * h - p[:, 0:1]
    yc = grid.origin[1] + rows * h - p[:, 1:2]
    # conservative prefilter: the cell's centre is within the disc's ground shadow grown by
    # one cell diagonal (support function over 8 directions)
    ang = np.linspace(0, np.pi, 4, endpoint=False)
    dirs = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (4, 2), +- gives 8
    m1 = e1[:, None, :2] * dirs[None, :, :]
    m2 = e2[:, None, :2] * dirs[None, :, :]
    reach = length * np.hypot(m1.sum(-1), m2.sum(-1)) + h * 0.75  # (N, 4)
    proj = xc[:, :, None] * dirs[None, None, :, 0] + yc[:, :, None] * dirs[None, None, :, 1]
    keep = (np.abs(proj) <= reach[:, None, :]).all(axis=2)
    keep &= ~((np.abs(rows - r0[:, None]) <= 1) & (np.abs(cols - c0[:, None]) <= 1))
    pi_, ci_ = np.nonzero(keep)
    out = np.full(n, -np.inf)
    if pi_.size == 0:
        return out
    dd = grid.lookup(rows[pi_, ci_], cols[pi_, ci_]) - p[pi_, 2]
    cx, cy = xc[pi_, ci_], yc[pi_, ci_]
    a1, a2 = e1[pi_], e2[pi_]
    half = 0.5 * h
    # half-planes A x <= b in plane coordinates x = (s cos a, s sin a): (M, 5, 2), (M, 5)
    A = np.stack(
        [
            np.stack([-a1[:, 0], -a2[:, 0]], -1),
            np.stack([a1[:, 0], a2[:, 0]], -1),
            np.stack([-a1[:, 1], -a2[:, 1]], -1),
            np.stack([a1[:, 1], a2[:, 1]], -1),
            np.stack([a1[:, 2], a2[:, 2]], -1),
        ],
        axis=1,
    )
    b = np.stack([half - cx, cx + half, half - cy, cy + half, dd], axis=1)
    tol = 1e-9
    # vertices: pairwise intersections
    Ai, Aj = A[:, _PAIRS[:, 0]], A[:, _PAIRS[:, 1]]
    bi, bj = b[:, _PAIRS[:, 0]], b[:, _PAIRS[:, 1]]
    det = Ai[..., 0] * Aj[..., 1] - Ai[..., 1] * Aj[..., 0]
    good = np.abs(det) > 1e-12
    sdet = np.where(good, det, 1.0)
    vx = (bi * Aj[..., 1] - bj * Ai[..., 1]) / sdet
    vy = (Ai[..., 0] * bj - Aj[..., 0] * bi) / sdet
    vgood = good & (vx * vx + vy * vy <= length * length * (1 + 1e-12))
    # rim crossings of each line
    an = np.hypot(A[..., 0], A[..., 1])
    lgood = an > 1e-12
    san = np.where(lgood, an, 1.0)
    d0 = b / san
    x0 = A[..., 0] / san * d0
    y0 = A[..., 1] / san * d0
    rr = length * length - d0 * d0
    cgood = lgood & (rr >= 0)
    sq = np.sqrt(np.maximum(rr, 0.0))
    tx, ty = -A[..., 1] / san, A[..., 0] / san
    px = np.concatenate([vx, x0 + sq * tx, x0 - sq * tx], axis=1)  # (M, 20)
    py = np.concatenate([vy, y0 + sq * ty, y0 - sq * ty], axis=1)
    cand = np.concatenate([vgood, cgood, cgood], axis=1)
    lhs = A[:, None, :, 0] * px[:, :, None] + A[:, None, :, 1] * py[:, :, None]
    feas = (lhs <= b[:, None, :] + tol * (1 + np.abs(b[:, None, :]))).all(axis=2)
    cand &= feas
    centre = 0.5 * (lower + upper)[pi_]
    rel = np.angle(np.exp(1j * (np.arctan2(py, px) - centre[:, None])))
    hi_side = np.where(cand, rel, -np.inf).max(axis=1) > 0.5 * np.pi
    lo_side = np.where(cand, rel, np.inf).min(axis=1) < -0.5 * np.pi
    straddle = hi_side & lo_side
    rel = np.where(straddle[:, None] & (rel < 0), rel + 2 * np.pi, rel)
    tmax = np.where(cand, rel, -np.inf).max(axis=1)
    tmin = np.where(cand, rel, np.inf).min(axis=1)
    lo_r = lower[pi_] - centre
    hi_r = upper[pi_] - centre
    any_c = cand.any(axis=1)
    blocked = any_c & (tmax >= hi_r) & (tmin <= hi_r)
    swept = any_c & (tmax < hi_r) & (tmax >= lo_r)
    val = np.where(blocked, np.inf, np.where(swept, tmax + centre, -np.inf))
    np.maximum.at(out, pi_, val)
    return out


def warm_up() -> float:
    """Compile (or load from numba's cache) the kernels behind ``segment_gaps``,
    ``tilted_first_contact``, ``roll_first_contact`` and the stability margins on a tiny
    input; returns the seconds it took. A service calls it before it says it is ready, so
    no query pays for it."""
    import time

    t0 = time.perf_counter()
    g = Grid(np.zeros((4, 4)), 0.01, (0.0, 0.0))
    p = np.array([[0.01, 0.01, 0.0]])
    x, z, y = np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 1.0, 0.0]])
    segment_gaps(g, p, p + x, 0.005)
    segments_clear(g, p, p + x, 0.005, 0.002)
    sweep_verdicts(g, p, p + x, 1, 1, np.zeros(1, np.intp), np.zeros(1, np.intp), 1, 0.005, 0.002)
    tilted_first_contact(g, p, x, z, 0.02, np.array([-1.0]), np.array([1.0]))
    vertical_first_contact(g, p, np.array([1.0, 0.0]), 0.02, 0.01)
    roll_first_contact(g, p, x, y, 0.02, 0.02, np.array([1.0]), 0.01)
    cost_terms(g, p, x, np.array([0.0, 0.5, 1.0]))
    from shared.stability_kernels import children_parts_kernel, group_max_kernel, margins_kernel

    margins_kernel(np.zeros((1, 1, 2)), np.ones((1, 1), bool), np.zeros((1, 2)), np.empty(1))
    group_max_kernel(np.zeros((1, 2)), np.zeros(1, np.intp), np.full((1, 2), -np.inf))
    one, k = np.zeros(1), np.zeros((1, 2))
    yes, none = np.ones(1, bool), np.zeros(1, np.intp)
    children_parts_kernel(
        none, one, yes, yes, k, np.zeros((4, 1), np.intp), one, np.zeros(1, np.int16), yes, k, k,
        np.empty(1), np.empty(1, np.int16), np.empty(1, bool), np.empty(1, bool), np.empty(1),
    )  # fmt: skip
    from shared.planner_kernels import flipper_variants_kernel, tiled_order_kernel

    flipper_variants_kernel(np.zeros((1, 4, 1)), np.ones((1, 4, 1), bool), np.empty((1, 4)), yes)
    tiled_order_kernel(none, np.array([0, 1], np.intp), 1, np.empty(1, np.intp))
    from shared.body_kernels import body_segments_kernel, rotation_kernel

    rotation_kernel(one, one, one, one, one, one, np.empty((1, 3, 3)))
    from shared.planner_kernels import first_variants_kernel, option_rows_kernel

    counts, inv = np.ones(4, np.int64), np.zeros((4, 1), np.intp)
    rows4 = np.empty((4, 1))
    option_rows_kernel(np.zeros(1), np.zeros((1, 4, 1)), rows4, rows4.copy(), counts, inv)
    first_variants_kernel(none, inv, counts, 1, 1, np.empty(1, np.intp), np.empty((1, 4), np.intp))
    from shared.parts_kernels import parts_kernel

    parts_kernel(
        one, yes, yes, np.zeros((1, 2, 2)), np.ones((1, 2), bool), np.array([0, 1], np.intp),
        np.ones(1, np.intp), np.array([0, 1], np.intp), yes, 0.002, np.ones(3, np.int16),
        k, np.empty(1), np.empty(1, np.int16), np.empty(1, bool), np.empty((1, 1)),
    )  # fmt: skip
    seg = np.empty((7, 3))
    body_segments_kernel(
        np.zeros((1, 3)), np.eye(3)[None], np.ones((1, 4)), np.zeros((1, 4)),
        0.05, 0.1, 0.1, 0.1, np.array([0.5]), seg, seg.copy(),
    )  # fmt: skip
    return time.perf_counter() - t0
