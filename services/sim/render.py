"""A rendered view of a run in the MuJoCo world: an image strip of the robot crossing.

Rendered after the run from what was recorded (tracked poses and measured flipper angles put
back into the generated model), so rendering costs the real-time loop nothing. Headless:
MuJoCo's offscreen renderer with ``MUJOCO_GL=egl`` (set here unless already chosen).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from services.sim.mjcf import FLIPPERS, PhysicsSettings, robot_mjcf, terrain_from_map
from shared.elevation import ElevationMap
from shared.pose import base_from_rigid_body, matrix_from_quaternion
from shared.robot import RobotModel

FloatArray = NDArray[np.float64]

FRAME_WIDTH = 320  # px per frame
FRAME_HEIGHT = 240
CAMERA_DISTANCE = 0.9  # m from the robot's base centre
CAMERA_AZIMUTH = 60.0  # deg: looking along (+x, +y), from behind on the right: +x to the right
CAMERA_ELEVATION = -18.0  # deg


def render_frames(
    emap: ElevationMap,
    robot: RobotModel,
    settings: PhysicsSettings,
    positions: FloatArray,
    quaternions: FloatArray,
    flippers: FloatArray,
) -> NDArray[np.uint8]:
    """Images (N, H, W, 3) of the robot at N recorded poses: rigid-body ``positions`` (N, 3),
    ``quaternions`` (N, 4) x, y, z, w, and flipper angles (N, 4) rad."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    quaternions = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
    flippers = np.asarray(flippers, dtype=np.float64).reshape(-1, 4)
    if not positions.shape[0] == quaternions.shape[0] == flippers.shape[0] > 0:
        raise ValueError("need as many (>= 1) positions, quaternions and flipper sets")
    terrain = terrain_from_map(emap, settings.hfield_resolution)
    model = mujoco.MjModel.from_xml_string(
        robot_mjcf(robot, terrain, settings, (0.0, 0.0, 0.0), 0.0)
    )
    model.hfield_data[:] = terrain.normalised()
    data = mujoco.MjData(model)
    joints = [model.jnt_qposadr[model.joint(n).id] for n in FLIPPERS]
    centre = np.array([0.5 * robot.geometry.base_length, 0.0, 0.0])
    out = np.zeros((positions.shape[0], FRAME_HEIGHT, FRAME_WIDTH, 3), dtype=np.uint8)
    with mujoco.Renderer(model, FRAME_HEIGHT, FRAME_WIDTH) as renderer:
        camera = mujoco.MjvCamera()
        camera.distance = CAMERA_DISTANCE
        camera.azimuth = CAMERA_AZIMUTH
        camera.elevation = CAMERA_ELEVATION
        for i, (p, q, f) in enumerate(zip(positions, quaternions, flippers, strict=True)):
            origin, _, _, _ = base_from_rigid_body(p, q, robot)
            data.qpos[0:3] = origin
            data.qpos[3:7] = (q[3], q[0], q[1], q[2])  # MuJoCo's (w, x, y, z)
            data.qpos[joints] = f
            mujoco.mj_forward(model, data)
            camera.lookat[:] = origin + matrix_from_quaternion(q) @ centre
            renderer.update_scene(data, camera)
            out[i] = renderer.render()
    return out


def write_strip(frames: NDArray[np.uint8], path: Path) -> None:
    """The frames side by side (1 x N) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    strip = np.concatenate(list(frames), axis=1)
    plt.imsave(path, strip)
