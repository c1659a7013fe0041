"""Compiled loop (numba) for the body parts of ``shared.checks.Checker.parts_of``.

``parts_kernel`` reduces the per-segment gaps of ``shared.contact.segment_gaps`` to parts, as
``Checker._part_eval`` (the numpy form, which the tests compare against) does one part at a
time: each configuration's clearance (the minimum gap over its segments, NaN when any is),
its failed check (outside the map before an unknown cell before clearance), whether it
touches, and the support function of its touching points over the checker's directions. It
only compares and copies values, and projects each point as x cos + y sin in that order (no
fused multiply-add), as the numpy form does: the results are the same to the last bit, but
for the sign of a zero clearance where a configuration's gaps hold both +0.0 and -0.0 (the
loop keeps the first; which one numpy's minimum returns depends on its implementation).
Either compares equal, so no check's verdict depends on it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def parts_kernel(
    min_gap: np.ndarray,
    unknown: np.ndarray,
    outside: np.ndarray,
    touch_xy: np.ndarray,
    touch: np.ndarray,
    seg_start: np.ndarray,
    groups: np.ndarray,
    row_start: np.ndarray,
    with_support: np.ndarray,
    tol: float,
    codes: np.ndarray,
    dirs: np.ndarray,
    clear: np.ndarray,
    fail: np.ndarray,
    touching: np.ndarray,
    support: np.ndarray,
) -> None:
    """Parts p = 0..P-1 of segments' gaps (min_gap, unknown, outside (N,), touch_xy
    (N, 2, 2), touch (N, 2)): part p holds segments [seg_start[p], seg_start[p + 1]) in
    configurations of ``groups[p]`` consecutive segments, written to rows [row_start[p],
    row_start[p + 1]) of clear, fail (int16), touching (R,) and, where ``with_support[p]``,
    support (R, K) (left as it is elsewhere). ``codes``: the check codes of clearance,
    unknown_cell and outside_map; ``dirs`` (K, 2): the support directions."""
    n_dirs = dirs.shape[0]
    for p in range(groups.shape[0]):
        g = groups[p]
        s0 = seg_start[p]
        for r in range(row_start[p], row_start[p + 1]):
            first = s0 + (r - row_start[p]) * g
            c = min_gap[first]
            unk = unknown[first]
            out = outside[first]
            tch = touch[first, 0] or touch[first, 1]
            for s in range(first + 1, first + g):
                v = min_gap[s]
                if math.isnan(c):
                    pass
                elif math.isnan(v) or v < c:
                    c = v
                unk = unk or unknown[s]
                out = out or outside[s]
                tch = tch or touch[s, 0] or touch[s, 1]
            code = 0
            if c < -tol:
                code = codes[0]
            if unk:
                code = codes[1]
            if out:
                code = codes[2]
            clear[r] = c
            fail[r] = code
            touching[r] = tch
            if with_support[p]:
                for k in range(n_dirs):
                    support[r, k] = -np.inf
                for s in range(first, first + g):
                    for e in range(2):
                        if touch[s, e]:
                            x = touch_xy[s, e, 0]
                            y = touch_xy[s, e, 1]
                            for k in range(n_dirs):
                                v = x * dirs[k, 0] + y * dirs[k, 1]
                                if v > support[r, k]:
                                    support[r, k] = v
