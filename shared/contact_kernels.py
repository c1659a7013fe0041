"""Compiled loops (numba) for the hot contact and clearance functions of ``shared.contact``.

Each kernel computes, element by element, what the vectorised numpy function of the same
name in ``shared.contact`` computes with large temporary arrays (``*_numpy``: the references
the tests compare against). The cell walks of segments and of the vertical contact keep the
references' floating-point order, to the bit; the tilted and roll contact kernels agree to
rounding (they multiply by reciprocals computed once per pivot and bring angles into
[-pi, pi] by whole turns: within ~1e-15 rad, tested to 1e-9), and segments over level
blocks take a closed form that agrees to rounding (``_level_segment_gap``). The numpy forms
sort every segment's cell crossings and pad every pivot's window to the batch's largest;
these walk the crossings in order and stop at the segment's end, which is what makes the
planner's per-step evaluation affordable (benchmarks/bench_planner.py).

Arrays in: the grid ``d`` (rows, cols) float64 with NaN for unknown cells, its resolution
``h`` and origin ``(ox, oy)``; per-element inputs as C-contiguous float64 arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_BIG = 1.0e3  # as shared.contact: height of unknown / outside cells
_EDGE = 1.0e-9
_ON_EDGE = 1.0e-7


@njit(cache=True, inline="always")
def _lookup(d: np.ndarray, row: int, col: int) -> float:
    rows, cols = d.shape
    if row < 0 or row >= rows or col < 0 or col >= cols:
        return _BIG
    v = d[row, col]
    if math.isnan(v):
        return _BIG
    return v


@njit(cache=True, inline="always")
def _first_crossing(pos: float, comp: float, org: float, h: float) -> tuple[float, float, float]:
    """The terms of a ray's cell-boundary crossings along one axis: (c0, sgn, comp) with
    c0 = cell + 0.5 sgn, so that the k-th crossing is t_k = (org + (c0 + sgn k) h - pos) / comp
    (:func:`_crossing`); comp = 0 for a ray (nearly) parallel to the lines: no crossings."""
    if abs(comp) < 1e-12:
        return 0.0, 0.0, 0.0
    cell = np.rint((pos - org) / h)
    sgn = 1.0 if comp >= 0 else -1.0
    return cell + 0.5 * sgn, sgn, comp


@njit(cache=True, inline="always")
def _crossing(
    c0: float, sgn: float, comp: float, k: int, pos: float, org: float, h: float
) -> float:
    if comp == 0.0:
        return np.inf
    line = org + (c0 + sgn * k) * h
    return (line - pos) / comp


@njit(cache=True, inline="always")
def _next_crossing(
    c0: float, sgn: float, comp: float, k: int, pos: float, org: float, h: float, t: float
) -> int:
    """The first index from k on of the crossings of ``_crossing`` beyond t (k itself when
    there are none: comp = 0)."""
    if comp == 0.0:
        return k
    # about h / |comp| apart: start near the answer, then step to it
    k = max(k, k + int((t - _crossing(c0, sgn, comp, k, pos, org, h)) * abs(comp) / h) - 1)
    while _crossing(c0, sgn, comp, k, pos, org, h) <= t:
        k += 1
    return k


@njit(cache=True, inline="always")
def _restrict(
    lo: float, hi: float, c: float, rest: float, a: float, b: float
) -> tuple[float, float]:
    """[lo, hi] intersected with the x where a <= c x + rest <= b (unrestricted when c is
    near zero: the caller's exact test still decides)."""
    if abs(c) < 1e-6:
        return lo, hi
    x1 = (a - rest) / c
    x2 = (b - rest) / c
    return max(lo, min(x1, x2)), min(hi, max(x1, x2))


@njit(cache=True, inline="always")
def _col_range(
    xlo: float, xhi: float, pxi: float, ox: float, h: float, c0: int, w: int
) -> tuple[int, int]:
    """Columns (inclusive) whose centre offsets ox + col h - pxi may lie in [xlo, xhi], one
    cell to spare on each side, within the window c0 +- w."""
    if not xlo <= xhi:
        return 0, -1
    lo = int(np.floor((xlo + pxi - ox) / h)) - 1
    hi = int(np.ceil((xhi + pxi - ox) / h)) + 1
    return max(lo, c0 - w), min(hi, c0 + w)


_WALK_SPARE = 4096  # cells past the grid a walked segment may reach


@njit(cache=True, inline="always")
def _unwalkable(
    rows: int,
    cols: int,
    h: float,
    ox: float,
    oy: float,
    ax: float,
    ay: float,
    az: float,
    bx: float,
    by: float,
    bz: float,
) -> bool:
    """Whether segment a -> b cannot be walked cell by cell: an end not finite, or farther
    outside the grid than the grid's size plus _WALK_SPARE cells (its walk would take about
    length / h steps, or never end). Such a segment leaves the map; nothing is measured
    along it."""
    if not (
        math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)
        and math.isfinite(bx) and math.isfinite(by) and math.isfinite(bz)
    ):  # fmt: skip
        return True
    reach = (max(rows, cols) + _WALK_SPARE) * h
    x_lo, x_hi = ox - reach, ox + (cols - 1) * h + reach
    y_lo, y_hi = oy - reach, oy + (rows - 1) * h + reach
    return not (
        x_lo <= ax <= x_hi and x_lo <= bx <= x_hi and y_lo <= ay <= y_hi and y_lo <= by <= y_hi
    )


@njit(cache=True, inline="always")
def _segment_gap(
    d: np.ndarray,
    h: float,
    ox: float,
    oy: float,
    ax: float,
    ay: float,
    az: float,
    bx: float,
    by: float,
    bz: float,
    eps: float,
    skip: np.ndarray,
    per_piece: float,
) -> tuple[float, bool, bool, float, float, float, float]:
    """One segment a -> b of ``segment_gaps_kernel``: the minimum of z - D, whether it meets
    an unknown or an outside cell, the first and last touching parameters (inf, -inf when
    none) and the unit horizontal direction (dx, dy).

    With ``per_piece`` > 0 the segment is in ``skip.shape[0]`` pieces of 1 / per_piece of
    horizontal length each, and the walk passes over the cells whose intervals lie within
    runs of pieces flagged in ``skip`` (the caller has shown that none of them matters),
    picking up the walk's own crossings after each run; the other cells, and the ends', are
    evaluated exactly as the walk of every cell (per_piece 0) evaluates them."""
    rows, cols = d.shape
    hx, hy = bx - ax, by - ay
    length = np.hypot(hx, hy)
    flat = length < 1e-12
    if flat:
        dx, dy = 1.0, 0.0
        slope = 0.0
    else:
        dx, dy = hx / length, hy / length
        slope = (bz - az) / length
    zmin_ab = min(az, bz)
    cx0, sx, cmx = _first_crossing(ax, dx, ox, h)
    cy0, sy, cmy = _first_crossing(ay, dy, oy, h)
    kx, ky = 0, 0
    tx = _crossing(cx0, sx, cmx, kx, ax, ox, h)
    ty = _crossing(cy0, sy, cmy, ky, ay, oy, h)
    gap = np.inf
    unk = False
    out = False
    t_first = np.inf
    t_last = -np.inf
    prev = 0.0
    first = True
    n_skip = skip.shape[0] if per_piece > 0.0 else 0
    while True:
        if n_skip:
            j = int(prev * per_piece)
            if j < n_skip and skip[j]:
                # the next intervals start within skipped pieces: on to the one that holds
                # the end of their run, with the walk's own crossings (or done)
                j_end = j
                while j_end + 1 < n_skip and skip[j_end + 1]:
                    j_end += 1
                if j_end + 1 >= n_skip:
                    break
                t_end = (j_end + 1) / per_piece
                kx = _next_crossing(cx0, sx, cmx, kx, ax, ox, h, t_end)
                ky = _next_crossing(cy0, sy, cmy, ky, ay, oy, h, t_end)
                tx = _crossing(cx0, sx, cmx, kx, ax, ox, h)
                ty = _crossing(cy0, sy, cmy, ky, ay, oy, h)
                if cmx != 0.0 and kx > 0:
                    prev = max(prev, _crossing(cx0, sx, cmx, kx - 1, ax, ox, h))
                if cmy != 0.0 and ky > 0:
                    prev = max(prev, _crossing(cy0, sy, cmy, ky - 1, ay, oy, h))
        if tx <= ty:
            v = tx
            kx += 1
            tx = _crossing(cx0, sx, cmx, kx, ax, ox, h)
        else:
            v = ty
            ky += 1
            ty = _crossing(cy0, sy, cmy, ky, ay, oy, h)
        if v < 0.0:
            v = 0.0
        last = v >= length
        if last:
            v = length
        t_in, t_out = prev, v
        prev = v
        if t_out > t_in + 1e-12 or (first and flat):
            mid = 0.5 * (t_in + t_out)
            col = int(np.rint((ax + mid * dx - ox) / h))
            row = int(np.rint((ay + mid * dy - oy) / h))
            if row < 0 or row >= rows or col < 0 or col >= cols:
                out = True
            else:
                dv = d[row, col]
                if math.isnan(dv):
                    unk = True
                else:
                    if flat:
                        z_in = zmin_ab
                        z_out = zmin_ab
                    else:
                        z_in = az + slope * t_in
                        z_out = az + slope * t_out
                    g = min(z_in, z_out) - dv
                    if g < gap:
                        gap = g
                    thr = dv + eps
                    ok_in = z_in <= thr
                    ok_out = z_out <= thr
                    if ok_in:
                        t_first = min(t_first, t_in)
                        t_last = max(t_last, t_in)
                    if ok_out:
                        t_first = min(t_first, t_out)
                        t_last = max(t_last, t_out)
                    if ok_in != ok_out:
                        dz = z_out - z_in
                        if abs(dz) < 1e-15:
                            dz = 1.0
                        f = (thr - z_in) / dz
                        f = min(max(f, 0.0), 1.0)
                        t_c = t_in + f * (t_out - t_in)
                        t_first = min(t_first, t_c)
                        t_last = max(t_last, t_c)
        first = False
        if last:
            break
    # the end points against every cell whose closed square holds them
    for e in range(2):
        if e == 0:
            ex, ey, ez, et = ax, ay, az, 0.0
        else:
            ex, ey, ez, et = bx, by, bz, length
        vr = (ey - oy) / h
        vc = (ex - ox) / h
        r_lo = int(np.rint(vr - _ON_EDGE))
        r_hi = int(np.rint(vr + _ON_EDGE))
        c_lo = int(np.rint(vc - _ON_EDGE))
        c_hi = int(np.rint(vc + _ON_EDGE))
        best = -np.inf
        e_unk = False
        e_out = False
        for rr in (r_lo, r_hi):
            for cc in (c_lo, c_hi):
                if rr < 0 or rr >= rows or cc < 0 or cc >= cols:
                    e_out = True
                else:
                    dv = d[rr, cc]
                    if math.isnan(dv):
                        e_unk = True
                    elif dv > best:
                        best = dv
        unk = unk or e_unk
        out = out or e_out
        if not e_unk and not e_out:
            g = ez - best
            if g < gap:
                gap = g
            if ez <= best + eps:
                t_first = min(t_first, et)
                t_last = max(t_last, et)
    return gap, unk, out, t_first, t_last, dx, dy


@njit(cache=True, inline="always")
def _block_rows(br: int, bs: int, r0: int, w: int) -> tuple[int, int]:
    """The rows (inclusive) of block row ``br`` (blocks of ``bs``) within the window r0 +- w."""
    return max(br * bs, r0 - w), min(br * bs + bs - 1, r0 + w)


@njit(cache=True, inline="always")
def _row_span(
    row_lo: np.ndarray, row_hi: np.ndarray, ra: int, rb: int, r0: int, c0: int, w: int
) -> tuple[int, int]:
    """The columns (inclusive) that rows ``ra``..``rb`` may visit between them (per row
    ``row_lo``/``row_hi``, indexed from r0 - w); empty (lo > hi) when none may."""
    cmin, cmax = c0 + w + 1, c0 - w - 1
    for row in range(ra, rb + 1):
        if row_lo[row - r0 + w] <= row_hi[row - r0 + w]:
            cmin = min(cmin, row_lo[row - r0 + w])
            cmax = max(cmax, row_hi[row - r0 + w])
    return cmin, cmax


@njit(cache=True, nogil=True)
def block_max_kernel(d: np.ndarray, size: int, out: np.ndarray) -> None:
    """``shared.contact.block_max`` of the grid d (rows, cols) in blocks of size x size:
    writes out (ceil(rows / size), ceil(cols / size)), unknown (NaN) cells and the cells
    past the grid's edge counting as _BIG."""
    rows, cols = d.shape
    brows, bcols = out.shape
    for i in range(brows):
        for j in range(bcols):
            past_edge = (i + 1) * size > rows or (j + 1) * size > cols
            out[i, j] = _BIG if past_edge else -np.inf
    for r in range(rows):
        i = r // size
        for c in range(cols):
            v = d[r, c]
            if math.isnan(v):
                v = _BIG
            j = c // size
            if v > out[i, j]:
                out[i, j] = v


@njit(cache=True, nogil=True)
def block_level_kernel(d: np.ndarray, size: int, out: np.ndarray) -> None:
    """``shared.contact.block_level`` of the grid d (rows, cols) in blocks of size x size:
    writes out (ceil(rows / size), ceil(cols / size)), the blocks' one height where all
    their cells are known, inside the grid and of exactly that height, else NaN."""
    rows, cols = d.shape
    brows, bcols = out.shape
    for i in range(brows):
        for j in range(bcols):
            past_edge = (i + 1) * size > rows or (j + 1) * size > cols
            if past_edge:
                out[i, j] = np.nan
                continue
            v = d[i * size, j * size]
            for r in range(i * size, (i + 1) * size):
                for c in range(j * size, (j + 1) * size):
                    if d[r, c] != v:  # NaN differs from everything
                        v = np.nan
                        break
                if math.isnan(v):
                    break
            out[i, j] = v


@njit(cache=True, inline="always")
def _level_candidate(ax: float, ay: float, az: float, bx: float, by: float, bz: float) -> bool:
    """Whether a segment may take the closed form: finite ends (the walk decides the others:
    an infinite end is outside the map) and not vertical."""
    finite = (
        math.isfinite(ax)
        and math.isfinite(ay)
        and math.isfinite(az)
        and math.isfinite(bx)
        and math.isfinite(by)
        and math.isfinite(bz)
    )
    return finite and np.hypot(bx - ax, by - ay) >= 1e-12


@njit(cache=True, inline="always")
def _level_under(
    level: np.ndarray,
    bs: int,
    ax: float,
    ay: float,
    bx: float,
    by: float,
    ox: float,
    oy: float,
    h: float,
) -> float:
    """The one height of every cell within one cell of the segment's bounding box, when the
    blocks of ``level`` (``block_level_kernel``) covering it all hold that height; else NaN.
    Every cell a walk along the segment visits, end points' closed squares included, lies in
    that box."""
    brows, bcols = level.shape
    c_lo = int(np.floor((min(ax, bx) - ox) / h)) - 1
    c_hi = int(np.ceil((max(ax, bx) - ox) / h)) + 1
    r_lo = int(np.floor((min(ay, by) - oy) / h)) - 1
    r_hi = int(np.ceil((max(ay, by) - oy) / h)) + 1
    if c_lo < 0 or r_lo < 0:
        return np.nan
    if r_hi // bs >= brows or c_hi // bs >= bcols:
        return np.nan
    v = level[r_lo // bs, c_lo // bs]
    if math.isnan(v):
        return np.nan
    for br in range(r_lo // bs, r_hi // bs + 1):
        for bc in range(c_lo // bs, c_hi // bs + 1):
            if level[br, bc] != v:
                return np.nan
    return v


@njit(cache=True, inline="always")
def _level_segment_gap(
    ax: float, ay: float, az: float, bx: float, by: float, bz: float, dv: float, eps: float
) -> tuple[float, float, float, float, float]:
    """``_segment_gap`` of a non-vertical segment with finite ends over cells all of height
    ``dv`` (none unknown or outside), without the walk: z is linear along the segment, so
    the walk's minimum is at its first or last point or at b itself, and the touching points
    (z <= dv + eps) are one interval, from an end to where z crosses dv + eps.

    To rounding, not to the bit: the gap is the walk's, or 1 ulp below it when b lies
    within 1e-12 of a cell line (the walk then ends its last interval at that line, not at
    b, and may miss the ulp by which z there and b's own z differ); the touching flag can
    differ the same way when dv + eps lies in that ulp; the crossing is the exact one, where
    the walk interpolates it within its cell, and the two differ by about
    ulp(dv + eps) / |slope| (1e-16 m at slope 1, 3e-12 m at 1e-6; the walk's own answer
    degrades below |slope| ~ 1e-13). Returns the gap, the first and last touching parameters
    (inf, -inf when none) and the unit horizontal direction (dx, dy)."""
    hx, hy = bx - ax, by - ay
    length = np.hypot(hx, hy)
    dx, dy = hx / length, hy / length
    slope = (bz - az) / length
    z_end = az + slope * length  # the walk's z at its last point
    gap = min(min(az, z_end) - dv, bz - dv)
    thr = dv + eps
    t_first = np.inf
    t_last = -np.inf
    in_a = az <= thr
    if in_a:
        t_first = 0.0
        t_last = 0.0
    if z_end <= thr or bz <= thr:
        t_first = min(t_first, length)
        t_last = length
    if in_a != (z_end <= thr):
        t_c = min(max((thr - az) / slope, 0.0), length)
        t_first = min(t_first, t_c)
        t_last = max(t_last, t_c)
    return gap, t_first, t_last, dx, dy


@njit(cache=True, nogil=True)
def segment_gaps_kernel(
    d: np.ndarray,
    h: float,
    ox: float,
    oy: float,
    level: np.ndarray,
    bs: int,
    shortcut: bool,
    a: np.ndarray,
    b: np.ndarray,
    eps: float,
    min_gap: np.ndarray,
    unknown: np.ndarray,
    outside: np.ndarray,
    touch_xy: np.ndarray,
    touch: np.ndarray,
) -> None:
    """``shared.contact.segment_gaps`` for segments a -> b (N, 3); writes the outputs
    min_gap (N,), unknown (N,), outside (N,), touch_xy (N, 2, 2) and touch (N,).

    ``level`` holds each bs x bs block's one height (``block_level_kernel``; NaN where its
    cells differ): a segment with finite ends over level blocks only is evaluated without
    its walk (``_level_segment_gap``: the same to rounding), the others cell by cell;
    ``shortcut`` False walks every segment (the tests' reference)."""
    n = a.shape[0]
    rows, cols = d.shape
    for i in range(n):
        ax, ay, az = a[i, 0], a[i, 1], a[i, 2]
        bx, by, bz = b[i, 0], b[i, 1], b[i, 2]
        dv = np.nan
        if shortcut and _level_candidate(ax, ay, az, bx, by, bz):
            dv = _level_under(level, bs, ax, ay, bx, by, ox, oy, h)
        if _unwalkable(rows, cols, h, ox, oy, ax, ay, az, bx, by, bz):
            # it leaves the map; nothing is measured along it
            gap, unk, out, t_first, t_last, dx, dy = np.nan, False, True, np.inf, -np.inf, 1.0, 0.0
        elif math.isnan(dv):
            gap, unk, out, t_first, t_last, dx, dy = _segment_gap(
                d, h, ox, oy, ax, ay, az, bx, by, bz, eps, _NO_PIECES, 0.0
            )
        else:
            gap, t_first, t_last, dx, dy = _level_segment_gap(ax, ay, az, bx, by, bz, dv, eps)
            unk = False
            out = False
        min_gap[i] = gap
        unknown[i] = unk
        outside[i] = out
        has = t_first < np.inf
        touch[i] = has
        if has:
            touch_xy[i, 0, 0] = ax + t_first * dx
            touch_xy[i, 0, 1] = ay + t_first * dy
            touch_xy[i, 1, 0] = ax + t_last * dx
            touch_xy[i, 1, 1] = ay + t_last * dy
        else:
            touch_xy[i, 0, 0] = ax
            touch_xy[i, 0, 1] = ay
            touch_xy[i, 1, 0] = ax
            touch_xy[i, 1, 1] = ay


_NO_PIECES = np.zeros(0, np.bool_)  # ``_segment_gap`` evaluating every cell
_MAX_PIECES = 256  # pieces of one segment whose cells the clearance verdict may skip


@njit(cache=True, inline="always")
def _piece_end(a: float, b: float, j: int, pieces: int) -> float:
    """The coordinate at t = j / pieces along a -> b: a and b themselves at the ends."""
    if j == 0:
        return a
    if j == pieces:
        return b
    return a + (j / pieces) * (b - a)


@njit(cache=True, inline="always")
def _piece_sure(
    bmax: np.ndarray,
    bs: int,
    rows: int,
    cols: int,
    h: float,
    ox: float,
    oy: float,
    ax: float,
    ay: float,
    az: float,
    bx: float,
    by: float,
    bz: float,
    j0: int,
    j1: int,
    pieces: int,
    tol: float,
) -> bool:
    """Whether the piece from t = j0 / pieces to j1 / pieces of a -> b is clear for certain:
    its lowest end at least tol + 1e-9 above the highest block under its cells (one cell to
    spare on each side), all inside the grid."""
    brows, bcols = bmax.shape
    x0, x1 = _piece_end(ax, bx, j0, pieces), _piece_end(ax, bx, j1, pieces)
    y0, y1 = _piece_end(ay, by, j0, pieces), _piece_end(ay, by, j1, pieces)
    z_lo = min(_piece_end(az, bz, j0, pieces), _piece_end(az, bz, j1, pieces))
    c_lo = int(np.floor((min(x0, x1) - ox) / h)) - 1
    c_hi = int(np.ceil((max(x0, x1) - ox) / h)) + 1
    r_lo = int(np.floor((min(y0, y1) - oy) / h)) - 1
    r_hi = int(np.ceil((max(y0, y1) - oy) / h)) + 1
    if c_lo < 0 or r_lo < 0 or c_hi >= cols or r_hi >= rows:
        return False
    top = -np.inf
    for br in range(r_lo // bs, min(r_hi // bs, brows - 1) + 1):
        for bc in range(c_lo // bs, min(c_hi // bs, bcols - 1) + 1):
            top = max(top, bmax[br, bc])
    return z_lo - top >= -tol + 1e-9


@njit(cache=True, nogil=True)
def _segment_clear(
    d: np.ndarray,
    h: float,
    ox: float,
    oy: float,
    bmax: np.ndarray,
    level: np.ndarray,
    bs: int,
    prune: bool,
    ax: float,
    ay: float,
    az: float,
    bx: float,
    by: float,
    bz: float,
    eps: float,
    tol: float,
    sure: np.ndarray,
) -> bool:
    """One segment's verdict of ``segments_clear_kernel`` (see there); ``sure``: scratch
    for the flags of up to its length of pieces (more: the walk evaluates every cell)."""
    rows, cols = d.shape
    if _unwalkable(rows, cols, h, ox, oy, ax, ay, az, bx, by, bz):
        return False  # it leaves the map (or is not a segment)
    if not prune:
        gap, unk, out, _, _, _, _ = _segment_gap(
            d, h, ox, oy, ax, ay, az, bx, by, bz, eps, _NO_PIECES, 0.0
        )
        return not (gap < -tol or unk or out)
    # the whole segment as one piece first
    if _piece_sure(bmax, bs, rows, cols, h, ox, oy, ax, ay, az, bx, by, bz, 0, 1, 1, tol):
        return True
    if _level_candidate(ax, ay, az, bx, by, bz):
        dv = _level_under(level, bs, ax, ay, bx, by, ox, oy, h)
        if not math.isnan(dv):
            gap, _, _, _, _ = _level_segment_gap(ax, ay, az, bx, by, bz, dv, eps)
            return not gap < -tol
    # then pieces of one block's length: the walk skips the cells of those clear for certain
    length = np.hypot(bx - ax, by - ay)
    pieces = max(1, int(np.ceil(length / (bs * h))))
    per_piece = 0.0
    if 1 < pieces <= sure.shape[0]:
        for j in range(pieces):
            sure[j] = _piece_sure(
                bmax, bs, rows, cols, h, ox, oy, ax, ay, az, bx, by, bz, j, j + 1, pieces, tol
            )
        per_piece = pieces / length
    gap, unk, out, _, _, _, _ = _segment_gap(
        d, h, ox, oy, ax, ay, az, bx, by, bz, eps, sure[:pieces], per_piece
    )
    return not (gap < -tol or unk or out)


@njit(cache=True, nogil=True)
def segments_clear_kernel(
    d: np.ndarray,
    h: float,
    ox: float,
    oy: float,
    bmax: np.ndarray,
    level: np.ndarray,
    bs: int,
    prune: bool,
    a: np.ndarray,
    b: np.ndarray,
    eps: float,
    tol: float,
    ok: np.ndarray,
) -> None:
    """Whether each segment a -> b (N, 3) is clear: ``segment_gaps``'s min_gap >= -tol and
    neither an unknown nor an outside cell; writes ok (N,).

    ``bmax`` holds the highest D of each bs x bs block (``shared.contact.block_max``;
    unknown and past-the-edge cells count as the blocking height). The segment as a whole, or
    else each piece of it of at most one block's length, is clear for certain when its lowest
    end is at least tol + 1e-9 above the highest block under its cells (one cell to spare on
    each side), all inside the grid (``_piece_sure``). A segment not shown clear as a whole
    is evaluated as ``segment_gaps_kernel`` does, over level blocks (``level``) by the
    closed form of ``_level_segment_gap``, else walked, the walk not evaluating the cells
    within its pieces clear for certain (their gaps are above -tol, none is unknown or
    outside): every other cell as the whole walk evaluates it, from a, in its order. ``ok``
    is the whole walk's, but where the closed form's gap is within an ulp of -tol.
    ``prune`` False walks every cell of every segment (the tests' reference)."""
    sure = np.empty(_MAX_PIECES, np.bool_)
    for i in range(a.shape[0]):
        ok[i] = _segment_clear(
            d, h, ox, oy, bmax, level, bs, prune,
            a[i, 0], a[i, 1], a[i, 2], b[i, 0], b[i, 1], b[i, 2], eps, tol, sure,
        )  # fmt: skip


@njit(cache=True, nogil=True)
def _rows_clear(
    d: np.ndarray,
    h: float,
    ox: float,
    oy: float,
    bmax: np.ndarray,
    level: np.ndarray,
    bs: int,
    a: np.ndarray,
    b: np.ndarray,
    lo: int,
    hi: int,
    eps: float,
    tol: float,
    sure: np.ndarray,
) -> bool:
    """Whether segments lo..hi-1 of a -> b are all clear (``_segment_clear``; ``sure`` its
    scratch), stopping at the first that is not."""
    for k in range(lo, hi):
        if not _segment_clear(
            d, h, ox, oy, bmax, level, bs, True,
            a[k, 0], a[k, 1], a[k, 2], b[k, 0], b[k, 1], b[k, 2], eps, tol, sure,
        ):  # fmt: skip
            return False
    return True


@njit(cache=True, nogil=True)
def sweep_verdicts_kernel(
    d: np.ndarray,
    h: float,
    ox: float,
    oy: float,
    bmax: np.ndarray,
    level: np.ndarray,
    bs: int,
    a: np.ndarray,
    b: np.ndarray,
    per: int,
    n_base: int,
    owner: np.ndarray,
    base_of: np.ndarray,
    eps: float,
    tol: float,
    bad: np.ndarray,
) -> None:
    """``shared.contact.sweep_verdicts``: samples s = 0..S-1 of transitions ``owner[s]``,
    their segments a -> b (S * per, 3; the base's n_base first, then the flippers'),
    ``base_of[s]`` the sample whose base is the same to the bit (its first occurrence). A
    transition is bad (bad[t] set; bad must start False) when a segment of a sample is not
    clear (``segments_clear_kernel``'s verdict); each distinct base is checked once, and a
    transition known bad is not checked further."""
    base_state = np.zeros(owner.shape[0], np.int8)  # 0 unknown, 1 clear, 2 not clear
    sure = np.empty(_MAX_PIECES, np.bool_)
    for s in range(owner.shape[0]):
        t = owner[s]
        if bad[t]:
            continue
        r = base_of[s]
        if base_state[r] == 0:
            clear = _rows_clear(
                d, h, ox, oy, bmax, level, bs, a, b, r * per, r * per + n_base, eps, tol, sure
            )
            base_state[r] = 1 if clear else 2
        if base_state[r] == 2 or not _rows_clear(
            d, h, ox, oy, bmax, level, bs, a, b, s * per + n_base, (s + 1) * per, eps, tol, sure
        ):
            bad[t] = True


_TRACE_PAD = 1.0e-7  # m: far above the tolerance of a vertex of _tilted_cell (~1e-9 m)
_WRAP_TURNS = 4.0 * np.pi  # |angle| up to which ``_tilted_cell`` wraps by whole turns


@njit(cache=True, inline="always")
def _tilted_normals(
    a_0: np.ndarray, a_1: np.ndarray, det: np.ndarray, idet: np.ndarray, unit: np.ndarray
) -> None:
    """The cell-independent terms of ``_tilted_cell``: writes det (10,), the determinants of
    the half-plane normals (a_0, a_1) (5,) pair by pair (ii < jj), idet (10,) their
    reciprocals, and unit (5, 3): each normal divided by its length, and the length itself
    (0 for a normal of (nearly) zero length: no circle crossings)."""
    m = 0
    for ii in range(5):
        for jj in range(ii + 1, 5):
            det[m] = a_0[ii] * a_1[jj] - a_1[ii] * a_0[jj]
            idet[m] = 1.0 / det[m] if abs(det[m]) > 1e-12 else 0.0
            m += 1
    for ii in range(5):
        ni = np.hypot(a_0[ii], a_1[ii])
        if ni > 1e-12:
            unit[ii, 0] = a_0[ii] / ni
            unit[ii, 1] = a_1[ii] / ni
            unit[ii, 2] = ni
        else:
            unit[ii, 0] = 0.0
            unit[ii, 1] = 0.0
            unit[ii, 2] = 0.0


@njit(cache=True, inline="always")
def _plane_misses(
    cx: float,
    cy: float,
    hx: float,
    hy: float,
    dd: float,
    nx: float,
    ny: float,
    nz: float,
    ll: float,
    trace: float,
) -> bool:
    """Whether the column over the rectangle centred at (cx, cy) (relative to the pivot),
    of half sides hx, hy and top dd, certainly has no point of the plane through the pivot
    with normal (nx, ny, nz) within the disc of squared radius ll (so ``_tilted_cell`` finds
    no vertex): every point of the rectangle has |nx x + ny y| > ``trace`` (see the
    kernel), or the plane's height over it, linear, is everywhere above the column's top
    or outside the ball. Padded by _TRACE_PAD in position, far above the vertices'
    tolerances. The trace test holds for any plane axes; the ball's needs them orthonormal
    (|q| is the disc's radius then), as the kernel's are (a rotation's columns)."""
    if abs(cx * nx + cy * ny) - (hx + _TRACE_PAD) * abs(nx) - (hy + _TRACE_PAD) * abs(ny) > trace:
        return True
    ex = max(abs(cx) - hx, 0.0)
    ey = max(abs(cy) - hy, 0.0)
    near2 = ex * ex + ey * ey  # the rectangle's nearest horizontal distance, squared
    if near2 > ll * (1.0 + 1e-9) + _TRACE_PAD:
        return True
    if abs(nz) < 1e-6:
        return False  # a (nearly) vertical plane: its height over the rectangle is unbounded
    spread = (abs(nx) * hx + abs(ny) * hy) / abs(nz)
    z_c = -(nx * cx + ny * cy) / nz
    pad = _TRACE_PAD * (1.0 + (abs(nx) + abs(ny)) / abs(nz)) + 1e-8 * abs(dd)
    z_lo, z_hi = z_c - spread - pad, z_c + spread + pad
    reach = np.sqrt(max(ll - near2, 0.0)) * (1.0 + 1e-9) + _TRACE_PAD
    return z_lo > dd or z_lo > reach or z_hi < -reach


@njit(cache=True, inline="always")
def _tilted_cell(
    cx: float,
    cy: float,
    hx: float,
    hy: float,
    dd: float,
    ll: float,
    centre: float,
    normals: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    scratch: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
) -> tuple[bool, float, float, bool]:
    """The column over the rectangle centred at (cx, cy) (relative to the pivot), of half
    sides hx, hy and top dd, cut by the plane whose half-plane normals are a_0, a_1, within
    the disc of squared radius ll: whether any vertex is in it, and the vertices' largest and
    smallest angle relative to ``centre`` (made continuous when they straddle the back),
    and whether they did straddle. ``normals`` holds a_0, a_1 and the cell-independent
    det, idet (10,) and unit (5, 3): the normals' pairwise determinants, their reciprocals
    and the unit normals with their lengths (``_tilted_normals``); ``scratch`` holds bb (5,),
    px, py, cand and rel (20,)."""
    a_0, a_1, det, idet, unit = normals
    bb, px, py, cand, rel = scratch
    tol = 1e-9
    bb[0] = hx - cx
    bb[1] = cx + hx
    bb[2] = hy - cy
    bb[3] = cy + hy
    bb[4] = dd
    m = 0
    for ii in range(5):
        for jj in range(ii + 1, 5):
            if abs(det[m]) > 1e-12:
                vx = (bb[ii] * a_1[jj] - bb[jj] * a_1[ii]) * idet[m]
                vy = (a_0[ii] * bb[jj] - a_0[jj] * bb[ii]) * idet[m]
                px[m] = vx
                py[m] = vy
                cand[m] = vx * vx + vy * vy <= ll * (1 + 1e-12)
            else:
                px[m] = 0.0
                py[m] = 0.0
                cand[m] = False
            m += 1
    for ii in range(5):
        ni = unit[ii, 2]
        if ni > 1e-12:
            d0 = bb[ii] / ni
            x0 = unit[ii, 0] * d0
            y0 = unit[ii, 1] * d0
            rr = ll - d0 * d0
            sq = np.sqrt(max(rr, 0.0))
            tx, ty = -unit[ii, 1], unit[ii, 0]
            px[10 + ii] = x0 + sq * tx
            py[10 + ii] = y0 + sq * ty
            px[15 + ii] = x0 - sq * tx
            py[15 + ii] = y0 - sq * ty
            cand[10 + ii] = rr >= 0
            cand[15 + ii] = rr >= 0
        else:
            cand[10 + ii] = False
            cand[15 + ii] = False
    any_c = False
    rmax = -np.inf
    rmin = np.inf
    for q in range(20):
        if not cand[q]:
            continue
        for jj in range(5):
            if a_0[jj] * px[q] + a_1[jj] * py[q] > bb[jj] + tol * (1 + abs(bb[jj])):
                cand[q] = False
                break
        if not cand[q]:
            continue
        r = np.arctan2(py[q], px[q]) - centre
        # into [-pi, pi], what arctan2(sin r, cos r) gives (-pi stays -pi), to rounding and
        # without its three transcendental calls: by whole turns where that takes at most
        # two; a huge or non-finite r (a huge or infinite range) by arctan2 itself
        if abs(r) <= _WRAP_TURNS:
            while r > np.pi:
                r -= 2.0 * np.pi
            while r < -np.pi:
                r += 2.0 * np.pi
        else:
            r = np.arctan2(np.sin(r), np.cos(r))
        rel[q] = r
        any_c = True
        rmax = max(rmax, r)
        rmin = min(rmin, r)
    straddle = any_c and rmax > 0.5 * np.pi and rmin < -0.5 * np.pi
    if straddle:
        rmax = -np.inf
        rmin = np.inf
        for q in range(20):
            if cand[q]:
                r = rel[q] + 2 * np.pi if rel[q] < 0 else rel[q]
                rmax = max(rmax, r)
                rmin = min(rmin, r)
    return any_c, rmax, rmin, straddle


@njit(cache=True, nogil=True, error_model="numpy")
def tilted_first_contact_kernel(
    d: np.ndarray,
    h: float,
    ox: float,
    oy: float,
    bmax: np.ndarray,
    bs: int,
    prune: bool,
    p: np.ndarray,
    e1: np.ndarray,
    e2: np.ndarray,
    length: float,
    lower: np.ndarray,
    upper: np.ndarray,
    out: np.ndarray,
) -> None:
    """``shared.contact.tilted_first_contact`` for pivots p (N, 3) with plane axes e1, e2
    (N, 3) and angle ranges lower, upper (N,); writes out (N,).

    ``bmax`` holds the highest D of each bs x bs block of cells (``shared.contact.block_max``).
    The result is the maximum over the kept cells' contributions, so cells may be visited in
    any order: block by block, the blocks first whose column (the block's rectangle up to its
    highest D, grown by 1e-6 m, in a disc grown by 1e-6) has the largest vertex angle, which
    bounds the angle of every cell in it; stopping when no block left can raise the maximum
    nor reach ``upper``. Blocks near the pivot, or whose vertices span nearly a half turn or
    come near the back of the range, are never skipped. The blocks and cells whose column
    certainly misses the part of the plane within the disc are (``_plane_misses``: a vertex
    in the disc would have to lie near the plane's trace, below the column's top and in the
    ball). ``prune`` False visits every cell (the tests' reference for the pruning).

    Meant for finite ranges narrower than a half turn (the flippers'). A vertex exactly at
    ``upper`` (a contact there blocks) or exactly at the back of the range is a tie that
    rounding decides, here as in the reference: such ties may come out differently
    (blocked or not, found or not) from the reference's."""
    n = p.shape[0]
    w = int(np.ceil((length + h) / h)) + 1
    dcx = np.empty(4)
    dcy = np.empty(4)
    # np.linspace(0, pi, 4, endpoint=False) is exactly k * (pi / 4)
    step = np.pi / 4.0
    for k in range(4):
        ang = k * step
        dcx[k] = np.cos(ang)
        dcy[k] = np.sin(ang)
    a_0 = np.empty(5)
    a_1 = np.empty(5)
    det = np.empty(10)
    idet = np.empty(10)
    unit = np.empty((5, 3))
    bb = np.empty(5)
    px = np.empty(20)
    py = np.empty(20)
    cand = np.empty(20, np.bool_)
    rel = np.empty(20)
    scratch = (bb, px, py, cand, rel)
    half = 0.5 * h
    ll = length * length
    grow = 1e-6
    ll_block = (length + grow) * (length + grow)
    reach = np.empty(4)
    brows, bcols = bmax.shape
    nb_max = (2 * w // bs + 2) ** 2
    b_bound = np.empty(nb_max)
    b_row = np.empty(nb_max, np.intp)
    b_col = np.empty(nb_max, np.intp)
    row_lo = np.empty(2 * w + 1, np.intp)
    row_hi = np.empty(2 * w + 1, np.intp)
    for i in range(n):
        pxi, pyi, pzi = p[i, 0], p[i, 1], p[i, 2]
        a1x, a1y, a1z = e1[i, 0], e1[i, 1], e1[i, 2]
        a2x, a2y, a2z = e2[i, 0], e2[i, 1], e2[i, 2]
        for k in range(4):
            m1 = a1x * dcx[k] + a1y * dcy[k]
            m2 = a2x * dcx[k] + a2y * dcy[k]
            reach[k] = length * np.hypot(m1, m2) + h * 0.75
        r0 = int(np.rint((pyi - oy) / h))
        c0 = int(np.rint((pxi - ox) / h))
        centre = 0.5 * (lower[i] + upper[i])
        lo_r = lower[i] - centre
        hi_r = upper[i] - centre
        # half-plane normals do not depend on the cell
        a_0[0], a_1[0] = -a1x, -a2x
        a_0[1], a_1[1] = a1x, a2x
        a_0[2], a_1[2] = -a1y, -a2y
        a_0[3], a_1[3] = a1y, a2y
        a_0[4], a_1[4] = a1z, a2z
        _tilted_normals(a_0, a_1, det, idet, unit)
        normals = (a_0, a_1, det, idet, unit)
        # the plane's normal: a point q of the plane within the disc has
        # |nx qx + ny qy| = |nz qz| <= |nz| length hypot(e1z, e2z), so a cell whose square
        # is farther from the plane's trace (padded far above the vertices' tolerances) has
        # no vertex in the disc
        nxp = a1y * a2z - a1z * a2y
        nyp = a1z * a2x - a1x * a2z
        nzp = a1x * a2y - a1y * a2x
        trace = abs(nzp) * length * np.hypot(a1z, a2z) * (1.0 + 1e-9) + _TRACE_PAD
        band = trace + (half + _TRACE_PAD) * (abs(nxp) + abs(nyp))  # a cell's centre's
        # the prefilter's octagon (and, pruning, that band), per row: only columns they may
        # keep are visited
        for dr in range(-w, w + 1):
            cy = oy + (r0 + dr) * h - pyi
            xlo, xhi = -np.inf, np.inf
            for k in range(4):
                xlo, xhi = _restrict(xlo, xhi, dcx[k], cy * dcy[k], -reach[k], reach[k])
            if prune:
                xlo, xhi = _restrict(xlo, xhi, nxp, cy * nyp, -band, band)
            lo, hi = _col_range(xlo, xhi, pxi, ox, h, c0, w)
            row_lo[dr + w] = lo
            row_hi[dr + w] = hi
        # the blocks meeting those cells, each with a bound on its cells' angles
        nb = 0
        for br in range((r0 - w) // bs, (r0 + w) // bs + 1):
            ra, rb = _block_rows(br, bs, r0, w)
            cmin, cmax = _row_span(row_lo, row_hi, ra, rb, r0, c0, w)
            if cmin > cmax:
                continue
            for bc in range(cmin // bs, cmax // bs + 1):
                ca = max(bc * bs, cmin)
                cb = min(bc * bs + bs - 1, cmax)
                top = bmax[br, bc] if 0 <= br < brows and 0 <= bc < bcols else _BIG
                bound = np.inf
                near = (
                    abs(br * bs + 0.5 * (bs - 1) - r0) <= 0.5 * bs + 2
                    and abs(bc * bs + 0.5 * (bs - 1) - c0) <= 0.5 * bs + 2
                )
                if prune and not near:
                    x0 = ox + ca * h - pxi - half
                    x1 = ox + cb * h - pxi + half
                    y0 = oy + ra * h - pyi - half
                    y1 = oy + rb * h - pyi + half
                    if _plane_misses(
                        0.5 * (x0 + x1),
                        0.5 * (y0 + y1),
                        0.5 * (x1 - x0) + grow,
                        0.5 * (y1 - y0) + grow,
                        top - pzi + grow,
                        nxp,
                        nyp,
                        nzp,
                        ll_block,
                        trace,
                    ):
                        continue  # no cell of the block has a vertex in the disc
                    any_c, rmax, rmin, straddle = _tilted_cell(
                        0.5 * (x0 + x1),
                        0.5 * (y0 + y1),
                        0.5 * (x1 - x0) + grow,
                        0.5 * (y1 - y0) + grow,
                        top - pzi + grow,
                        ll_block,
                        centre,
                        normals,
                        scratch,
                    )
                    if not any_c:
                        continue  # no cell of the block has a vertex in the disc
                    # a convex set missing the pivot spans less than a half turn, from one
                    # vertex to another: when the vertices span less (and keep off the back),
                    # that is the set's span, and its cells' angles lie in it
                    if (
                        not straddle
                        and rmax - rmin < np.pi - 1e-3
                        and rmin > -np.pi + 1e-3
                        and rmax < np.pi - 1e-3
                    ):
                        bound = rmax + 1e-7
                b_bound[nb] = bound
                b_row[nb] = br
                b_col[nb] = bc
                nb += 1
        order = np.argsort(-b_bound[:nb])
        best = -np.inf
        for t in range(nb):
            j = order[t]
            if best == np.inf:
                break
            bound = b_bound[j]
            if bound < hi_r and (bound < lo_r or bound + centre <= best):
                break  # neither this block nor any later one can change the maximum
            br, bc = b_row[j], b_col[j]
            ra, rb = _block_rows(br, bs, r0, w)
            for row in range(ra, rb + 1):
                dr = row - r0
                cy = oy + row * h - pyi
                col_lo = max(row_lo[dr + w], bc * bs)
                col_hi = min(row_hi[dr + w], bc * bs + bs - 1)
                for col in range(col_lo, col_hi + 1):
                    dc = col - c0
                    if abs(dr) <= 1 and abs(dc) <= 1:
                        continue
                    cx = ox + col * h - pxi
                    keep = True
                    for k in range(4):
                        if abs(cx * dcx[k] + cy * dcy[k]) > reach[k]:
                            keep = False
                            break
                    if not keep:
                        continue
                    dd = _lookup(d, row, col) - pzi
                    if prune and _plane_misses(cx, cy, half, half, dd, nxp, nyp, nzp, ll, trace):
                        continue
                    any_c, rmax, rmin, _ = _tilted_cell(
                        cx, cy, half, half, dd, ll, centre, normals, scratch
                    )
                    if not any_c:
                        continue
                    if rmax >= hi_r and rmin <= hi_r:
                        best = np.inf
                    elif rmax < hi_r and rmax >= lo_r:
                        best = max(best, rmax + centre)
        out[i] = best


@njit(cache=True, inline="always")
def _roll_row_cols(
    yc: float,
    uhx: float,
    uhy: float,
    vx: float,
    vy: float,
    slack: float,
    base_length: float,
    width: float,
    eps: float,
    pxi: float,
    ox: float,
    h: float,
    c0: int,
    w: int,
) -> tuple[int, int]:
    """The columns of one row the rolled rectangle's horizontal sweep may keep."""
    xlo, xhi = _restrict(-np.inf, np.inf, uhx, yc * uhy, -slack, base_length + slack)
    xlo, xhi = _restrict(xlo, xhi, vx, yc * vy, eps - h, width + h)
    return _col_range(xlo, xhi, pxi, ox, h, c0, w)


_ROLL_SKIP_MAX = 1.2  # radians: below this |angle|, tan's slope keeps _ROLL_SKIP_REL ample
_ROLL_SKIP_REL = 1.0e-10  # relative margin of _below_angle, far above rounding (1e-16)


@njit(cache=True, inline="always")
def _below_angle(y: float, x: float, tan_best: float) -> bool:
    """Whether atan2(y, x), x > 0, is certainly below the angle whose tangent is
    ``tan_best`` (|angle| <= _ROLL_SKIP_MAX; NaN: never): y / x below tan_best by the relative
    margin _ROLL_SKIP_REL puts the angle below by about _ROLL_SKIP_REL |angle| / 4, far more
    than atan2, tan and the product round, so the computed atan2 is below the computed
    angle (or equal when both are zero: a tie, which never raises a maximum either)."""
    lim = x * tan_best
    return y < lim - abs(lim) * _ROLL_SKIP_REL


_CELL_PAD = 1.0e-12  # m: far above the rounding of a sub-sample's n0 and vt (~1e-17 m)


@njit(cache=True, inline="always")
def _cell_outside(
    xc: float,
    yc: float,
    dz: float,
    ux: float,
    uy: float,
    uz: float,
    nx: float,
    ny: float,
    nz: float,
    inv_nz: float,
    hx: float,
    hy: float,
    base_length: float,
    width: float,
) -> bool:
    """Whether every sub-sample in the box centred at (xc, yc) (relative to P), of half
    sides hx, hy, under column tops at most ``dz`` fails the roll kernel's own "top >=
    bottom": the column must reach the swept cylinder's lower surface, z >= z_lo >=
    (-width - n0) / nz, and hold a z in it whose along coordinate a0 + z uz is in
    [0, base_length]. n0 and a0 are linear in the position: bounded over the box, padded
    far above their rounding. Requires nz > 0; inv_nz = 1 / nz."""
    n_hi = xc * nx + yc * ny + hx * abs(nx) + hy * abs(ny)
    z_lo = (-width - n_hi) * inv_nz
    z_lo -= 1e-9 * (1.0 + abs(z_lo))
    if dz < z_lo:
        return True  # the column ends below the cylinder
    a_c = xc * ux + yc * uy
    a_pad = hx * abs(ux) + hy * abs(uy)
    za, zb = z_lo * uz, dz * uz
    a_lo = a_c - a_pad + min(za, zb)
    a_hi = a_c + a_pad + max(za, zb)
    pad = 1e-9 + 1e-12 * (abs(a_c) + abs(za) + abs(zb))
    return a_hi < -pad or a_lo > base_length + pad


@njit(cache=True, inline="always")
def _cell_below(
    xc: float,
    yc: float,
    dz: float,
    nx: float,
    ny: float,
    nz: float,
    vx: float,
    vy: float,
    hx: float,
    hy: float,
    best: float,
    tan_best: float,
) -> bool:
    """Whether no sub-sample in the box centred at (xc, yc) (relative to P), of half sides
    hx, hy, under column tops at most ``dz`` can change the roll kernel's maximum ``best``
    (tan ``tan_best``), as each one's own checks would find: its y_top is at most
    y = n0 + dz nz, and

    - y <= 0 everywhere in the box while best >= 0 (the sub-samples' tie rule), or
    - y - vt tan_best + |vt tan_best| _ROLL_SKIP_REL < 0 (``_below_angle``) everywhere in
      it: y - vt tan_best and vt are linear in the position.

    The bounds are padded by _CELL_PAD, far above their rounding. Requires nz > 0."""
    n_c = xc * nx + yc * ny + dz * nz
    if best >= 0.0 and n_c + hx * abs(nx) + hy * abs(ny) + _CELL_PAD <= 0.0:
        return True
    if math.isnan(tan_best):
        return False
    gx = nx - tan_best * vx
    gy = ny - tan_best * vy
    vt_c = xc * vx + yc * vy
    g_hi = n_c - vt_c * tan_best + hx * abs(gx) + hy * abs(gy) + _CELL_PAD
    rel = (abs(vt_c) + hx * abs(vx) + hy * abs(vy)) * abs(tan_best) * _ROLL_SKIP_REL
    return g_hi + rel < 0.0


@njit(cache=True, inline="always")
def _atan2_bound(y_hi: float, x_lo: float, x_hi: float) -> float:
    """An upper bound of atan2(y, x) over y <= y_hi and 0 < x_lo <= x <= x_hi."""
    if y_hi >= 0.0:
        return np.arctan2(y_hi, x_lo) + 1e-9
    return np.arctan2(y_hi, x_hi) + 1e-9


@njit(cache=True, nogil=True, error_model="numpy")
def roll_first_contact_kernel(
    d: np.ndarray,
    h: float,
    ox: float,
    oy: float,
    bmax: np.ndarray,
    bs: int,
    prune: bool,
    p: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    base_length: float,
    width: float,
    upper: np.ndarray,
    eps: float,
    out: np.ndarray,
) -> None:
    """``shared.contact.roll_first_contact`` for reference S2s p (N, 3), axes u (N, 3),
    across vectors v (N, 3) and upper limits (N,); writes out (N,).

    ``bmax`` (ceil(rows / bs), ceil(cols / bs)) holds the highest D of each bs x bs block of
    cells (``shared.contact.block_max``). The result is the maximum over every kept cell's
    sub-samples, so the cells may be visited in any order: block by block, the blocks with
    the highest bound on their elevation first, stopping when no block left can raise the
    maximum (nor reach ``upper``, where a contact blocks). The bound holds for every
    sub-sample of the block, with a margin far above rounding: the same cells decide. A
    block, and within a visited block a cell, all of whose sub-samples are outside the
    swept solid (``_cell_outside``) or certainly below the maximum so far (``_cell_below``)
    is skipped, and so is a sub-sample certainly below it (``_below_angle``): each skip is
    one the sub-samples' own checks would make, so the result is the same to the bit.
    ``prune`` False visits and evaluates every cell (the tests' reference for the pruning).
    """
    n = p.shape[0]
    radius = 0.5 * np.hypot(base_length, width) + h
    w = int(np.ceil(radius / h)) + 1
    inset = 0.5 * h * (1.0 - 1e-6)
    half = 0.5 * h
    sub_x = np.array([0.0, inset, inset, -inset, -inset])
    sub_y = np.array([0.0, inset, -inset, inset, -inset])
    brows, bcols = bmax.shape
    nb_max = (2 * w // bs + 2) ** 2
    b_bound = np.empty(nb_max)
    b_row = np.empty(nb_max, np.intp)
    b_col = np.empty(nb_max, np.intp)
    b_box = np.empty((nb_max, 5))  # a block's box: centre, half sides (relative to P), top
    row_lo = np.empty(2 * w + 1, np.intp)
    row_hi = np.empty(2 * w + 1, np.intp)
    for i in range(n):
        ux, uy, uz = u[i, 0], u[i, 1], u[i, 2]
        vx, vy, vz = v[i, 0], v[i, 1], v[i, 2]
        nx = vy * uz - vz * uy
        ny = vz * ux - vx * uz
        nz = vx * uy - vy * ux
        if nz < 0:
            nx, ny, nz = -nx, -ny, -nz
        pxi, pyi, pzi = p[i, 0], p[i, 1], p[i, 2]
        cxw = pxi + 0.5 * base_length * ux + 0.5 * width * vx
        cyw = pyi + 0.5 * base_length * uy + 0.5 * width * vy
        r0 = int(np.rint((cyw - oy) / h))
        c0 = int(np.rint((cxw - ox) / h))
        un = max(np.sqrt(ux * ux + uy * uy), 1e-12)
        uhx, uhy = ux / un, uy / un
        slack = width * abs(uz) + h
        up = upper[i]
        flat = abs(uz) < 1e-12
        inv_nz = 1.0 / nz
        cell_skip = prune and nz > 1e-9 and eps > 0.0
        inv_uz = 1.0 / uz if not flat else 0.0
        # the columns each row may keep (as the plain row by row scan visits them)
        for dr in range(-w, w + 1):
            yc = oy + (r0 + dr) * h - pyi
            lo, hi = _roll_row_cols(
                yc, uhx, uhy, vx, vy, slack, base_length, width, eps, pxi, ox, h, c0, w
            )
            row_lo[dr + w] = lo
            row_hi[dr + w] = hi
        # the blocks meeting those cells, each with a bound on its sub-samples' elevation
        nb = 0
        br_lo = (r0 - w) // bs
        br_hi = (r0 + w) // bs
        for br in range(br_lo, br_hi + 1):
            ra, rb = _block_rows(br, bs, r0, w)
            cmin, cmax = _row_span(row_lo, row_hi, ra, rb, r0, c0, w)
            if cmin > cmax:
                continue
            for bc in range(cmin // bs, cmax // bs + 1):
                ca = max(bc * bs, cmin)
                cb = min(bc * bs + bs - 1, cmax)
                top = bmax[br, bc] if 0 <= br < brows and 0 <= bc < bcols else _BIG
                bound = np.inf
                if prune and nz > 1e-9 and eps > 0.0:
                    # the block's sub-samples lie in this box (relative to P)
                    x0 = ox + ca * h - pxi - half
                    x1 = ox + cb * h - pxi + half
                    y0 = oy + ra * h - pyi - half
                    y1 = oy + rb * h - pyi + half
                    n_hi = max(x0 * nx, x1 * nx) + max(y0 * ny, y1 * ny)
                    v_lo = min(x0 * vx, x1 * vx) + min(y0 * vy, y1 * vy) - 1e-9
                    v_hi = max(x0 * vx, x1 * vx) + max(y0 * vy, y1 * vy) + 1e-9
                    x_lo = max(v_lo, eps)
                    x_hi = min(v_hi, width + 1e-8)
                    if x_hi < x_lo or v_hi < eps:
                        continue  # no sub-sample of the block is across the axis enough
                    # e_hi = atan2(n0 + top nz, vt) with top <= D - pz
                    y_hi = n_hi + (top - pzi) * nz + 1e-9
                    bound = _atan2_bound(y_hi, x_lo, x_hi)
                    bxc, byc = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
                    bhx, bhy = 0.5 * (x1 - x0), 0.5 * (y1 - y0)
                    if cell_skip and _cell_outside(
                        bxc,
                        byc,
                        top - pzi,
                        ux,
                        uy,
                        uz,
                        nx,
                        ny,
                        nz,
                        inv_nz,
                        bhx,
                        bhy,
                        base_length,
                        width,
                    ):
                        continue  # no sub-sample of the block is in the swept solid
                    b_box[nb, 0], b_box[nb, 1], b_box[nb, 2], b_box[nb, 3] = bxc, byc, bhx, bhy
                    b_box[nb, 4] = top - pzi
                b_bound[nb] = bound
                b_row[nb] = br
                b_col[nb] = bc
                nb += 1
        order = np.argsort(-b_bound[:nb])
        best = -np.inf
        tan_best = np.nan  # tan(best) while |best| <= _ROLL_SKIP_MAX, else NaN: no skipping
        for t in range(nb):
            j = order[t]
            if best == np.inf:
                break
            if b_bound[j] < up and b_bound[j] <= best:
                break  # neither this block nor any later one can change the maximum
            if cell_skip and _cell_below(
                b_box[j, 0],
                b_box[j, 1],
                b_box[j, 4],
                nx,
                ny,
                nz,
                vx,
                vy,
                b_box[j, 2],
                b_box[j, 3],
                best,
                tan_best,
            ):
                continue  # nor this block's sub-samples; a later block's may
            br, bc = b_row[j], b_col[j]
            ra, rb = _block_rows(br, bs, r0, w)
            for row in range(ra, rb + 1):
                yc = oy + row * h - pyi
                col_lo = max(row_lo[row - r0 + w], bc * bs)
                col_hi = min(row_hi[row - r0 + w], bc * bs + bs - 1)
                for col in range(col_lo, col_hi + 1):
                    xc = ox + col * h - pxi
                    along = xc * uhx + yc * uhy
                    across = xc * vx + yc * vy
                    if not (
                        along >= -slack
                        and along <= base_length + slack
                        and across >= eps - h
                        and across <= width + h
                    ):
                        continue
                    dz = _lookup(d, row, col) - pzi
                    if cell_skip and (
                        _cell_outside(
                            xc,
                            yc,
                            dz,
                            ux,
                            uy,
                            uz,
                            nx,
                            ny,
                            nz,
                            inv_nz,
                            inset,
                            inset,
                            base_length,
                            width,
                        )
                        or _cell_below(xc, yc, dz, nx, ny, nz, vx, vy, inset, inset, best, tan_best)
                    ):
                        continue  # no sub-sample of the cell can change the maximum
                    for s in range(5):
                        lx = xc + sub_x[s]
                        ly = yc + sub_y[s]
                        vt = lx * vx + ly * vy
                        a0 = lx * ux + ly * uy
                        n0 = lx * nx + ly * ny
                        m = np.sqrt(max(width * width - vt * vt, 0.0))
                        z_hi = min(dz, (m - n0) * inv_nz)
                        z_lo = (-m - n0) * inv_nz
                        if flat:
                            a_ok = a0 >= 0 and a0 <= base_length
                            za_lo = -np.inf if a_ok else np.inf
                            za_hi = np.inf if a_ok else -np.inf
                        else:
                            za1 = (0.0 - a0) * inv_uz
                            za2 = (base_length - a0) * inv_uz
                            za_lo = min(za1, za2)
                            za_hi = max(za1, za2)
                        top = min(z_hi, za_hi)
                        bottom = max(z_lo, za_lo)
                        if not (vt > eps + _EDGE and vt <= width + _EDGE and top >= bottom):
                            continue
                        y_top = n0 + top * nz
                        if prune and _below_angle(y_top, vt, tan_best):
                            continue  # atan2(y_top, vt) < best: it cannot raise the maximum
                        if prune and y_top <= 0.0 and best >= 0.0:
                            # atan2(y_top, vt) <= 0 <= best < up (a finite best is below up):
                            # no change; on level ground every sub-sample ties here at 0
                            continue
                        e_hi = np.arctan2(y_top, vt)
                        if e_hi >= up:
                            e_lo = np.arctan2(n0 + bottom * nz, vt)
                            if e_lo <= up:
                                best = np.inf
                        else:
                            raised = max(best, e_hi)
                            if raised != best:
                                best = raised
                                tan_best = np.tan(best) if abs(best) <= _ROLL_SKIP_MAX else np.nan
        out[i] = best


VERTICAL_SLOTS = 8  # candidates kept per pivot by ``vertical_candidates_kernel``
_VERTICAL_NEAR = 1.0e-9  # radians: candidates this near the largest angle are kept


@njit(cache=True, inline="always")
def _keep_candidate(
    kind: np.ndarray,
    ys: np.ndarray,
    xs: np.ndarray,
    i: int,
    count: int,
    best: float,
    k: int,
    y: float,
    x: float,
) -> int:
    """Store candidate (k, y, x) of pivot i in its next slot (unless already stored),
    dropping first the stored ones that are no longer within _VERTICAL_NEAR of ``best``;
    -1 when the slots are full."""
    for s in range(count):
        if kind[i, s] == k and ys[i, s] == y and xs[i, s] == x:
            return count
    if count == kind.shape[1]:
        kept = 0
        for s in range(count):
            if kind[i, s] == 1:
                ang = math.atan2(ys[i, s], xs[i, s])
            elif kind[i, s] == 3:
                ang = 0.0
            else:
                ang = math.acos(xs[i, s])
            if ang >= best - _VERTICAL_NEAR:
                kind[i, kept], ys[i, kept], xs[i, kept] = kind[i, s], ys[i, s], xs[i, s]
                kept += 1
        for s in range(kept, count):
            kind[i, s] = 0
        count = kept
        if count == kind.shape[1]:
            return -1
    kind[i, count], ys[i, count], xs[i, count] = k, y, x
    return count + 1


@njit(cache=True, nogil=True)
def vertical_candidates_kernel(
    d: np.ndarray,
    h: float,
    ox: float,
    oy: float,
    p: np.ndarray,
    direction: np.ndarray,
    t_lo: float,
    lengths: np.ndarray,
    n_lines: int,
    kind: np.ndarray,
    ys: np.ndarray,
    xs: np.ndarray,
    overflow: np.ndarray,
) -> None:
    """The cells of ``shared.contact.vertical_first_contact_numpy`` walked in order, each
    giving, by the reference's floating-point operations, a candidate elevation: arctan2(y, x)
    (kind 1), arccos(x) (kind 2) or arctan2(0, x > 0) = 0 exactly (kind 3, stored once:
    level ground gives it for every cell). Only the candidates within _VERTICAL_NEAR of the largest
    (by the C library's atan2 and acos) are kept: numpy's own arctan2 and arccos, which may
    differ from the C library's in the last bit, then decide between them
    (``shared.contact.vertical_first_contact``), so that the result is the reference's.

    p: (N, 3) pivots, direction: (N, 2) unit vectors, the ground tracks (t_lo, lengths]
    (N,); ``n_lines`` crossings per axis, as the reference has them for the longest (more
    than a track needs change nothing: crossings past its end are not reached). Writes
    kind (N, S) (0 = empty slot), ys (N, S), xs (N, S) and overflow (N,): more than S
    candidates near the largest (the caller uses the reference for those pivots)."""
    n = p.shape[0]
    for i in range(n):
        length = lengths[i]
        ll = length * length
        for s in range(kind.shape[1]):
            kind[i, s] = 0
        overflow[i] = False
        px, py, pz = p[i, 0], p[i, 1], p[i, 2]
        dx, dy = direction[i, 0], direction[i, 1]
        cx0, sx, cmx = _first_crossing(px, dx, ox, h)
        cy0, sy, cmy = _first_crossing(py, dy, oy, h)
        kx, ky = 0, 0
        tx = _crossing(cx0, sx, cmx, kx, px, ox, h) if n_lines > 0 else np.inf
        ty = _crossing(cy0, sy, cmy, ky, py, oy, h) if n_lines > 0 else np.inf
        # the sorted, clipped crossings of the reference: t_lo, the crossings, then t_hi
        t_prev = t_lo
        done = False
        count = 0
        best = -np.inf
        while not done:
            if tx <= ty:
                t_next = tx
                kx += 1
                tx = _crossing(cx0, sx, cmx, kx, px, ox, h) if kx < n_lines else np.inf
            else:
                t_next = ty
                ky += 1
                ty = _crossing(cy0, sy, cmy, ky, py, oy, h) if ky < n_lines else np.inf
            if t_next >= length or t_next == np.inf:
                t_next = length
                done = True
            if t_next < t_lo:
                t_next = t_lo
            t_in, t_out = t_prev, t_next
            t_prev = t_next
            if not t_out > t_in + 1e-12:
                continue
            mid = 0.5 * (t_in + t_out)
            col = int(np.rint((px + mid * dx - ox) / h))
            row = int(np.rint((py + mid * dy - oy) / h))
            delta = _lookup(d, row, col) - pz
            reach = t_in * t_in + delta * delta <= ll
            if delta >= 0:
                if reach and delta == 0.0 and t_in > 0.0:
                    k, y, x = 3, 0.0, 0.0  # level ground: exactly 0 (any arctan2)
                    ang = 0.0
                elif reach:
                    k, y, x = 1, delta, t_in
                    ang = math.atan2(y, x)
                else:
                    k, y, x = 2, 0.0, min(max(t_in / length, -1.0), 1.0)
                    ang = math.acos(x)
            elif reach:
                u_star = min(t_out, math.sqrt(max(ll - delta * delta, 0.0)))
                k, y, x = 1, delta, u_star
                ang = math.atan2(y, x)
            else:
                continue
            if ang < best - _VERTICAL_NEAR:
                continue
            best = max(best, ang)
            count = _keep_candidate(kind, ys, xs, i, count, best, k, y, x)
            if count < 0:
                overflow[i] = True
                break


@njit(cache=True, nogil=True)
def cost_terms_kernel(
    d: np.ndarray,
    h: float,
    ox: float,
    oy: float,
    o: np.ndarray,
    xb: np.ndarray,
    c: np.ndarray,
    out: np.ndarray,
) -> None:
    """``shared.contact.cost_terms``: for points o + c[t] xb (o, xb (N, 3), c (T,)), writes
    out (N, T) = (D - z)^2 at the nearest cell (``Grid.at``), NaN where unknown or outside;
    each term by the numpy form's operations in its order."""
    rows, cols = d.shape
    for i in range(o.shape[0]):
        for t in range(c.shape[0]):
            x = o[i, 0] + c[t] * xb[i, 0]
            y = o[i, 1] + c[t] * xb[i, 1]
            z = o[i, 2] + c[t] * xb[i, 2]
            fx = (x - ox) / h
            fy = (y - oy) / h
            out[i, t] = np.nan
            if abs(fx) < 1e15 and abs(fy) < 1e15:  # not finite or far off: outside
                col = int(np.rint(fx))
                row = int(np.rint(fy))
                if 0 <= row < rows and 0 <= col < cols:
                    r = d[row, col] - z
                    out[i, t] = r * r
