"""The compiled body segments (``shared.body_kernels``) against ``Checker.body_segments_numpy``
bit for bit: seeded random configurations of any attitude and flipper angles, batches of
several sizes (numpy's vectorised loops treat an array's tail apart), and the robot's own
geometry as well as another."""

from __future__ import annotations

import numpy as np
import pytest

from shared.checks import Checker
from shared.contact import Grid
from shared.kinematics import NQ
from shared.planner_config import PlannerConfig
from shared.robot import RobotModel, load_robot


def _checker(robot: RobotModel, resolution: float) -> Checker:
    return Checker(Grid(np.zeros((10, 10)), resolution, (0.0, 0.0)), robot, PlannerConfig())


def _configurations(rng: np.random.Generator, n: int) -> np.ndarray:
    q = np.empty((n, NQ))
    q[:, :3] = rng.uniform(-2.0, 2.0, (n, 3))
    q[:, 3:6] = rng.uniform(-np.pi, np.pi, (n, 3))
    q[:, 6:] = rng.uniform(-2.0, 2.0, (n, 4))
    q[: n // 4, 4:6] = 0.0  # level poses
    return q


@pytest.mark.parametrize("n", [1, 3, 8, 17, 301])
@pytest.mark.parametrize("resolution", [0.003, 0.01])
def test_body_segments_equal_numpy_bit_for_bit(n: int, resolution: float) -> None:
    rng = np.random.default_rng(n * 31 + int(resolution * 1000))
    robot = load_robot()
    other = robot.model_copy(
        update={
            "geometry": robot.geometry.model_copy(
                update={"base_length": 0.31, "track_separation": 0.23, "rear_flipper_length": 0.2}
            )
        }
    )
    for model in (robot, other):
        ck = _checker(model, resolution)
        q = _configurations(rng, n)
        a, b = ck.body_segments(q)
        ra, rb = ck.body_segments_numpy(q)
        per = 2 + ck.belly_b.size + 4
        assert a.shape == ra.shape == (n * per, 3)
        assert np.array_equal(a, ra) and np.array_equal(b, rb)
        # and they are the body: the left track from S_l2, 0.5 * separation left of O
        assert np.allclose(np.linalg.norm(b[::per] - a[::per], axis=1), model.geometry.base_length)


@pytest.mark.parametrize("n", [1, 2, 7, 300])
def test_rotation_rows_equal_rotation_bit_for_bit(n: int) -> None:
    """The compiled rotation of N configurations is ``rotation``'s, bit for bit (angles over
    several turns, exact zeros and -0.0, a strided column as input); other shapes go to
    ``rotation`` itself."""
    from shared.kinematics import rotation, rotation_rows

    rng = np.random.default_rng(40 + n)
    q = rng.uniform(-7.0, 7.0, (n, 10))
    q[rng.random((n, 10)) < 0.1] = 0.0
    q[rng.random((n, 10)) < 0.05] = -0.0
    yaw, pitch, roll = q[:, 3], q[:, 4], q[:, 5]  # strided views
    got, want = rotation_rows(yaw, pitch, roll), rotation(yaw, pitch, roll)
    assert got.shape == (n, 3, 3)
    assert np.array_equal(got.view(np.int64), want.view(np.int64))
    grid = rng.uniform(-1, 1, (3, n))
    assert np.array_equal(rotation_rows(grid, grid, grid), rotation(grid, grid, grid))


def test_lazy_flipper_tips_are_the_skeleton_formulas() -> None:
    """A skeleton's flipper tips, computed when first asked for (also after ``take``), are
    S1 + L_front (cos alpha x_B + sin alpha z_B) and S2 + L_rear (-cos beta x_B + sin beta
    z_B), with the front and rear lengths apart (a robot whose two differ), bit for bit; and
    a configuration changed after ``skeleton`` does not change them."""
    from shared.kinematics import ALPHA_L, ALPHA_R, BETA_L, BETA_R, rotation, skeleton
    from shared.robot import load_robot

    base = load_robot()
    geometry = base.geometry.model_copy(
        update={"front_flipper_length": 0.11, "rear_flipper_length": 0.17}
    )
    robot = base.model_copy(update={"geometry": geometry})
    rng = np.random.default_rng(3)
    q = rng.uniform(-1.0, 1.0, (9, 10))
    sk = skeleton(q, robot)
    rot = rotation(q[:, 3], q[:, 4], q[:, 5])
    xb, zb = rot[:, :, 0], rot[:, :, 2]

    def tip(p: np.ndarray, a: np.ndarray, length: float, sgn: float) -> np.ndarray:
        return p + length * (sgn * np.cos(a)[:, None] * xb + np.sin(a)[:, None] * zb)

    want = {
        "l0": tip(sk.l1, q[:, ALPHA_L], 0.11, 1.0),
        "r0": tip(sk.r1, q[:, ALPHA_R], 0.11, 1.0),
        "l3": tip(sk.l2, q[:, BETA_L], 0.17, -1.0),
        "r3": tip(sk.r2, q[:, BETA_R], 0.17, -1.0),
    }
    q[:, 6:] = 0.0  # after skeleton(): must not matter
    idx = np.array([4, 0, 4])
    taken = sk.take(idx)
    for name, w in want.items():
        assert np.array_equal(getattr(sk, name), w), name
        assert np.array_equal(getattr(taken, name), w[idx]), name


def test_rotation_rows_takes_other_types_to_rotation() -> None:
    """float32 angles go to ``rotation`` (which multiplies in float32), not to the float64
    loop."""
    from shared.kinematics import rotation, rotation_rows

    a = np.linspace(-3.0, 3.0, 11, dtype=np.float32)
    assert np.array_equal(rotation_rows(a, a, a), rotation(a, a, a))
