"""The simulated world with physics: the robot of ``services.sim.mjcf`` in MuJoCo.

Same interface as :class:`services.sim.world.QuasiStaticWorld` (``step``, ``q``,
``flippers``, ``joint_state``, ``mocap``), so ``flipper-sim --physics mujoco`` runs the rest
of the system unchanged. Each :meth:`MujocoWorld.step` of ``dt`` s:

- the tracks' own speed follows the command with the first-order lag ``track_time_constant``
  (the motors) and drives every belt sphere of its side (``surfacevel``: v / r about the
  sphere's lateral axis);
- the flipper servos' set-points move towards the command at ``flipper_speed_max`` (the
  motors' profile velocity) and the position actuators (kp, kv, torque limit) follow them:
  a flipper pressed on an edge lags, as a real one does;
- MuJoCo integrates ``round(dt / timestep)`` steps (the remainder carried to the next call).

Measured: track speeds are the motors' speeds (what the encoders report), flipper angles the
hinge angles. The mocap is the base body's pose (O and B's axes; the rigid-body offset added
as for the quasi-static world). Leaving the terrain raises :class:`WorldError`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.sim.mjcf import FLIPPERS, PhysicsSettings, belt_geoms, robot_mjcf, terrain_from_map
from services.sim.world import JointState, Params, WorldError, WorldParams, rest_pose
from shared.elevation import ElevationMap
from shared.inflation import inflate_map
from shared.kinematics import NQ, OX, OZ, PITCH, ROLL, YAW, rotation
from shared.pose import euler_from_matrix, quaternion_from_matrix
from shared.robot import RobotModel

FloatArray = NDArray[np.float64]

SETTLE_TIME = 0.3  # s of physics with the motors still, after placing the robot at rest
DROP_HEIGHT = 0.002  # m above its quasi-static rest pose the robot is placed


def _mujoco() -> Any:
    # the renderer (services.sim.render) needs its GL backend chosen before mujoco's first
    # import; headless EGL unless the user chose another
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import mujoco
    except ImportError as exc:  # pragma: no cover - an install problem, said clearly
        raise RuntimeError(
            "the mujoco physics backend needs the mujoco package (pip install mujoco)"
        ) from exc
    return mujoco


class MujocoWorld:
    """The robot on ``emap`` (the elevation map, not inflated) in MuJoCo.

    ``params``: track slip (unused: the physics decides), flipper speed and track time constant
    (a ``SimConfig``); ``settings``: the physics model's parameters; (``x``, ``y``) O's start,
    ``yaw``, ``flippers`` (4,) rad.
    """

    def __init__(
        self,
        emap: ElevationMap,
        robot: RobotModel,
        params: WorldParams | None = None,
        settings: PhysicsSettings | None = None,
        x: float = 0.0,
        y: float = 0.0,
        yaw: float = 0.0,
        flippers: Sequence[float] | FloatArray = (0.0, 0.0, 0.0, 0.0),
    ) -> None:
        mujoco = _mujoco()
        p = params if params is not None else Params()
        self.settings = settings if settings is not None else PhysicsSettings()
        self.robot = robot
        self.flipper_speed_max = float(p.flipper_speed_max)
        self.track_time_constant = float(p.track_time_constant)
        lim = robot.limits
        fl = np.clip(np.asarray(flippers, dtype=np.float64), lim.flipper_min, lim.flipper_max)
        if fl.shape != (4,) or not np.all(np.isfinite(fl)):
            raise ValueError(f"flippers must be 4 finite angles, got {flippers!r}")
        self.terrain = terrain_from_map(emap, self.settings.hfield_resolution)
        # start where the quasi-static solver says the robot rests, a little above
        rest = rest_pose(inflate_map(emap, robot.geometry.wheel_radius), robot, x, y, yaw, fl)
        self.xml = robot_mjcf(
            robot, self.terrain, self.settings, (rest.x, rest.y, rest.z + DROP_HEIGHT), yaw
        )
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.model.hfield_data[:] = self.terrain.normalised()
        self.data = mujoco.MjData(self.model)
        self._mj = mujoco
        m = self.model
        self._base = m.body("base").id
        self._joint_q = np.array([m.jnt_qposadr[m.joint(n).id] for n in FLIPPERS])
        self._act = np.array([m.actuator(n).id for n in FLIPPERS])
        names = [m.geom(i).name for i in range(m.ngeom)]
        belts = belt_geoms(names)
        self._belts = (np.array(belts["l"]), np.array(belts["r"]))
        self._r = robot.geometry.wheel_radius
        # the base pitched and rolled as at rest, the flippers at their start angles
        rot = rotation(np.array(yaw), np.array(rest.pitch), np.array(rest.roll))
        qx, qy, qz, qw = quaternion_from_matrix(rot)
        self.data.qpos[3:7] = (qw, qx, qy, qz)
        self.data.qpos[self._joint_q] = fl
        self._setpoint = fl.copy()
        self.data.ctrl[self._act] = fl
        self._tracks = np.zeros(2)
        self._carry = 0.0
        self.time = 0.0
        mujoco.mj_forward(self.model, self.data)
        for _ in range(int(round(SETTLE_TIME / self.settings.timestep))):
            mujoco.mj_step(self.model, self.data)
        self._check_inside()

    # -- state ---------------------------------------------------------------------------------

    def _rotation(self) -> FloatArray:
        return np.asarray(self.data.xmat[self._base], dtype=np.float64).reshape(3, 3).copy()

    @property
    def q(self) -> FloatArray:
        """The configuration (NQ,): O, yaw, pitch, roll, flippers (a copy)."""
        out = np.zeros(NQ)
        out[OX : OZ + 1] = self.data.xpos[self._base]
        yaw, pitch, roll = euler_from_matrix(self._rotation())
        out[YAW], out[PITCH], out[ROLL] = float(yaw), float(pitch), float(roll)
        out[6:10] = self.flippers
        return out

    @property
    def flippers(self) -> FloatArray:
        """Measured flipper angles (4,) alpha_l, alpha_r, beta_l, beta_r (rad)."""
        return np.asarray(self.data.qpos[self._joint_q], dtype=np.float64).copy()

    @property
    def flipper_torques(self) -> FloatArray:
        """The flipper servos' torques now (4,) N m, alpha_l, alpha_r, beta_l, beta_r."""
        return np.asarray(self.data.actuator_force[self._act], dtype=np.float64).copy()

    @property
    def track_speeds(self) -> FloatArray:
        return self._tracks.copy()

    def joint_state(self) -> JointState:
        return JointState(self._tracks.copy(), self.flippers)

    def mocap(self) -> tuple[FloatArray, FloatArray]:
        """The motion-capture rigid body: position (3,) and quaternion (4,) x, y, z, w."""
        rot = self._rotation()
        offset = np.asarray(self.robot.rigid_body_offset, dtype=np.float64)
        position = np.asarray(self.data.xpos[self._base], dtype=np.float64) + rot @ offset
        return position, quaternion_from_matrix(rot)

    # -- stepping ------------------------------------------------------------------------------

    def step(
        self,
        dt: float,
        track_left_cmd: float,
        track_right_cmd: float,
        flipper_cmd: ArrayLike | None = None,
    ) -> None:
        """Advance by ``dt`` s under track speed commands (m/s) and flipper commands (4,) rad
        (None: hold the servo set-points). Raises :class:`WorldError` off the terrain."""
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a positive number of seconds, got {dt}")
        cmd = np.array([track_left_cmd, track_right_cmd], dtype=np.float64)
        if not np.all(np.isfinite(cmd)):
            raise ValueError(f"track commands must be finite, got {cmd}")
        lim = self.robot.limits
        cmd = np.clip(cmd, -lim.track_speed_max, lim.track_speed_max)
        if flipper_cmd is not None:
            f = np.asarray(flipper_cmd, dtype=np.float64)
            if f.shape != (4,) or not np.all(np.isfinite(f)):
                raise ValueError(f"flipper_cmd must be 4 finite angles, got {flipper_cmd!r}")
            target = np.clip(f, lim.flipper_min, lim.flipper_max)
        else:
            target = self._setpoint
        ts = self.settings.timestep
        n = int((dt + self._carry) / ts + 1e-9)
        self._carry = dt + self._carry - n * ts
        tau = self.track_time_constant
        gain = 1.0 if tau == 0.0 else -math.expm1(-ts / tau)
        reach = self.flipper_speed_max * ts
        sv = self.model.geom_surfacevel
        for _ in range(n):
            self._tracks = self._tracks + gain * (cmd - self._tracks)
            self._setpoint = self._setpoint + np.clip(target - self._setpoint, -reach, reach)
            self.data.ctrl[self._act] = self._setpoint
            sv[self._belts[0], 4] = self._tracks[0] / self._r
            sv[self._belts[1], 4] = self._tracks[1] / self._r
            self._mj.mj_step(self.model, self.data)
        self.time += n * ts
        self._check_inside()

    def _check_inside(self) -> None:
        x, y = (float(v) for v in self.data.xpos[self._base][:2])
        cx, cy = self.terrain.centre
        hx, hy = self.terrain.half_size
        if abs(x - cx) > hx or abs(y - cy) > hy:
            raise WorldError(f"O at ({x:.3f}, {y:.3f}) is off the terrain")
        if not np.all(np.isfinite(self.data.qpos)):
            raise WorldError("the physics diverged (non-finite state)")
