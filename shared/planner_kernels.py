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
