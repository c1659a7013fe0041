"""Pose and skeleton of the robot (METHOD sections 1 and 2), vectorised over configurations.

A configuration vector ``q`` has ``NQ = 10`` entries, in this order:
``ox, oy, oz`` (S_middle,2 = the robot frame's origin O, world metres), ``yaw, pitch, roll``
(intrinsic Z-Y-X, pitch > 0 nose down, roll > 0 lifts the left side) and the flipper angles
``alpha_l, alpha_r, beta_l, beta_r`` (tip-up positive at both ends, 0 = in line with the base).
Arrays of configurations have shape (..., NQ).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from shared.robot import RobotModel

FloatArray = NDArray[np.float64]

NQ = 10
OX, OY, OZ, YAW, PITCH, ROLL, ALPHA_L, ALPHA_R, BETA_L, BETA_R = range(NQ)
FLIPPERS = (ALPHA_L, ALPHA_R, BETA_L, BETA_R)
FLIPPER_NAMES = ("alpha_l", "alpha_r", "beta_l", "beta_r")


def rotation(yaw: FloatArray, pitch: FloatArray, roll: FloatArray) -> FloatArray:
    """R = Rz(yaw) Ry(pitch) Rx(roll); inputs of shape S, output (*S, 3, 3).

    Columns are the body axes x_B, y_B, z_B in the world.
    """
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    r = np.empty(np.shape(yaw) + (3, 3))
    r[..., 0, 0] = cy * cp
    r[..., 0, 1] = cy * sp * sr - sy * cr
    r[..., 0, 2] = cy * sp * cr + sy * sr
    r[..., 1, 0] = sy * cp
    r[..., 1, 1] = sy * sp * sr + cy * cr
    r[..., 1, 2] = sy * sp * cr - cy * sr
    r[..., 2, 0] = -sp
    r[..., 2, 1] = cp * sr
    r[..., 2, 2] = cp * cr
    return r


def rotation_rows(yaw: FloatArray, pitch: FloatArray, roll: FloatArray) -> FloatArray:
    """``rotation`` of N configurations' angles (N,) each: (N, 3, 3), the same to the bit,
    the products in a compiled loop (``shared.body_kernels.rotation_kernel``; the cosines
    and sines stay numpy's). For the planner's many small batches of float64 angles; other
    shapes and types go to ``rotation``."""
    yaw, pitch, roll = np.asarray(yaw), np.asarray(pitch), np.asarray(roll)
    same = yaw.ndim == 1 and yaw.shape == pitch.shape == roll.shape
    if not (same and yaw.dtype == pitch.dtype == roll.dtype == np.float64):
        return rotation(yaw, pitch, roll)
    from shared.body_kernels import rotation_kernel

    r = np.empty(yaw.shape + (3, 3))
    rotation_kernel(
        np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll), r
    )
    return r


@dataclass(frozen=True)
class Skeleton:
    """Skeleton points of configurations, each (..., 3) in the world frame. The flipper
    tips (l0, r0, l3, r3) are computed when first asked for, from the flipper angles (...,)
    and lengths kept here: most users need only the base's points and axes."""

    l2: FloatArray
    r2: FloatArray
    l1: FloatArray
    r1: FloatArray
    x_b: FloatArray
    y_b: FloatArray
    z_b: FloatArray
    angles: FloatArray  # (..., 4): alpha_l, alpha_r, beta_l, beta_r
    front_length: float
    rear_length: float

    def _front(self, p1: FloatArray, a: FloatArray) -> FloatArray:
        xb, zb = self.x_b, self.z_b
        return p1 + self.front_length * (np.cos(a)[..., None] * xb + np.sin(a)[..., None] * zb)

    def _rear(self, p2: FloatArray, b: FloatArray) -> FloatArray:
        xb, zb = self.x_b, self.z_b
        return p2 + self.rear_length * (-np.cos(b)[..., None] * xb + np.sin(b)[..., None] * zb)

    @cached_property
    def l0(self) -> FloatArray:
        return self._front(self.l1, self.angles[..., 0])

    @cached_property
    def r0(self) -> FloatArray:
        return self._front(self.r1, self.angles[..., 1])

    @cached_property
    def l3(self) -> FloatArray:
        return self._rear(self.l2, self.angles[..., 2])

    @cached_property
    def r3(self) -> FloatArray:
        return self._rear(self.r2, self.angles[..., 3])

    def take(self, idx: NDArray[np.intp] | NDArray[np.bool_]) -> Skeleton:
        """The skeletons of the configurations ``idx`` (indices or a mask over the first
        axis): what ``skeleton`` of those configurations gives (it is element by element)."""
        return Skeleton(
            self.l2[idx],
            self.r2[idx],
            self.l1[idx],
            self.r1[idx],
            self.x_b[idx],
            self.y_b[idx],
            self.z_b[idx],
            self.angles[idx],
            self.front_length,
            self.rear_length,
        )


def skeleton(q: FloatArray, robot: RobotModel) -> Skeleton:
    """Skeleton points S_s0..S_s3 of configurations ``q`` (..., NQ)."""
    g = robot.geometry
    q = np.asarray(q, dtype=np.float64)
    rot = rotation_rows(q[..., YAW], q[..., PITCH], q[..., ROLL])
    xb, yb, zb = rot[..., :, 0], rot[..., :, 1], rot[..., :, 2]
    o = q[..., OX : OZ + 1]
    half = 0.5 * g.track_separation
    l2 = o + half * yb
    r2 = o - half * yb
    l1 = l2 + g.base_length * xb
    r1 = r2 + g.base_length * xb
    return Skeleton(
        l2=l2,
        r2=r2,
        l1=l1,
        r1=r1,
        x_b=xb,
        y_b=yb,
        z_b=zb,
        angles=np.array(q[..., ALPHA_L : BETA_R + 1]),  # a copy: q may change later
        front_length=g.front_flipper_length,
        rear_length=g.rear_flipper_length,
    )


def origin_from_reference(
    p_ref: FloatArray,
    side: int | NDArray[np.int_],
    yaw: FloatArray,
    pitch: FloatArray,
    roll: FloatArray,
    robot: RobotModel,
) -> FloatArray:
    """O (S_middle,2) from the reference side's S2 (side +1 = left, -1 = right: one for all,
    or one per configuration (...,)); (..., 3)."""
    yb = rotation_rows(yaw, pitch, roll)[..., :, 1]
    sgn = np.asarray(side)[..., None]  # +-0.5 separation, exactly, per row or for all
    return p_ref - sgn * 0.5 * robot.geometry.track_separation * yb
