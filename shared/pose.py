"""Orientations and the motion-capture rigid body (METHOD section 1), vectorised.

Quaternions are Hamilton, stored (x, y, z, w) as on the wire. Angles are intrinsic Z-Y-X
(yaw, pitch, roll) as in :func:`shared.kinematics.rotation`: pitch > 0 is nose down, roll > 0
lifts the left side.

- :func:`quaternion_from_matrix` / :func:`matrix_from_quaternion`: (..., 3, 3) <-> (..., 4).
- :func:`euler_from_matrix`: (..., 3, 3) -> yaw, pitch, roll, each (...).
- :func:`rigid_body_pose`: robot origin O and angles -> the tracked rigid body's pose.
- :func:`base_from_rigid_body`: the inverse: a tracked pose -> O (S_middle,2) and angles.
- :func:`base_from_rigid_body_scalar`: the same for one pose in plain floats (the follower's
  per-pose path, where numpy's per-call cost dominates).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.kinematics import rotation
from shared.robot import RobotModel

FloatArray = NDArray[np.float64]

__all__ = [
    "PoseError",
    "base_from_rigid_body",
    "base_from_rigid_body_scalar",
    "euler_from_matrix",
    "matrix_from_quaternion",
    "quaternion_from_matrix",
    "quaternion_from_euler",
    "rigid_body_pose",
    "wrap_angle",
]


class PoseError(ValueError):
    """A pose that is not one: non-finite values or a quaternion far from unit length."""


def wrap_angle(a: ArrayLike) -> FloatArray:
    """Angles wrapped into [-pi, pi); same shape as ``a``."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def matrix_from_quaternion(q: ArrayLike, *, tolerance: float = 1e-3) -> FloatArray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) stored (x, y, z, w).

    The quaternion is normalised; one whose norm differs from 1 by more than ``tolerance``
    (relative), or that is not finite, raises :class:`PoseError`.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise PoseError(f"a quaternion has 4 entries (x, y, z, w), got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise PoseError("quaternion is not finite")
    n = np.linalg.norm(q, axis=-1)
    if np.any(np.abs(n - 1.0) > tolerance):
        raise PoseError(f"quaternion norm {np.ravel(n)[0]:.6f} is not 1")
    x, y, z, w = np.moveaxis(q / n[..., None], -1, 0)
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def quaternion_from_matrix(r: ArrayLike) -> FloatArray:
    """Unit quaternions (..., 4), (x, y, z, w) with w >= 0, of rotation matrices (..., 3, 3)."""
    r = np.asarray(r, dtype=np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    # Shepperd: the four candidate squared components, pick the largest for stability
    t = np.stack(
        [
            1 + m00 - m11 - m22,
            1 - m00 + m11 - m22,
            1 - m00 - m11 + m22,
            1 + m00 + m11 + m22,
        ],
        axis=-1,
    )
    k = np.argmax(t, axis=-1)
    out = np.empty(r.shape[:-2] + (4,))
    flat_r = r.reshape(-1, 3, 3)
    flat_t = t.reshape(-1, 4)
    flat_k = k.reshape(-1)
    flat_o = out.reshape(-1, 4)
    for i in range(flat_r.shape[0]):
        m = flat_r[i]
        s = 2.0 * np.sqrt(max(flat_t[i, flat_k[i]], 0.0))
        if flat_k[i] == 0:
            v = (
                0.25 * s,
                (m[0, 1] + m[1, 0]) / s,
                (m[0, 2] + m[2, 0]) / s,
                (m[2, 1] - m[1, 2]) / s,
            )
        elif flat_k[i] == 1:
            v = (
                (m[0, 1] + m[1, 0]) / s,
                0.25 * s,
                (m[1, 2] + m[2, 1]) / s,
                (m[0, 2] - m[2, 0]) / s,
            )
        elif flat_k[i] == 2:
            v = (
                (m[0, 2] + m[2, 0]) / s,
                (m[1, 2] + m[2, 1]) / s,
                0.25 * s,
                (m[1, 0] - m[0, 1]) / s,
            )
        else:
            v = (
                (m[2, 1] - m[1, 2]) / s,
                (m[0, 2] - m[2, 0]) / s,
                (m[1, 0] - m[0, 1]) / s,
                0.25 * s,
            )
        flat_o[i] = v
    out = out / np.linalg.norm(out, axis=-1, keepdims=True)
    return np.where(out[..., 3:4] < 0, -out, out)


def euler_from_matrix(r: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(yaw, pitch, roll) of rotation matrices (..., 3, 3), R = Rz(yaw) Ry(pitch) Rx(roll).

    Pitch is in [-pi/2, pi/2]; yaw and roll in [-pi, pi].
    """
    r = np.asarray(r, dtype=np.float64)
    pitch = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    return yaw, pitch, roll


def quaternion_from_euler(yaw: ArrayLike, pitch: ArrayLike, roll: ArrayLike) -> FloatArray:
    """Quaternions (..., 4), (x, y, z, w), of intrinsic Z-Y-X angles."""
    y, p, r = (np.asarray(a, dtype=np.float64) for a in (yaw, pitch, roll))
    return quaternion_from_matrix(rotation(y, p, r))


def rigid_body_pose(
    origin: ArrayLike, yaw: ArrayLike, pitch: ArrayLike, roll: ArrayLike, robot: RobotModel
) -> tuple[FloatArray, FloatArray]:
    """The tracked rigid body's (position (..., 3), quaternion (..., 4)) of a robot pose.

    ``origin`` (..., 3) is O = S_middle,2 in the world; the rigid body sits at the robot file's
    ``rigid_body_offset`` in B and its axes are B's.
    """
    rot = rotation(np.asarray(yaw, float), np.asarray(pitch, float), np.asarray(roll, float))
    offset = np.asarray(robot.rigid_body_offset, dtype=np.float64)
    position = np.asarray(origin, dtype=np.float64) + rot @ offset
    return position, quaternion_from_matrix(rot)


def base_from_rigid_body(
    position: ArrayLike, quaternion: ArrayLike, robot: RobotModel
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """O (S_middle,2) (..., 3) and (yaw, pitch, roll) of a tracked rigid-body pose.

    Inverse of :func:`rigid_body_pose`. Raises :class:`PoseError` for a bad quaternion or a
    non-finite position.
    """
    p = np.asarray(position, dtype=np.float64)
    if p.shape[-1:] != (3,) or not np.all(np.isfinite(p)):
        raise PoseError(f"position must be finite (..., 3), got {p.shape}")
    rot = matrix_from_quaternion(quaternion)
    offset = np.asarray(robot.rigid_body_offset, dtype=np.float64)
    origin = p - rot @ offset
    yaw, pitch, roll = euler_from_matrix(rot)
    return origin, yaw, pitch, roll


def base_from_rigid_body_scalar(
    position: Sequence[float],
    quaternion: Sequence[float],
    offset: Sequence[float],
    *,
    tolerance: float = 1e-3,
) -> tuple[tuple[float, float, float], float, float, float]:
    """:func:`base_from_rigid_body` of one pose in plain floats: O (S_middle,2) and (yaw,
    pitch, roll) of the rigid body at ``position`` (3,) with ``quaternion`` (4,) (x, y, z, w),
    ``offset`` (3,) the rigid body's offset in B (the robot file's ``rigid_body_offset``).

    The same formulas as the vectorised form without numpy: a pose arrives every 10 ms, and
    there a few scalar operations cost far less than numpy's per-call overhead (measured by
    ``benchmarks/bench_wakeup.py``). Raises :class:`PoseError` as the vectorised form does.
    """
    if len(position) != 3 or not all(math.isfinite(v) for v in position):
        raise PoseError(f"position must be 3 finite numbers, got {tuple(position)}")
    if len(quaternion) != 4:
        raise PoseError(f"a quaternion has 4 entries (x, y, z, w), got {len(quaternion)}")
    if not all(math.isfinite(v) for v in quaternion):
        raise PoseError("quaternion is not finite")
    x, y, z, w = (float(v) for v in quaternion)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if abs(n - 1.0) > tolerance:
        raise PoseError(f"quaternion norm {n:.6f} is not 1")
    x, y, z, w = x / n, y / n, z / n, w / n
    r00 = 1 - 2 * (y * y + z * z)
    r01 = 2 * (x * y - z * w)
    r02 = 2 * (x * z + y * w)
    r10 = 2 * (x * y + z * w)
    r11 = 1 - 2 * (x * x + z * z)
    r12 = 2 * (y * z - x * w)
    r20 = 2 * (x * z - y * w)
    r21 = 2 * (y * z + x * w)
    r22 = 1 - 2 * (x * x + y * y)
    ox, oy, oz = (float(v) for v in offset)
    origin = (
        float(position[0]) - (r00 * ox + r01 * oy + r02 * oz),
        float(position[1]) - (r10 * ox + r11 * oy + r12 * oz),
        float(position[2]) - (r20 * ox + r21 * oy + r22 * oz),
    )
    pitch = math.asin(min(max(-r20, -1.0), 1.0))
    yaw = math.atan2(r10, r00)
    roll = math.atan2(r21, r22)
    return origin, yaw, pitch, roll
