"""The MuJoCo physics world: the generated model, driving, flipper conventions, the terrain."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest

from services.sim.mjcf import PhysicsSettings, robot_mjcf, terrain_from_map
from services.sim.mujoco_world import MujocoWorld
from services.sim.world import Params, WorldError
from shared.elevation import ElevationMap
from shared.maps import load_map
from shared.robot import load_robot

ROBOT = load_robot()
FLAT = load_map("flat", (0.0, 0.0), (1.5, 0.0))


def _tip(world: MujocoWorld, joint: str) -> np.ndarray:
    m = world.model
    ids = [i for i in range(m.ngeom) if m.geom(i).name.startswith(joint + "_")]
    return np.asarray(world.data.geom_xpos[ids[-1]], dtype=np.float64).copy()


def test_generated_model_loads_and_follows_the_robot_file() -> None:
    terrain = terrain_from_map(FLAT, 0.01)
    xml = robot_mjcf(ROBOT, terrain, PhysicsSettings(), (0.0, 0.0, 0.04), 0.3)
    root = ET.fromstring(xml)
    model = mujoco.MjModel.from_xml_string(xml)
    assert model.nu == 4 and model.njnt == 5  # free base + four hinges
    g = ROBOT.geometry
    tracks = [e for e in root.iter("geom") if e.get("name", "").startswith("track_l_")]
    xs = sorted(float(e.get("pos", "0 0 0").split()[0]) for e in tracks)
    assert xs[0] == 0.0 and math.isclose(xs[-1], g.base_length)
    assert max(np.diff(xs)) <= PhysicsSettings().track_spacing + 1e-12
    for e in tracks:
        assert float(e.get("size", "0")) == g.wheel_radius
    total = float(np.sum(model.body_mass))
    assert math.isclose(total, ROBOT.mass.mass, rel_tol=1e-9)
    lo, hi = (float(v) for v in root.find(".//joint[@name='alpha_l']").get("range").split())
    assert (lo, hi) == pytest.approx((ROBOT.limits.flipper_min, ROBOT.limits.flipper_max))


def test_terrain_resampling_keeps_the_highest_cell() -> None:
    rng = np.random.default_rng(5)
    h = rng.uniform(0.0, 0.1, (40, 60))
    emap = ElevationMap(h, 0.005, (1.0, -2.0))
    t = terrain_from_map(emap, 0.01)
    assert t.heights.shape == (20, 30) and t.resolution == pytest.approx(0.01)
    for r in range(20):
        for c in range(30):
            assert t.heights[r, c] == h[2 * r : 2 * r + 2, 2 * c : 2 * c + 2].max()
    # block (0, 0)'s centre is the mean of its four cell centres
    assert t.origin == pytest.approx((1.0025, -1.9975))
    with pytest.raises(ValueError, match="finer"):
        terrain_from_map(emap, 0.002)
    h[3, 4] = np.nan
    with pytest.raises(ValueError, match="unknown"):
        terrain_from_map(ElevationMap(h, 0.005, (0.0, 0.0)), 0.01)


def test_height_field_rows_are_y_and_columns_x() -> None:
    """A sphere dropped over a bump at a known cell lands on it (not on a transposed map)."""
    h = np.zeros((41, 61))
    h[30:36, 10:16] = 0.05  # rows 30-35 (y), cols 10-15 (x)
    emap = ElevationMap(h, 0.01, (0.0, 0.0))
    t = terrain_from_map(emap, 0.01)
    xml = robot_mjcf(ROBOT, t, PhysicsSettings(), (0.0, 0.0, 0.5), 0.0)
    root = ET.fromstring(xml)
    wb = root.find("worldbody")
    assert wb is not None
    ET.SubElement(wb, "body", name="ball", pos="0.125 0.325 0.2").append(ET.Element("freejoint"))
    ball = wb.find("body[@name='ball']")
    assert ball is not None
    ET.SubElement(ball, "geom", type="sphere", size="0.01", mass="0.1")
    model = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    model.hfield_data[:] = t.normalised()
    data = mujoco.MjData(model)
    for _ in range(500):
        mujoco.mj_step(model, data)
    z = data.body("ball").xpos[2]
    assert z == pytest.approx(0.05 + 0.01, abs=3e-3)


@pytest.mark.slow
def test_drives_straight_at_the_commanded_speed_on_flat_ground() -> None:
    world = MujocoWorld(FLAT, ROBOT, Params(track_time_constant=0.0), x=0.2, y=0.1, yaw=0.0)
    x0, y0 = world.q[0], world.q[1]
    speed = 0.15
    for _ in range(100):  # 1 s to get going
        world.step(0.01, speed, speed)
    xa = world.q[0]
    for _ in range(int(round(1.0 / speed / 0.01))):  # 1 m at the commanded speed
        world.step(0.01, speed, speed)
    q = world.q
    travelled = q[0] - xa
    assert travelled == pytest.approx(1.0, rel=0.05)
    assert abs(q[1] - y0) < 0.005
    assert abs(math.degrees(q[3])) < 0.5
    assert q[0] > x0
    np.testing.assert_allclose(world.joint_state().track_speeds, [speed, speed])


@pytest.mark.slow
def test_turns_the_way_the_tracks_say() -> None:
    world = MujocoWorld(FLAT, ROBOT, x=0.5, y=0.0)
    for _ in range(200):
        world.step(0.01, -0.05, 0.05)  # right track forward: turn left (yaw up)
    assert world.q[3] > math.radians(10)


def test_flippers_reach_their_commands_tip_up_positive() -> None:
    world = MujocoWorld(FLAT, ROBOT, x=0.5, y=0.0)
    before = {j: _tip(world, j) for j in ("alpha_l", "alpha_r", "beta_l", "beta_r")}
    cmd = np.array([0.5, 0.4, 0.3, 0.6])
    for _ in range(100):
        world.step(0.01, 0.0, 0.0, cmd)
    np.testing.assert_allclose(world.flippers, cmd, atol=0.02)
    for j in before:
        after = _tip(world, j)
        assert after[2] > before[j][2] + 0.03, j  # the tip went up
    # front tips pulled back towards the base, rear tips forwards
    assert _tip(world, "alpha_l")[0] < before["alpha_l"][0]
    assert _tip(world, "beta_l")[0] > before["beta_l"][0]


def test_leaving_the_terrain_is_a_world_error() -> None:
    small = ElevationMap(np.zeros((40, 60)), 0.01, (0.0, 0.0))
    world = MujocoWorld(small, ROBOT, Params(track_time_constant=0.0), x=0.2, y=0.2)
    with pytest.raises(WorldError, match="off the terrain"):
        for _ in range(1000):
            world.step(0.01, 0.2, 0.2)


@pytest.mark.slow
def test_the_physics_can_say_no() -> None:
    """Flippers held flat at low friction: the robot stalls at the step face; flippers up at
    the calibrated friction: it climbs (open loop, both)."""
    step = load_map("step:angle=0", (0.0, 0.0), (1.5, 0.0))
    top = float(np.nanmax(step.heights))

    def drive(friction: float, flippers: list[float]) -> np.ndarray:
        world = MujocoWorld(
            step, ROBOT, settings=PhysicsSettings(friction=friction), flippers=flippers
        )
        for _ in range(600):
            world.step(0.01, 0.15, 0.15, flippers)
        return world.q

    held = drive(0.3, [0.0, 0.0, 0.0, 0.0])
    assert held[2] < 0.5 * top and held[0] < 0.4, held
    climbed = drive(0.7, [0.7, 0.7, 0.0, 0.0])
    assert climbed[0] > held[0] + 0.3, climbed


def test_rendered_frames_show_the_robot() -> None:
    """The offscreen renderer (EGL) draws the robot at recorded poses: frames differ where
    the robot moved, and the flipper angles change the picture."""
    from services.sim.render import FRAME_HEIGHT, FRAME_WIDTH, render_frames
    from shared.pose import rigid_body_pose

    pos, quat = [], []
    for x in (0.2, 0.2, 0.6):
        p, q = rigid_body_pose(np.array([x, 0.0, 0.035]), 0.0, 0.0, 0.0, ROBOT)
        pos.append(p)
        quat.append(q)
    flippers = np.array([[0.0] * 4, [0.9, 0.9, 0.9, 0.9], [0.0] * 4])
    frames = render_frames(FLAT, ROBOT, PhysicsSettings(), np.array(pos), np.array(quat), flippers)
    assert frames.shape == (3, FRAME_HEIGHT, FRAME_WIDTH, 3) and frames.dtype == np.uint8
    assert all(float(f.std()) > 5.0 for f in frames)  # not blank
    # same place, flippers raised: a different picture; the camera follows the robot, so
    # the same flippers 0.4 m further on look alike except for the terrain's speckle
    raised = np.abs(frames[1].astype(int) - frames[0].astype(int)).mean()
    moved = np.abs(frames[2].astype(int) - frames[0].astype(int)).mean()
    assert raised > 2.0 * moved, (raised, moved)


def test_a_recorded_run_renders_to_a_strip_and_an_animation(tmp_path: Path) -> None:
    """render_run: render.png (the strip) and render.gif (a looping animation whose frames
    are the run's moments in order: the flippers rise, so consecutive frames differ)."""
    from PIL import Image

    from services.sim.render import render_run
    from shared.pose import rigid_body_pose
    from shared.run_report import RunLog

    n = 30
    xs = np.linspace(0.1, 0.6, n)
    pos, quat = zip(
        *(rigid_body_pose(np.array([x, 0.0, 0.035]), 0.0, 0.0, 0.0, ROBOT) for x in xs),
        strict=True,
    )
    t = np.arange(n) * 0.1
    log = RunLog.empty()
    log = RunLog(
        **{
            **{f: getattr(log, f) for f in log.__dataclass_fields__},
            "pose_t": t,
            "pose_position": np.array(pos),
            "pose_quaternion": np.array(quat),
            "pose_valid": np.ones(n, bool),
            "state_t": t,
            "state_track_left": np.zeros(n),
            "state_track_right": np.zeros(n),
            "state_flippers": np.repeat(np.linspace(0.0, 0.9, n)[:, None], 4, axis=1),
        }
    )
    written = render_run(log, FLAT, ROBOT, PhysicsSettings(), tmp_path, gif_frames=5)
    assert written == ["render.png", "render.gif"]
    gif = Image.open(tmp_path / "render.gif")
    assert gif.n_frames == 5 and gif.info.get("loop") == 0
    frames = []
    for i in range(gif.n_frames):
        gif.seek(i)
        frames.append(np.asarray(gif.convert("RGB"), dtype=int))
    assert all(np.abs(a - b).mean() > 0.5 for a, b in zip(frames, frames[1:], strict=False))
    with pytest.raises(ValueError, match="no valid pose"):
        render_run(RunLog.empty(), FLAT, ROBOT, PhysicsSettings(), tmp_path)


def test_a_process_that_simulates_can_render_without_mujoco_gl_set() -> None:
    """flipper experiment steps a world and then renders in one process: the world's first
    import of mujoco must choose the headless backend, or the renderer fails (it did)."""
    import os
    import subprocess
    import sys

    code = (
        "import numpy as np\n"
        "from services.sim.mjcf import PhysicsSettings\n"
        "from services.sim.mujoco_world import MujocoWorld\n"
        "from services.sim.render import render_frames\n"
        "from shared.maps import load_map\n"
        "from shared.robot import load_robot\n"
        "robot = load_robot(None)\n"
        "emap = load_map('flat', (0, 0), (0.5, 0))\n"
        "w = MujocoWorld(emap, robot)\n"
        "p, q = w.mocap()\n"
        "f = render_frames(emap, robot, PhysicsSettings(), p[None], q[None], np.zeros((1, 4)))\n"
        "print(f.shape, float(f.std()) > 5.0)\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().endswith("True"), r.stdout


def test_physics_defaults_are_the_deployments() -> None:
    from services.sim.mjcf import physics_settings
    from shared.deployment import SimConfig

    assert PhysicsSettings() == physics_settings(SimConfig())
    assert physics_settings(SimConfig(friction=1.0, flipper_kp=20.0)) == PhysicsSettings(
        friction=1.0, flipper_kp=20.0
    )
