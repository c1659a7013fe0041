"""Exact hemispherical max-plus dilation of an elevation map (METHOD section 3).

For every cell q (distances between cell centres, in metres) the inflated map is::

    D(q) = max over cells p with |q - p| <= r of  h(p) + sqrt(r^2 - |q - p|^2)

i.e. the height of the top of a ball of radius ``r`` resting on the terrain above q.

Conventions
-----------
- The structuring element is the set of integer offsets (di, dj) with
  ``(di^2 + dj^2) * res^2 <= r^2 * (1 + 1e-9)`` (the tiny relative tolerance keeps exact
  boundary points), each with value ``c = sqrt(max(r^2 - (di^2 + dj^2) * res^2, 0))``.
  ``R`` below is the largest ``|di|`` of that set (``floor(r / res)`` up to the tolerance).
- Cells outside the grid do not exist: they contribute nothing (no zero padding).
- Unknown cells (NaN) block: every cell within ``r`` of a NaN cell (same offset set) is NaN in
  the output; the other cells are computed ignoring NaN cells.
- Every output value is ``fl(h(p) + c)`` for some p, maxed exactly, so the dense and the sparse
  paths (and :func:`update_inflated`) give bit-identical results.

Algorithms
----------
``dense``
    A loop over the offsets taking ``np.maximum`` of shifted slices of the -inf padded map.
    The four offsets (+-a, +-b) share one value, so they are folded: first
    ``C_b = max(h[., j + b], h[., j - b])``, then ``max(C_b[i + a], C_b[i - a]) + c``. The work is
    done in strips of rows that fit in the CPU cache; about 3/4 numpy passes per offset.
``sparse`` (branch and bound)
    ``M(q)``, the maximum of h over the (2R+1) x (2R+1) square around q, bounds every term:
    a cell is final once ``best(q) >= M(q) + c_k``, ``c_k`` the largest value not yet applied
    (rounding is monotonic, so then ``fl(h(p) + c_j) <= fl(M(q) + c_k) <= best(q)`` for every
    remaining term: exact). ``best`` starts at ``h + r``; the offsets are applied in descending
    ``c`` to the still active cells only, as flat indices into the padded map. Two refinements
    keep that cheap on piecewise-constant maps, where only a band near the edges is active:
    tiles whose ``min h + r >= max h around + c_1`` are skipped whole (``M`` and everything else
    is only computed in the other tiles, from per-tile sparse tables of square maxima), and
    each active cell skips the offsets inside the largest square around it that holds nothing
    higher than itself (those terms cannot beat ``h + r``).
``auto``
    Estimates the initially active fraction on a sample of rows (cheap) and uses ``dense`` when it
    exceeds 20 % (noisy maps, slopes); otherwise ``sparse``, which still falls back to ``dense``
    as soon as its exact active count exceeds 20 %.

Timings (one core, see ``benchmarks/bench_inflation.py``): the 800 x 800 step map at 3 mm
(429 offsets) in ~10 ms against ~365 ms for ``scipy.ndimage.grey_dilation``; a noisy
1000 x 1000 map at 1 cm (37 offsets) in ~18 ms against ~35 ms.
"""

from __future__ import annotations

import logging
from functools import lru_cache
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from shared.elevation import ElevationMap

__all__ = ["inflate", "inflate_map", "structuring_element", "update_inflated"]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]
Method = Literal["auto", "dense", "sparse"]

#: Relative tolerance on ``r^2`` so that offsets exactly on the sphere's rim count.
BOUNDARY_REL_TOL = 1e-9
#: ``auto`` uses the dense path above this initially active fraction.
AUTO_DENSE_FRACTION = 0.2
#: Rows sampled by ``auto`` to estimate the active fraction.
_AUTO_SAMPLE_ROWS = 16
#: Below this many output cells ``auto`` computes the exact active fraction (no sampling).
_AUTO_SAMPLE_MIN_CELLS = 65536
#: Target bytes of one strip's working set in the dense path (fits a 1-2 MB L2 cache).
_DENSE_STRIP_BYTES = 3 << 19
#: Bytes of the sparse path's per-batch tile tables.
_SPARSE_BATCH_BYTES = 2 << 20
#: The sparse path drops finished cells when at least this fraction of the active cells is done.
_SPARSE_DROP_FRACTION = 0.05


# --------------------------------------------------------------------------------------------
# validation


# cells: the largest radius the hemisphere may span (its element then has ~12.6 M offsets;
# the authors' 3 mm maps need 14)
MAX_RADIUS_CELLS = 2000


def _check_resolution_radius(resolution: float, radius: float) -> tuple[float, float]:
    try:
        res = float(resolution)
        rad = float(radius)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"resolution and radius must be numbers, got {resolution!r} and {radius!r}"
        ) from exc
    if not np.isfinite(res) or res <= 0.0:
        raise ValueError(f"resolution must be a finite number > 0 (m/cell), got {resolution!r}")
    if not np.isfinite(rad) or rad < 0.0:
        raise ValueError(f"radius must be a finite number >= 0 (m), got {radius!r}")
    if not np.isfinite(res * res):
        raise ValueError(f"resolution {res:g} m/cell is too large to compute with")
    if rad / res > MAX_RADIUS_CELLS:
        raise ValueError(
            f"the radius {rad:g} m is {rad / res:.3g} cells at the resolution {res:g} m/cell;"
            f" at most {MAX_RADIUS_CELLS} cells are supported (a coarser map is needed)"
        )
    return res, rad


def _as_heights(heights: NDArray[np.floating] | NDArray[np.integer], name: str) -> FloatArray:
    h = np.asarray(heights)
    if h.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array (rows=y, cols=x), got shape {h.shape}")
    if h.dtype == np.bool_ or not (
        np.issubdtype(h.dtype, np.floating) or np.issubdtype(h.dtype, np.integer)
    ):
        raise ValueError(f"{name} must be a real numeric array, got dtype {h.dtype}")
    return np.ascontiguousarray(h, dtype=np.float64)


def _nan_mask_checked(h: FloatArray, name: str) -> BoolArray | None:
    """NaN mask of ``h`` (None when there is no NaN); raise on +-inf.

    ``h``: (n, m) float64. Returns (n, m) bool or None.
    """
    if h.size == 0 or np.isfinite(h.sum()):  # one fast reduction in the common case
        return None
    nan = np.isnan(h)
    if np.count_nonzero(nan) != h.size - np.count_nonzero(np.isfinite(h)):
        raise ValueError(f"{name} contain infinite values (use NaN for unknown cells)")
    return nan if nan.any() else None


# --------------------------------------------------------------------------------------------
# structuring element


def structuring_element(resolution: float, radius: float) -> tuple[IntArray, IntArray, FloatArray]:
    """Offsets and values of the hemispherical structuring element.

    Parameters
    ----------
    resolution : float
        Metres per cell, > 0.
    radius : float
        Ball radius r in metres, finite and >= 0.

    Returns
    -------
    di, dj : (K,) intp
        Row and column offsets with ``(di^2 + dj^2) * res^2 <= r^2 * (1 + 1e-9)``.
    c : (K,) float64
        ``sqrt(max(r^2 - (di^2 + dj^2) * res^2, 0))``, sorted descending (ties by di, dj), so
        ``c[0] = r`` at offset (0, 0).

    Raises
    ------
    ValueError
        If resolution or radius is invalid.
    """
    res, rad = _check_resolution_radius(resolution, radius)
    r2 = rad * rad
    lim = r2 * (1.0 + BOUNDARY_REL_TOL)
    rmax = int(np.floor(rad / res)) + 1
    rng = np.arange(-rmax, rmax + 1, dtype=np.intp)
    gi, gj = np.meshgrid(rng, rng, indexing="ij")
    d2 = (gi * gi + gj * gj).astype(np.float64)
    inside = d2 * (res * res) <= lim
    di = gi[inside]
    dj = gj[inside]
    c = np.sqrt(np.maximum(r2 - d2[inside] * (res * res), 0.0))
    order = np.lexsort((dj, di, -c))
    return di[order], dj[order], c[order]


class _Element:
    """The structuring element arranged for both algorithms (internal)."""

    def __init__(self, resolution: float, radius: float) -> None:
        di, dj, c = structuring_element(resolution, radius)
        self.di, self.dj, self.c = di, dj, c
        self.R = int(np.max(np.abs(di)))
        self.count = int(di.size)
        # Groups of equal c, in descending c; group 0 is offset (0, 0) alone (c = r).
        starts = np.flatnonzero(np.r_[True, c[1:] != c[:-1]])
        ends = np.r_[starts[1:], c.size]
        cheb = np.maximum(np.abs(di), np.abs(dj))
        # For the sparse path: per group, its value and its offsets split by Chebyshev norm t
        # (ascending), as (t, di, dj) with the di, dj of that norm.
        self.groups: list[tuple[float, list[tuple[int, IntArray, IntArray]]]] = []
        for s, e in zip(starts, ends, strict=True):
            parts = [
                (int(t), di[s:e][cheb[s:e] == t], dj[s:e][cheb[s:e] == t])
                for t in np.unique(cheb[s:e])
            ]
            self.groups.append((float(c[s]), parts))
        # Dense plan: for each column offset b >= 0, the row offsets a >= 0 and values c(a, b);
        # each (a, b) stands for the (up to) four offsets (+-a, +-b).
        quad = (di >= 0) & (dj >= 0)
        self.plan: list[tuple[int, list[tuple[int, float]]]] = []
        for b in range(self.R + 1):
            sel = quad & (dj == b)
            pairs = sorted((int(a), float(v)) for a, v in zip(di[sel], c[sel], strict=True))
            if pairs:
                self.plan.append((b, pairs))
        self._flat: dict[int, list[list[tuple[int, IntArray]]]] = {}
        # Half-width of the element in each row offset a >= 0 (for the NaN mask dilation).
        self.half_width = [int(np.max(dj[di == a])) for a in range(self.R + 1)]

    def flat_offsets(self, width: int) -> list[list[tuple[int, IntArray]]]:
        """Per group, (Chebyshev norm t, flat offsets di * width + dj) in an array of that width."""
        offs = self._flat.get(width)
        if offs is None:
            offs = [[(t, gdi * width + gdj) for t, gdi, gdj in parts] for _, parts in self.groups]
            if len(self._flat) >= 8:
                self._flat.clear()
            self._flat[width] = offs
        return offs


@lru_cache(maxsize=32)
def _element(resolution: float, radius: float) -> _Element:
    """The (cached, read-only) structuring element of a resolution and radius."""
    el = _Element(resolution, radius)
    for a in (el.di, el.dj, el.c):
        a.setflags(write=False)
    return el


# --------------------------------------------------------------------------------------------
# padded sources


def _padded_source(h: FloatArray, nan: BoolArray | None, pad: int) -> FloatArray:
    """``h`` with NaN -> -inf, padded by ``pad`` cells of -inf on every side.

    ``h``: (n, m); ``nan``: (n, m) bool or None. Returns (n + 2 pad, m + 2 pad).
    """
    n, m = h.shape
    hp = np.empty((n + 2 * pad, m + 2 * pad))
    hp[:pad] = -np.inf
    hp[pad + n :] = -np.inf
    hp[pad : pad + n, :pad] = -np.inf
    hp[pad : pad + n, pad + m :] = -np.inf
    inner = hp[pad : pad + n, pad : pad + m]
    inner[...] = h
    if nan is not None:
        np.copyto(inner, -np.inf, where=nan)
    return hp


def _window_max_cols(a: FloatArray, size: int) -> FloatArray:
    """Max over windows of ``size`` consecutive columns ("valid" mode), by doubling.

    ``a``: (k, W) with W >= size. Returns (k, W - size + 1).
    """
    cur, w = a, 1
    while 2 * w <= size:
        cur = np.maximum(cur[:, :-w], cur[:, w:])
        w *= 2
    if w < size:
        cur = np.maximum(cur[:, : cur.shape[1] - (size - w)], cur[:, size - w :])
    return cur


# --------------------------------------------------------------------------------------------
# dense


def _inflate_dense(hp: FloatArray, el: _Element) -> FloatArray:
    """Dense max-plus dilation of a padded source (NaN-free, -inf = no cell).

    Parameters
    ----------
    hp : (n + 2R, m + 2R) float64
        Heights around the output window, -inf where there is no (known) cell.
    el : _Element
        The structuring element.

    Returns
    -------
    (n, m) float64
        ``out[i, j] = max_k hp[R + i + di_k, R + j + dj_k] + c_k``.
    """
    R = el.R
    n = hp.shape[0] - 2 * R
    m = hp.shape[1] - 2 * R
    out = np.empty((n, m))
    if n <= 0 or m <= 0:
        return out
    c0 = float(el.c[0])
    # strip height: source, C_b, tmp and out rows of one strip in about _DENSE_STRIP_BYTES
    row_bytes = 8 * (hp.shape[1] + 3 * m)
    strip = min(max(32, _DENSE_STRIP_BYTES // row_bytes - 2 * R), n)
    cbuf = np.empty((strip + 2 * R, m))
    tbuf = np.empty((strip, m))
    for s0 in range(0, n, strip):
        ns = min(strip, n - s0)
        src = hp[s0 : s0 + ns + 2 * R]
        o = out[s0 : s0 + ns]
        tmp = tbuf[:ns]
        np.add(src[R : R + ns, R : R + m], c0, out=o)
        for b, pairs in el.plan:
            if b == 0:
                cb = src[:, R : R + m]
            else:
                cb = cbuf[: ns + 2 * R]
                np.maximum(src[:, R + b : R + b + m], src[:, R - b : R - b + m], out=cb)
            for a, c in pairs:
                if a == 0:
                    if b == 0:
                        continue  # the (0, 0) term initialised ``o``
                    np.add(cb[R : R + ns], c, out=tmp)
                else:
                    np.maximum(cb[R + a : R + a + ns], cb[R - a : R - a + ns], out=tmp)
                    np.add(tmp, c, out=tmp)
                np.maximum(o, tmp, out=o)
    return out


# --------------------------------------------------------------------------------------------
# sparse (branch and bound)


def _estimate_active_fraction(hp: FloatArray, el: _Element) -> float:
    """Active fraction of the sparse path estimated on a sample of output rows.

    ``hp``: (n + 2R, m + 2R). Returns a fraction in [0, 1].
    """
    R = el.R
    n = hp.shape[0] - 2 * R
    m = hp.shape[1] - 2 * R
    if n <= 0 or m <= 0:
        return 0.0
    if len(el.groups) < 2:
        return 0.0
    rows = np.unique(np.linspace(0, n - 1, num=min(n, _AUTO_SAMPLE_ROWS)).round().astype(np.intp))
    v = hp[rows[:, None] + np.arange(2 * R + 1)].max(axis=1)  # (k, m + 2R) column maxima
    mq = _window_max_cols(v, 2 * R + 1)
    hq = hp[rows + R, R : R + m]
    active = (hq + el.c[0]) < (mq + el.groups[1][0])
    return float(np.count_nonzero(active)) / active.size


def _tile_size(R: int) -> int:
    """Tile edge of the sparse path's prefilter; must be >= R (3 x 3 tiles cover a halo)."""
    return max(16, 2 * R)


def _reduce_rows(a: FloatArray, ufunc: np.ufunc, lead: int, T: int, body: int) -> FloatArray:
    """Reduce ``a`` along axis 0 over the row pieces [0, lead), then blocks of T rows covering
    [lead, lead + body) (the last may be shorter), then [lead + body, len(a)); empty pieces
    are left out.

    ``a``: (N, W). Returns (pieces, W).
    """
    N, W = a.shape
    out = []
    if lead > 0:
        out.append(ufunc.reduce(a[:lead], axis=0, keepdims=True))
    nfull = body // T
    if nfull:
        out.append(ufunc.reduce(a[lead : lead + nfull * T].reshape(nfull, T, W), axis=1))
    if body - nfull * T > 0:
        out.append(ufunc.reduce(a[lead + nfull * T : lead + body], axis=0, keepdims=True))
    if lead + body < N:
        out.append(ufunc.reduce(a[lead + body :], axis=0, keepdims=True))
    return out[0] if len(out) == 1 else np.concatenate(out, axis=0)


def _hot_tiles(hp: FloatArray, R: int, T: int, c0: float, c1: float) -> BoolArray:
    """Tiles of the output grid that may hold initially active cells.

    A tile is cold when ``fl(min h over the tile + c0) >= fl(max h around it + c1)``: then every
    cell of it has ``best = h + r >= M + c_1`` already. "Around" is the 3 x 3 tile neighbourhood
    of the tile on a grid of the padded source aligned with the output, which holds every
    source cell within R of the tile as T >= R.

    ``hp``: (n + 2R, m + 2R). Returns (ceil(n / T), ceil(m / T)) bool.
    """
    N, Wd = hp.shape
    n, m = N - 2 * R, Wd - 2 * R
    hin = hp[R : R + n, R : R + m]
    tmin = _reduce_rows(hin, np.minimum, 0, T, n)
    tmin = _reduce_rows(np.ascontiguousarray(tmin.T), np.minimum, 0, T, m).T
    # source tiles: [0, R), then the output tiles shifted by R, then [R + n, N)
    tmax = _reduce_rows(hp, np.maximum, R, T, n)
    tmax = _reduce_rows(np.ascontiguousarray(tmax.T), np.maximum, R, T, m).T
    v = np.maximum(np.maximum(tmax[:-2], tmax[1:-1]), tmax[2:])
    halo = np.maximum(np.maximum(v[:, :-2], v[:, 1:-1]), v[:, 2:])
    hot: BoolArray = (tmin + c0) < (halo + c1)
    return hot


def _window_tables(win: FloatArray, K: int, L: FloatArray, tmp: FloatArray) -> FloatArray:
    """Sparse tables of square maxima of a stack of windows, written into ``L``.

    ``win``: (b, Wn, Wn); ``L``: (K + 1, >= b, Wn, Wn) and ``tmp``: (>= b, Wn, Wn) buffers.
    Returns ``L[:, :b]`` with ``L[k, w, y, x]`` the max of ``win[w, y : y + 2^k, x : x + 2^k]``
    (entries whose square leaves the window are undefined).
    """
    b, Wn, _ = win.shape
    Lb = L[:, :b]
    tb = tmp[:b]
    Lb[0] = win
    for k in range(1, K + 1):
        e = 1 << (k - 1)
        np.maximum(Lb[k - 1, :, : Wn - e], Lb[k - 1, :, e:], out=tb[:, : Wn - e])
        np.maximum(tb[:, : Wn - e, : Wn - e], tb[:, : Wn - e, e:], out=Lb[k, :, : Wn - e, : Wn - e])
    return Lb


def _inflate_sparse(
    hp: FloatArray,
    el: _Element,
    exclude: BoolArray | None = None,
    max_fraction: float | None = None,
) -> tuple[FloatArray | None, float]:
    """Branch-and-bound max-plus dilation of a padded source; same result as the dense path.

    Steps: (1) cold tiles (see :func:`_hot_tiles`) are final at ``h + r``; (2) in the hot tiles
    the exact square maximum ``M(q)`` (from per-tile sparse tables) gives the initially active
    cells, ``h + r < M + c_1``; (3) per active cell, the skip radius ``s*`` is the largest s
    with ``max h over the (2s+1)^2 square <= h(q)``: offsets of Chebyshev norm <= s* cannot
    beat ``h(q) + r`` and are never applied to it; (4) the groups of equal c are applied in
    descending c to the active cells that need them (the cells are sorted by s*, so these are
    a prefix), and a cell is dropped once ``best >= M + c_k`` (c_k: next value).

    Parameters
    ----------
    hp : (n + 2R, m + 2R) float64
        Heights around the output window, -inf where there is no (known) cell.
    el : _Element
        The structuring element.
    exclude : (n, m) bool, optional
        Output cells whose value is not needed (e.g. they will be NaN); left at ``h + r``.
    max_fraction : float, optional
        Give up (return None) as soon as the initially active fraction exceeds it.

    Returns
    -------
    out : (n, m) float64 or None
        The dilation (None if given up).
    active_fraction : float
        Fraction of the output cells initially active (a lower bound if given up).
    """
    R = el.R
    N, Wd = hp.shape
    n, m = N - 2 * R, Wd - 2 * R
    groups = el.groups
    c0 = float(el.c[0])
    out = np.add(hp[R : R + n, R : R + m], c0)
    if n <= 0 or m <= 0 or len(groups) < 2:
        return out, 0.0
    c1 = groups[1][0]
    T = _tile_size(R)
    Wn = T + 2 * R
    K = (2 * R + 1).bit_length() - 1  # 2^K <= 2R + 1 < 2^(K+1)
    e_full = (2 * R + 1) - (1 << K)
    klog = np.array([(2 * s + 1).bit_length() - 1 for s in range(R + 1)], dtype=np.intp)
    hot = _hot_tiles(hp, R, T, c0, c1)
    ti, tj = np.nonzero(hot)
    batch = max(1, min(ti.size, _SPARSE_BATCH_BYTES // (8 * (K + 2) * Wn * Wn)))
    Lbuf = np.empty((K + 1, batch, Wn, Wn))
    tbuf = np.empty((batch, Wn, Wn))
    Lf = Lbuf.reshape(-1)
    plane = batch * Wn * Wn
    ar = np.arange(Wn)
    loc = np.arange(T)
    limit = None if max_fraction is None else max_fraction * n * m
    parts: list[tuple[IntArray, IntArray, FloatArray, FloatArray, IntArray]] = []
    n_act = 0
    for b0 in range(0, ti.size, batch):
        bi, bj = ti[b0 : b0 + batch], tj[b0 : b0 + batch]
        ri = np.minimum(bi[:, None] * T + ar, N - 1)
        ci = np.minimum(bj[:, None] * T + ar, Wd - 1)
        win = hp[ri[:, :, None], ci[:, None, :]]
        L = _window_tables(win, K, Lbuf, tbuf)
        LK = L[K]
        sq = np.maximum(LK[:, :T, :T], LK[:, :T, e_full : e_full + T])
        np.maximum(sq, LK[:, e_full : e_full + T, :T], out=sq)
        np.maximum(sq, LK[:, e_full : e_full + T, e_full : e_full + T], out=sq)
        hq = win[:, R : R + T, R : R + T]
        act = (hq + c0) < (sq + c1)
        gi = bi[:, None] * T + loc  # (nb, T) output rows of the tiles' cells
        gj = bj[:, None] * T + loc
        act &= (gi < n)[:, :, None] & (gj < m)[:, None, :]
        w, u, v = np.nonzero(act)
        i, j = gi[w, u], gj[w, v]
        if exclude is not None:
            keep = ~exclude[i, j]
            w, u, v, i, j = w[keep], u[keep], v[keep], i[keep], j[keep]
        n_act += w.size
        if limit is not None and n_act > limit:
            return None, n_act / (n * m)
        if w.size == 0:
            continue
        hcell = hq[w, u, v]
        mcell = sq[w, u, v]
        # skip radius by bisection: M_lo <= h(q) < M_hi (M_R > h(q) for an active cell)
        lo = np.zeros(w.size, dtype=np.intp)
        hi = np.full(w.size, R, dtype=np.intp)
        base = w * (Wn * Wn)
        for _ in range(max(R - 1, 0).bit_length()):
            mid = (lo + hi) >> 1
            k = klog[mid]
            d = 2 * mid + 1 - (1 << k)
            f = k * plane + base + (u + R - mid) * Wn + (v + R - mid)
            ms = np.maximum(Lf[f], Lf[f + d])
            np.maximum(ms, Lf[f + d * Wn], out=ms)
            np.maximum(ms, Lf[f + d * Wn + d], out=ms)
            ok = ms <= hcell
            lo = np.where(ok, mid, lo)
            hi = np.where(ok, hi, mid)
        parts.append((i * m + j, (i + R) * Wd + (j + R), hcell + c0, mcell, lo))
    frac = n_act / (n * m)
    if n_act == 0:
        return out, frac
    pos, idx, best, mq, sstar = (np.concatenate(a) for a in zip(*parts, strict=True))
    order = np.argsort(sstar, kind="stable")
    pos, idx, best, mq, sstar = pos[order], idx[order], best[order], mq[order], sstar[order]
    out_flat = out.reshape(-1)
    hp_flat = hp.reshape(-1)
    flat_offsets = el.flat_offsets(Wd)
    updated = 0  # cells [0, updated) were updated by the previous group
    for g in range(1, len(groups)):
        c_g = groups[g][0]
        if updated:
            # final unless a remaining term (each <= M + c_g) could still win
            keep = best[:updated] < mq[:updated] + c_g
            ndone = updated - int(np.count_nonzero(keep))
            if ndone and ndone >= _SPARSE_DROP_FRACTION * best.size:
                done = ~keep
                out_flat[pos[:updated][done]] = best[:updated][done]
                pos = np.concatenate((pos[:updated][keep], pos[updated:]))
                idx = np.concatenate((idx[:updated][keep], idx[updated:]))
                best = np.concatenate((best[:updated][keep], best[updated:]))
                mq = np.concatenate((mq[:updated][keep], mq[updated:]))
                sstar = np.concatenate((sstar[:updated][keep], sstar[updated:]))
                if best.size == 0:
                    return out, frac
        updated = 0
        for t, offs in flat_offsets[g]:
            nt = int(np.searchsorted(sstar, t, side="left"))  # cells with s* < t
            if nt == 0:
                continue
            sub = idx[:nt]
            if offs.size == 1:
                val = hp_flat[sub + offs[0]]
            else:
                val = hp_flat[offs[:, None] + sub[None, :]].max(axis=0)
            val += c_g
            np.maximum(best[:nt], val, out=best[:nt])
            updated = max(updated, nt)
    out_flat[pos] = best
    return out, frac


# --------------------------------------------------------------------------------------------
# NaN mask


def _dilate_mask(nanp: BoolArray, el: _Element) -> BoolArray:
    """Cells within r (the element's offsets) of a True cell of a padded mask.

    ``nanp``: (n + 2R, m + 2R) bool. Returns (n, m) bool.
    """
    R = el.R
    n = nanp.shape[0] - 2 * R
    m = nanp.shape[1] - 2 * R
    src = np.flatnonzero(nanp)
    if src.size == 0:
        return np.zeros((n, m), dtype=bool)
    if src.size * el.count <= n * m:
        # few unknown cells: scatter the disc around each into a buffer with an R margin
        W2 = m + 4 * R
        buf = np.zeros((n + 4 * R, W2), dtype=bool)
        pi, pj = np.divmod(src, nanp.shape[1])
        base = (pi + R) * W2 + (pj + R)
        offs = el.di * W2 + el.dj
        buf.reshape(-1)[(offs[:, None] + base[None, :]).reshape(-1)] = True
        return buf[2 * R : 2 * R + n, 2 * R : 2 * R + m].copy()
    # many: union of horizontal segments of half-width w_a in row offsets +-a
    u8 = nanp.view(np.uint8)
    mask = np.zeros((n, m), dtype=bool)
    for a in range(R + 1):
        w = el.half_width[a]
        seg = ndimage.maximum_filter1d(u8, 2 * w + 1, axis=1, mode="constant", cval=0)
        seg = seg[:, R : R + m].view(bool)
        mask |= seg[R + a : R + a + n]
        if a:
            mask |= seg[R - a : R - a + n]
    return mask


# --------------------------------------------------------------------------------------------
# core


def _inflate_window(
    hp: FloatArray, nanp: BoolArray | None, el: _Element, method: Method
) -> FloatArray:
    """Inflation of the output window of a padded source, NaN mask applied.

    ``hp``: (n + 2R, m + 2R) with -inf at missing or unknown cells; ``nanp``: same shape, True
    at unknown cells (None if none). Returns (n, m) float64.
    """
    mask = _dilate_mask(nanp, el) if nanp is not None else None
    out: FloatArray | None = None
    if method == "sparse":
        out, frac = _inflate_sparse(hp, el, mask)
        logger.debug("inflate sparse: initially active fraction %.4f", frac)
    elif method == "auto":
        n_out = (hp.shape[0] - 2 * el.R) * (hp.shape[1] - 2 * el.R)
        est = 0.0
        if n_out >= _AUTO_SAMPLE_MIN_CELLS:
            est = _estimate_active_fraction(hp, el)
        if est <= AUTO_DENSE_FRACTION:
            out, frac = _inflate_sparse(hp, el, mask, max_fraction=AUTO_DENSE_FRACTION)
            logger.debug("inflate auto: sampled %.4f, active fraction %.4f", est, frac)
        else:
            logger.debug("inflate auto: sampled active fraction %.4f -> dense", est)
    if out is None:
        out = _inflate_dense(hp, el)
    if mask is not None:
        out[mask] = np.nan
    return out


def inflate(
    heights: NDArray[np.floating] | NDArray[np.integer],
    resolution: float,
    radius: float,
    *,
    method: Method = "auto",
) -> FloatArray:
    """Exact hemispherical max-plus dilation ("distance map") of a height grid.

    Parameters
    ----------
    heights : (n, m) array_like of float
        ``heights[row, col]`` in metres, NaN = unknown (rows=y, cols=x).
    resolution : float
        Metres per cell, > 0.
    radius : float
        Ball radius r in metres, finite and >= 0; 0 returns a copy.
    method : {"auto", "dense", "sparse"}
        Algorithm (see the module docstring); all give the same result.

    Returns
    -------
    (n, m) float64
        D(q); NaN at every cell within r of an unknown cell.

    Raises
    ------
    ValueError
        If ``heights`` is not a 2-D real array or holds +-inf, or resolution, radius or method
        is invalid.
    """
    h = _as_heights(heights, "heights")
    res, rad = _check_resolution_radius(resolution, radius)
    if method not in ("auto", "dense", "sparse"):
        raise ValueError(f"method must be 'auto', 'dense' or 'sparse', got {method!r}")
    nan = _nan_mask_checked(h, "heights")
    if rad == 0.0 or h.size == 0:
        return h.copy()
    el = _element(res, rad)
    hp = _padded_source(h, nan, el.R)
    nanp = None
    if nan is not None:
        nanp = np.zeros(hp.shape, dtype=bool)
        nanp[el.R : el.R + h.shape[0], el.R : el.R + h.shape[1]] = nan
    return _inflate_window(hp, nanp, el, method)


def inflate_map(emap: ElevationMap, radius: float) -> ElevationMap:
    """The inflated map of ``emap`` on the same grid (source suffixed with the radius).

    Raises
    ------
    ValueError
        If radius is invalid, or (``MapError``) if every inflated cell is unknown.
    """
    out = inflate(emap.heights, emap.resolution, radius)
    suffix = f"inflated(r={float(radius):g} m)"
    source = f"{emap.source}+{suffix}" if emap.source else suffix
    return emap.with_heights(out, source=source)


def _slice_bounds(s: slice, size: int, name: str) -> tuple[int, int]:
    if not isinstance(s, slice):
        raise ValueError(f"{name} must be a slice, got {type(s).__name__}")
    start, stop, step = s.indices(size)
    if step != 1:
        raise ValueError(f"{name} must have step 1, got {s.step}")
    return start, max(start, stop)


def update_inflated(
    heights: NDArray[np.floating],
    inflated: FloatArray,
    resolution: float,
    radius: float,
    rows: slice,
    cols: slice,
) -> tuple[slice, slice]:
    """Bring an inflation up to date after a rectangular change of the heights, in place.

    Parameters
    ----------
    heights : (n, m) float
        The new full heights; only ``heights[rows, cols]`` differs from the heights that
        ``inflated`` was computed from.
    inflated : (n, m) float64 ndarray, writable
        ``inflate(old_heights, resolution, radius)``; updated in place so that it equals
        ``inflate(heights, resolution, radius)`` exactly.
    resolution, radius : float
        As for :func:`inflate`.
    rows, cols : slice
        The changed rectangle (step 1; clipped to the grid like numpy slicing).

    Returns
    -------
    (slice, slice)
        The rewritten region of ``inflated``: the rectangle grown by R = floor(r / res) cells,
        clipped to the grid (empty slices when the rectangle is empty).

    Raises
    ------
    ValueError
        On bad shapes, dtypes, slices, resolution or radius, or +-inf heights in the region read.
    """
    h = np.asarray(heights)
    if h.ndim != 2:
        raise ValueError(f"heights must be a 2-D array (rows=y, cols=x), got shape {h.shape}")
    if not isinstance(inflated, np.ndarray) or inflated.dtype != np.float64:
        raise ValueError("inflated must be a float64 numpy array (it is updated in place)")
    if inflated.shape != h.shape:
        raise ValueError(f"inflated has shape {inflated.shape}, heights {h.shape}")
    if not inflated.flags.writeable:
        raise ValueError("inflated must be writable (it is updated in place)")
    res, rad = _check_resolution_radius(resolution, radius)
    n, m = h.shape
    r0, r1 = _slice_bounds(rows, n, "rows")
    c0, c1 = _slice_bounds(cols, m, "cols")
    if r0 >= r1 or c0 >= c1:
        return slice(r0, r0), slice(c0, c0)
    if rad == 0.0:
        inflated[r0:r1, c0:c1] = _as_heights(h[r0:r1, c0:c1], "heights")
        return slice(r0, r1), slice(c0, c1)
    el = _element(res, rad)
    R = el.R
    a0, a1 = max(r0 - R, 0), min(r1 + R, n)  # rewritten region
    b0, b1 = max(c0 - R, 0), min(c1 + R, m)
    s0, s1 = max(a0 - R, 0), min(a1 + R, n)  # source region read
    t0, t1 = max(b0 - R, 0), min(b1 + R, m)
    src = _as_heights(h[s0:s1, t0:t1], "heights")
    nan = _nan_mask_checked(src, "heights")
    hp = np.full((a1 - a0 + 2 * R, b1 - b0 + 2 * R), -np.inf)
    oi, oj = s0 - a0 + R, t0 - b0 + R
    inner = hp[oi : oi + src.shape[0], oj : oj + src.shape[1]]
    nanp = None
    if nan is None:
        inner[...] = src
    else:
        np.copyto(inner, src, where=~nan)
        nanp = np.zeros(hp.shape, dtype=bool)
        nanp[oi : oi + src.shape[0], oj : oj + src.shape[1]] = nan
    inflated[a0:a1, b0:b1] = _inflate_window(hp, nanp, el, "auto")
    return slice(a0, a1), slice(b0, b1)
