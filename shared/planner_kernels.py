"""Compiled loops (numba) for the planner's per-step bookkeeping (``shared.planner``).

Each computes, element by element, what the numpy form named in its docstring computes (the
references the tests compare against); they only copy and compare values, so the results are
the same to the last bit.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def flipper_variants_kernel(
    opt: np.ndarray, opt_ok: np.ndarray, ang: np.ndarray, ok: np.ndarray
) -> None:
    """``shared.planner._flipper_variants``: every combination (vf, vr) of a front and a
    rear option of C children, options opt (C, 4, V) and whether allowed opt_ok (C, 4, V);
    writes the angles ang (V * V * C, 4) and whether all four are allowed ok (V * V * C,),
    row (vf V + vr) C + i."""
    c, _, nv = opt.shape
    for vf in range(nv):
        for vr in range(nv):
            base = (vf * nv + vr) * c
            for i in range(c):
                r = base + i
                ang[r, 0] = opt[i, 0, vf]
                ang[r, 1] = opt[i, 1, vf]
                ang[r, 2] = opt[i, 2, vr]
                ang[r, 3] = opt[i, 3, vr]
                ok[r] = (
                    opt_ok[i, 0, vf] and opt_ok[i, 1, vf] and opt_ok[i, 2, vr] and opt_ok[i, 3, vr]
                )


@njit(cache=True, nogil=True)
def tiled_order_kernel(
    pair_order: np.ndarray, group_start: np.ndarray, n_tiles: int, out: np.ndarray
) -> None:
    """``np.argsort(np.tile(t, n_tiles), kind="stable")`` from the C values' own stable order
    ``pair_order`` (C,) and the starts of its runs of equal values ``group_start`` (G + 1,,
    the last C): per run of equal values (or NaNs), tile by tile, its entries in their order (which
    is by index, the sort being stable). Writes out (n_tiles C,)."""
    c = pair_order.shape[0]
    k = 0
    for g in range(group_start.shape[0] - 1):
        for v in range(n_tiles):
            for t in range(group_start[g], group_start[g + 1]):
                out[k] = v * c + pair_order[t]
                k += 1
