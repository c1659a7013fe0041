"""Compiled loops (numba) for the static-stability margins of ``shared.checks``.

``margins_kernel`` computes, configuration by configuration, what ``shared.checks.exact_margin``
(the reference: numpy's unique rows and scipy's ConvexHull) computes one call at a time: the
signed distance of the centre of gravity inside the convex hull of the touching points. The
hull is Andrew's monotone chain over the points rounded to 1e-6 m, as the reference rounds
them; its edges are the reference's facets, so the margins agree to rounding (the edge
normals are computed here, not by qhull; tests/test_stability_kernels.py: within 1e-12, and
of the same sign except within 1e-12 of zero on hulls degenerate up to rounding).

Arrays in: touching points xy (U, P, 2) float64, their mask (U, P) bool, centres (U, 2).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _segment_distance(ax: float, ay: float, bx: float, by: float, cx: float, cy: float) -> float:
    """Distance of c to the segment a -> b, in the reference's operation order."""
    abx, aby = bx - ax, by - ay
    den = max(abx * abx + aby * aby, 1e-18)
    t = ((cx - ax) * abx + (cy - ay) * aby) / den
    t = min(max(t, 0.0), 1.0)
    ex = ax + t * abx - cx
    ey = ay + t * aby - cy
    return math.sqrt(ex * ex + ey * ey)


@njit(cache=True, inline="always")
def _cross(ox: float, oy: float, ax: float, ay: float, bx: float, by: float) -> float:
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


@njit(cache=True, inline="always")
def _chain_push(pts: np.ndarray, hull: np.ndarray, k: int, i: int, floor: int) -> int:
    """Monotone chain: drop the hull's last vertices (down to ``floor`` kept) that do not
    turn left toward point ``i``, then append ``i``; the hull's new length."""
    while (
        k >= floor
        and _cross(
            pts[hull[k - 2], 0],
            pts[hull[k - 2], 1],
            pts[hull[k - 1], 0],
            pts[hull[k - 1], 1],
            pts[i, 0],
            pts[i, 1],
        )
        <= 0.0
    ):
        k -= 1
    hull[k] = i
    return k + 1


@njit(cache=True, nogil=True)
def hull_margin(pts: np.ndarray, cx: float, cy: float, hull: np.ndarray) -> float:
    """Signed distance of (cx, cy) inside the convex hull of the distinct points ``pts``
    (P, 2), sorted by x then y: positive inside (distance to the nearest edge), negative
    outside (minus the distance to the hull); -inf with no points; minus the distance to
    the points' segments when they are all on one line. ``hull`` (2 P + 1,) is scratch."""
    m = pts.shape[0]
    if m == 0:
        return -np.inf
    # monotone chain: lower then upper hull, counter-clockwise, collinear points dropped
    k = 0
    for i in range(m):
        k = _chain_push(pts, hull, k, i, 2)
    lower = k + 1
    for i in range(m - 2, -1, -1):
        k = _chain_push(pts, hull, k, i, lower)
    nv = k - 1  # the last vertex repeats the first
    if nv < 3:
        # a point or a segment: minus the distance to every pair's segment
        best = np.inf
        for i in range(m):
            for j in range(m):
                dist = _segment_distance(pts[i, 0], pts[i, 1], pts[j, 0], pts[j, 1], cx, cy)
                best = min(best, dist)
        return -best
    worst = -np.inf  # the largest signed distance outside an edge's line
    for e in range(nv):
        ax, ay = pts[hull[e], 0], pts[hull[e], 1]
        bx, by = pts[hull[e + 1], 0], pts[hull[e + 1], 1]
        dx, dy = bx - ax, by - ay
        ln = math.sqrt(dx * dx + dy * dy)
        nx, ny = dy / ln, -dx / ln  # outward normal of a counter-clockwise edge
        off = -(nx * ax + ny * ay)
        worst = max(worst, nx * cx + ny * cy + off)
    if worst <= 0.0:
        return -worst
    best = np.inf
    for e in range(nv):
        dist = _segment_distance(
            pts[hull[e], 0],
            pts[hull[e], 1],
            pts[hull[e + 1], 0],
            pts[hull[e + 1], 1],
            cx,
            cy,
        )
        best = min(best, dist)
    return -best


@njit(cache=True, nogil=True)
def margins_kernel(xy: np.ndarray, mask: np.ndarray, cog: np.ndarray, out: np.ndarray) -> None:
    """Stability margins of U configurations: the touching points xy (U, P, 2) where mask
    (U, P), rounded to 1e-6 as the reference rounds them, against the centres cog (U, 2);
    writes out (U,)."""
    u_n, p_n = mask.shape
    raw = np.empty((p_n, 2))
    pts = np.empty((p_n, 2))
    hull = np.empty(2 * p_n + 1, np.intp)
    for u in range(u_n):
        m = 0
        for p in range(p_n):
            if mask[u, p]:
                # np.round(x, 6) is rint(x * 1e6) / 1e6
                raw[m, 0] = np.rint(xy[u, p, 0] * 1e6) / 1e6
                raw[m, 1] = np.rint(xy[u, p, 1] * 1e6) / 1e6
                m += 1
        # distinct points sorted by x then y (insertion sort: a few dozen points)
        k = 0
        for i in range(m):
            x, y = raw[i, 0], raw[i, 1]
            j = k
            while j > 0 and (pts[j - 1, 0] > x or (pts[j - 1, 0] == x and pts[j - 1, 1] > y)):
                j -= 1
            if j > 0 and pts[j - 1, 0] == x and pts[j - 1, 1] == y:
                continue
            for t in range(k, j, -1):
                pts[t, 0] = pts[t - 1, 0]
                pts[t, 1] = pts[t - 1, 1]
            pts[j, 0] = x
            pts[j, 1] = y
            k += 1
        out[u] = hull_margin(pts[:k], cog[u, 0], cog[u, 1], hull)


@njit(cache=True, nogil=True)
def group_max_kernel(values: np.ndarray, owner: np.ndarray, out: np.ndarray) -> None:
    """out[owner[m]] = max(out[owner[m]], values[m]) row by row: values (M, K), owner (M,)
    indices into out (U, K), which holds the starting values (e.g. -inf). The maximum of each
    owner's rows, exactly (the maximum does not round)."""
    for m in range(values.shape[0]):
        o = owner[m]
        for k in range(values.shape[1]):
            v = values[m, k]
            if v > out[o, k]:
                out[o, k] = v


@njit(cache=True, inline="always")
def _nan_max(a: float, b: float) -> float:
    """np.maximum of two floats: NaN when either is NaN, else a unless b > a."""
    if math.isnan(a):
        return a
    if math.isnan(b) or b > a:
        return b
    return a


@njit(cache=True, inline="always")
def _nan_min(a: float, b: float) -> float:
    """np.minimum of two floats: NaN when either is NaN, else a unless b < a."""
    if math.isnan(a):
        return a
    if math.isnan(b) or b < a:
        return b
    return a


@njit(cache=True, nogil=True)
def children_parts_kernel(
    pose_of: np.ndarray,
    base_clear: np.ndarray,
    base_touch_l: np.ndarray,
    base_touch_r: np.ndarray,
    base_support: np.ndarray,
    inv: np.ndarray,
    f_clear: np.ndarray,
    f_fail: np.ndarray,
    f_touch: np.ndarray,
    f_support: np.ndarray,
    cog_proj: np.ndarray,
    clear: np.ndarray,
    ffail: np.ndarray,
    sup_l: np.ndarray,
    sup_r: np.ndarray,
    margin: np.ndarray,
) -> None:
    """The parts of C children combined from their pose's and their four flippers' parts
    (``shared.planner``'s ``_combine_children_parts_numpy``, the reference, element by
    element): pose_of (C,) into the poses' base clearance (P,), left and right touching
    (P,) and support function (P, K); inv (4, C) into the flippers' parts (alpha_l, alpha_r,
    beta_l, beta_r, concatenated): clearance (U,), failed check (U,), touching (U,) and
    support function (U, K); cog_proj (C, K) the centres of gravity's projections. Writes
    the clearance (C,), the first failed flipper check (C,), left and right support (C,) and
    the support-function margin (C,): min over K of (max of the supports - cog_proj)."""
    n_k = base_support.shape[1]
    for c in range(pose_of.shape[0]):
        p = pose_of[c]
        cl = base_clear[p]
        ff = 0
        tl = base_touch_l[p]
        tr = base_touch_r[p]
        for j in range(4):
            u = inv[j, c]
            cl = _nan_min(cl, f_clear[u])
            if ff == 0:
                ff = f_fail[u]
            if j == 0 or j == 2:
                tl = tl or f_touch[u]
            else:
                tr = tr or f_touch[u]
        clear[c] = cl
        ffail[c] = ff
        sup_l[c] = tl
        sup_r[c] = tr
        m = np.inf
        for k in range(n_k):
            s = base_support[p, k]
            for j in range(4):
                s = _nan_max(s, f_support[inv[j, c], k])
            m = _nan_min(m, s - cog_proj[c, k])
        margin[c] = m
