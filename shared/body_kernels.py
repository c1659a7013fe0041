"""Compiled loop (numba) for the body's segments of ``shared.checks.Checker.body_segments``.

``body_segments_kernel`` computes, configuration by configuration and in the same
floating-point order, what ``Checker.body_segments_numpy`` (the reference) computes with
numpy: the skeleton's track, belly and flipper segments. The trigonometry stays with numpy
(the rotation matrices and the flippers' cosines and sines are inputs): numpy's sin and cos
need not round as the C library's do, and the segments must be the reference's to the bit.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def body_segments_kernel(
    o: np.ndarray,
    rot: np.ndarray,
    cf: np.ndarray,
    sf: np.ndarray,
    half: float,
    base_length: float,
    front_length: float,
    rear_length: float,
    belly_b: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
) -> None:
    """Segments a -> b (N * S, 3) of N configurations, S = 2 + len(belly_b) + 4 each: the
    left and right track (S2 -> S1), the belly's lines l2 + t (r2 - l2) -> l1 + t (r1 - l1)
    for t in ``belly_b``, then the flippers alpha_l, alpha_r, beta_l, beta_r (pivot ->
    tip). o (N, 3): S_middle,2; rot (N, 3, 3): the body axes as columns; cf, sf (N, 4): the
    cosines and sines of the flipper angles in that order."""
    n = o.shape[0]
    nb = belly_b.shape[0]
    per = 2 + nb + 4
    l2 = np.empty(3)
    r2 = np.empty(3)
    l1 = np.empty(3)
    r1 = np.empty(3)
    for i in range(n):
        base = i * per
        for k in range(3):
            yb = rot[i, k, 1]
            l2[k] = o[i, k] + half * yb
            r2[k] = o[i, k] - half * yb
            l1[k] = l2[k] + base_length * rot[i, k, 0]
            r1[k] = r2[k] + base_length * rot[i, k, 0]
            a[base, k] = l2[k]
            b[base, k] = l1[k]
            a[base + 1, k] = r2[k]
            b[base + 1, k] = r1[k]
        for j in range(nb):
            t = belly_b[j]
            for k in range(3):
                a[base + 2 + j, k] = l2[k] + t * (r2[k] - l2[k])
                b[base + 2 + j, k] = l1[k] + t * (r1[k] - l1[k])
        f0 = base + 2 + nb
        for k in range(3):
            xb = rot[i, k, 0]
            zb = rot[i, k, 2]
            a[f0, k] = l1[k]
            b[f0, k] = l1[k] + front_length * (cf[i, 0] * xb + sf[i, 0] * zb)
            a[f0 + 1, k] = r1[k]
            b[f0 + 1, k] = r1[k] + front_length * (cf[i, 1] * xb + sf[i, 1] * zb)
            a[f0 + 2, k] = l2[k]
            b[f0 + 2, k] = l2[k] + rear_length * (-cf[i, 2] * xb + sf[i, 2] * zb)
            a[f0 + 3, k] = r2[k]
            b[f0 + 3, k] = r2[k] + rear_length * (-cf[i, 3] * xb + sf[i, 3] * zb)


@njit(cache=True, nogil=True)
def rotation_kernel(
    cy: np.ndarray,
    sy: np.ndarray,
    cp: np.ndarray,
    sp: np.ndarray,
    cr: np.ndarray,
    sr: np.ndarray,
    r: np.ndarray,
) -> None:
    """``shared.kinematics.rotation`` from the cosines and sines (N,) of yaw, pitch and
    roll: writes r (N, 3, 3), each entry the reference's products in its order."""
    for i in range(cy.shape[0]):
        r[i, 0, 0] = cy[i] * cp[i]
        r[i, 0, 1] = cy[i] * sp[i] * sr[i] - sy[i] * cr[i]
        r[i, 0, 2] = cy[i] * sp[i] * cr[i] + sy[i] * sr[i]
        r[i, 1, 0] = sy[i] * cp[i]
        r[i, 1, 1] = sy[i] * sp[i] * sr[i] + cy[i] * cr[i]
        r[i, 1, 2] = sy[i] * sp[i] * cr[i] - cy[i] * sr[i]
        r[i, 2, 0] = -sp[i]
        r[i, 2, 1] = cp[i] * sr[i]
        r[i, 2, 2] = cp[i] * cr[i]
