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


@njit(cache=True, nogil=True)
def option_rows_kernel(
    pose: np.ndarray,
    opt_r: np.ndarray,
    rows_pose: np.ndarray,
    rows_ang: np.ndarray,
    counts: np.ndarray,
    inv: np.ndarray,
) -> None:
    """``shared.planner._option_flipper_ids``'s rows: per flipper j, the distinct (pose,
    angle) of the C0 V options (pose[c], opt_r[c, j, v]) (poses pose (C0,), angles already
    rounded opt_r (C0, 4, V)) in lexicographic order, each the first of its kind (as
    ``shared.checks.unique_rows``): rows_pose[j, :counts[j]], rows_ang[j, :counts[j]]
    (4, C0 V each); inv (4, C0 V): option c V + v's row. A stable sort by angle, then by
    pose: the lexicographic order, ties by position."""
    c0, _, nv = opt_r.shape
    n = c0 * nv
    kp = np.empty(n)
    ka = np.empty(n)
    for j in range(4):
        for c in range(c0):
            for v in range(nv):
                kp[c * nv + v] = pose[c]
                ka[c * nv + v] = opt_r[c, j, v]
        by_angle = np.argsort(ka, kind="mergesort")
        order = by_angle[np.argsort(kp[by_angle], kind="mergesort")]
        u = -1
        for t in range(n):
            i = order[t]
            if t == 0 or kp[i] != kp[order[t - 1]] or ka[i] != ka[order[t - 1]]:
                u += 1
                rows_pose[j, u] = kp[i]
                rows_ang[j, u] = ka[i]
            inv[j, i] = u
        counts[j] = u + 1


@njit(cache=True, nogil=True)
def first_variants_kernel(
    order: np.ndarray,
    inv: np.ndarray,
    counts: np.ndarray,
    c0: int,
    nv: int,
    out: np.ndarray,
    out_ids: np.ndarray,
) -> int:
    """``shared.planner._first_of_each`` of the variants (V V C0, variant-major: slot
    s = (vf V + vr) C0 + pair) taken in ``order``: the first of each kind, in their order
    of position there, kinds being the four flippers' option rows (inv (4, C0 V) of
    ``option_rows_kernel``; the fronts take option vf, the rears vr). The rows combine into
    one integer (the caller sees that the product of ``counts`` stays below 2**62).
    Writes the chosen slots to out[:k] and their four rows to out_ids[:k] (K, 4); returns
    k."""
    n = order.shape[0]
    code = np.empty(n, np.int64)
    front = np.empty(n, np.intp)  # each slot's front and rear option
    rear = np.empty(n, np.intp)
    for t in range(n):
        pair, variant = order[t] % c0, order[t] // c0
        front[t] = pair * nv + variant // nv
        rear[t] = pair * nv + variant % nv
        key = np.int64(inv[0, front[t]])
        key = key * counts[1] + inv[1, front[t]]
        key = key * counts[2] + inv[2, rear[t]]
        key = key * counts[3] + inv[3, rear[t]]
        code[t] = key
    by_code = np.argsort(code, kind="mergesort")
    keep = np.zeros(n, np.bool_)
    for t in range(n):
        if t == 0 or code[by_code[t]] != code[by_code[t - 1]]:
            keep[by_code[t]] = True  # the stable sort puts the first position first
    k = 0
    for t in range(n):
        if keep[t]:
            out[k] = order[t]
            out_ids[k, 0] = inv[0, front[t]]
            out_ids[k, 1] = inv[1, front[t]]
            out_ids[k, 2] = inv[2, rear[t]]
            out_ids[k, 3] = inv[3, rear[t]]
            k += 1
    return k
