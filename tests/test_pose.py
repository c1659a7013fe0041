"""Orientation helpers against the kinematics' rotation matrix, seeded random inputs."""

from __future__ import annotations

import numpy as np
import pytest

from shared.kinematics import rotation
from shared.pose import (
    PoseError,
    base_from_rigid_body,
    base_from_rigid_body_scalar,
    euler_from_matrix,
    matrix_from_quaternion,
    quaternion_from_euler,
    quaternion_from_matrix,
    rigid_body_pose,
    wrap_angle,
)
from shared.robot import RobotModel


def _angles(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (
        rng.uniform(-np.pi, np.pi, n),
        rng.uniform(-1.5, 1.5, n),
        rng.uniform(-np.pi, np.pi, n),
    )


def test_quaternion_round_trip_matches_rotation() -> None:
    rng = np.random.default_rng(1)
    y, p, r = _angles(rng, 500)
    rot = rotation(y, p, r)
    q = quaternion_from_matrix(rot)
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0)
    assert np.all(q[:, 3] >= 0)
    assert np.allclose(matrix_from_quaternion(q), rot, atol=1e-12)
    y2, p2, r2 = euler_from_matrix(rot)
    assert np.allclose(wrap_angle(y2 - y), 0, atol=1e-9)
    assert np.allclose(p2, p, atol=1e-9)
    assert np.allclose(wrap_angle(r2 - r), 0, atol=1e-9)


def test_quaternion_axis_angle_convention() -> None:
    # yaw of +90 deg about z: Hamilton (x, y, z, w) = (0, 0, sin 45, cos 45)
    q = quaternion_from_euler(np.pi / 2, 0.0, 0.0)
    assert np.allclose(q, [0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    # pitch > 0 is nose down: x_B gets a negative z component
    rot = matrix_from_quaternion(quaternion_from_euler(0.0, 0.3, 0.0))
    assert rot[2, 0] < 0


def test_rigid_body_round_trip() -> None:
    rng = np.random.default_rng(2)
    robot = RobotModel()
    y, p, r = _angles(rng, 100)
    o = rng.normal(size=(100, 3))
    pos, quat = rigid_body_pose(o, y, p, r, robot)
    # the rigid body is at the base centre, L_b/2 along x_B
    assert np.allclose(np.linalg.norm(pos - o, axis=-1), robot.geometry.base_length / 2)
    o2, y2, p2, r2 = base_from_rigid_body(pos, quat, robot)
    assert np.allclose(o2, o, atol=1e-12)
    assert np.allclose(wrap_angle(y2 - y), 0, atol=1e-9)


@pytest.mark.parametrize(
    "quat", [[0, 0, 0, 0], [0, 0, 0, 2], [np.nan, 0, 0, 1], [0, 0, 1]], ids=str
)
def test_bad_quaternions_raise(quat: list[float]) -> None:
    with pytest.raises(PoseError):
        matrix_from_quaternion(quat)


def test_scalar_base_from_rigid_body_equals_the_vectorised_one() -> None:
    rng = np.random.default_rng(3)
    robot = RobotModel()
    offset = (0.1, -0.02, 0.05)  # off-axis, so every row of the rotation counts
    y, p, r = _angles(rng, 300)
    o = rng.normal(size=(300, 3))
    rot = rotation(y, p, r)
    pos = o + rot @ np.asarray(offset)
    quat = quaternion_from_matrix(rot) * rng.uniform(0.9995, 1.0005, (300, 1))  # not unit
    for i in range(300):
        o_s, y_s, p_s, r_s = base_from_rigid_body_scalar(pos[i].tolist(), quat[i].tolist(), offset)
        rot_v = matrix_from_quaternion(quat[i])
        y_v, p_v, r_v = euler_from_matrix(rot_v)
        assert np.allclose(o_s, pos[i] - rot_v @ np.asarray(offset), rtol=0, atol=1e-12)
        assert (y_s, p_s, r_s) == pytest.approx((float(y_v), float(p_v), float(r_v)), abs=1e-12)
    o_d, *_ = base_from_rigid_body_scalar(
        pos[0].tolist(), quat[0].tolist(), robot.rigid_body_offset
    )
    assert np.allclose(o_d, base_from_rigid_body(pos[0], quat[0], robot)[0], atol=1e-12)


@pytest.mark.parametrize(
    ("position", "quat"),
    [
        ([0, 0, 0], [0, 0, 0, 0]),
        ([0, 0, 0], [0, 0, 0, 2]),
        ([0, 0, 0], [np.nan, 0, 0, 1]),
        ([0, 0, 0], [0, 0, 1]),
        ([np.inf, 0, 0], [0, 0, 0, 1]),
        ([0, 0], [0, 0, 0, 1]),
    ],
    ids=str,
)
def test_scalar_base_from_rigid_body_refuses_what_the_vectorised_one_refuses(
    position: list[float], quat: list[float]
) -> None:
    with pytest.raises(PoseError):
        base_from_rigid_body_scalar(position, quat, (0.1, 0.0, 0.0))
    with pytest.raises(PoseError):
        base_from_rigid_body(position, quat, RobotModel())
