"""A rendered view of a run in the MuJoCo world: an image strip of the robot crossing.

Rendered after the run from what was recorded (tracked poses and measured flipper angles put
back into the generated model), so rendering costs the real-time loop nothing. Headless:
MuJoCo's offscreen renderer with ``MUJOCO_GL=egl`` (set here unless already chosen).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from services.sim.mjcf import FLIPPERS, PhysicsSettings, robot_mjcf, terrain_from_map
from shared.elevation import ElevationMap
from shared.pose import base_from_rigid_body, matrix_from_quaternion
from shared.robot import RobotModel

if TYPE_CHECKING:
    from shared.run_report import RunLog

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


GIF_FRAMES = 40  # images in the animation
GIF_FPS = 8.0


def write_gif(frames: NDArray[np.uint8], path: Path, fps: float = GIF_FPS) -> None:
    """The frames as a looping GIF at ``fps`` (Pillow, which matplotlib brings)."""
    from PIL import Image

    if frames.shape[0] == 0:
        raise ValueError("no frames to animate")
    images = [Image.fromarray(f) for f in frames]
    tmp = path.parent / f".{path.name}.tmp.gif"
    try:
        images[0].save(
            tmp,
            save_all=True,
            append_images=images[1:],
            duration=int(round(1000.0 / fps)),
            loop=0,
        )
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def render_run(
    log: RunLog,
    emap: ElevationMap,
    robot: RobotModel,
    settings: PhysicsSettings,
    out: Path,
    *,
    strip_frames: int = 6,
    gif_frames: int = GIF_FRAMES,
) -> list[str]:
    """``render.png`` (``strip_frames`` moments side by side) and ``render.gif`` (``gif_frames``
    moments) of a recorded run (a ``shared.run_report.RunLog``: its valid poses and the
    measured flippers at their times) in ``out``; the file names written. ValueError when
    the log has no valid pose or no servo state."""
    valid = np.flatnonzero(log.pose_valid)
    state_t = log.state_t
    if valid.size == 0 or state_t.size == 0:
        raise ValueError("no valid pose or servo state recorded")
    written = []
    for name, n in (("render.png", strip_frames), ("render.gif", gif_frames)):
        if n <= 0:
            continue
        pick = valid[np.linspace(0, valid.size - 1, n).round().astype(int)]
        at = np.searchsorted(state_t, log.pose_t[pick]).clip(0, state_t.size - 1)
        frames = render_frames(
            emap,
            robot,
            settings,
            log.pose_position[pick],
            log.pose_quaternion[pick],
            log.state_flippers[at],
        )
        if name.endswith(".png"):
            write_strip(frames, out / name)
        else:
            write_gif(frames, out / name)
        written.append(name)
    return written
