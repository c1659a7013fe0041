"""The robot and its terrain as a MuJoCo model (MJCF), generated from the robot file.

Geometry lives in one place (``shared.robot``); nothing here is a robot constant. The model
(``../shared/docs/MUJOCO.md`` has the facts it follows):

- ``base``: a free body whose frame is B (origin O = S_middle,2, x forward, z up), holding the
  two main tracks as rows of spheres of the track radius r from S2 to S1 (spacing at most
  ``track_spacing``) and the belly (a box over the base rectangle, no belt, its faces
  ``belly_clearance`` inside the tracks' r: a chassis sits above its tracks' ground line). Its
  mass is the robot's mass less the flippers', at the robot's centre of gravity.
- four flipper bodies hinged at S_s1 (front, axis -y_B) and S_s2 (rear, axis +y_B), so each
  hinge angle *is* METHOD's tip-up-positive flipper angle; each a row of spheres from the
  hinge to the tip (spacing at most ``flipper_spacing``), a position servo (kp, kv, torque
  limit) and the joint range of the robot's limits.
- the belts: every track and flipper sphere is a conveyor (``surfacevel`` about its local y,
  set to v / r by the world each step); spheres of one side are driven by that side's speed.
- the terrain: the elevation map (not the inflated one: the spheres are the radius) as a
  height field, its lowest cell at the map's lowest height.

Heights are in metres; MuJoCo quaternions are (w, x, y, z) and are converted at this
boundary only (``services.sim.mujoco_world``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import numpy as np
from numpy.typing import NDArray

from shared.deployment import SimConfig
from shared.elevation import ElevationMap
from shared.robot import RobotModel

FloatArray = NDArray[np.float64]

FLIPPERS = ("alpha_l", "alpha_r", "beta_l", "beta_r")  # joint names = METHOD's angle names
HFIELD_BASE = 0.05  # m: the height field's solid thickness below its lowest cell
BELT_ENABLE = 1e-9  # rad/s: the belts' spin in the model, only to enable surfacevel
MIN_RELIEF = 1e-3  # m: the height field's vertical size when the map is flat


def _sim_default(name: str) -> float:
    """The default of ``SimConfig``'s field ``name``: the physics defaults live there only."""
    return float(SimConfig.model_fields[name].default)


@dataclass(frozen=True)
class PhysicsSettings:
    """What the physics model needs beyond the robot file. The deployment's ``[sim]``
    section (``SimConfig``) carries the first ten (:func:`physics_settings`), and their
    defaults are its own; the last three are the model's constants."""

    friction: float = _sim_default("friction")
    timestep: float = _sim_default("physics_timestep")
    hfield_resolution: float = _sim_default("hfield_resolution")
    track_spacing: float = _sim_default("track_spacing")
    flipper_spacing: float = _sim_default("flipper_spacing")
    flipper_mass: float = _sim_default("flipper_mass")
    belly_clearance: float = _sim_default("belly_clearance")
    flipper_kp: float = _sim_default("flipper_kp")
    flipper_kv: float = _sim_default("flipper_kv")
    flipper_torque_max: float = _sim_default("flipper_torque_max")
    flipper_damping: float = 0.05
    flipper_armature: float = 0.002
    solref_timeconst: float = 0.005

    def __post_init__(self) -> None:
        for name in (
            "friction",
            "timestep",
            "hfield_resolution",
            "track_spacing",
            "flipper_spacing",
            "flipper_mass",
            "flipper_kp",
            "flipper_torque_max",
            "solref_timeconst",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v}")
        for name in ("flipper_kv", "flipper_damping", "flipper_armature", "belly_clearance"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")


@dataclass(frozen=True)
class Terrain:
    """A height field: ``heights`` (nrow, ncol), rows = y, cols = x, on a grid of
    ``resolution`` whose cell (0, 0) centre is ``origin``; ``low`` its lowest height."""

    heights: FloatArray
    resolution: float
    origin: tuple[float, float]

    @property
    def low(self) -> float:
        return float(self.heights.min())

    @property
    def relief(self) -> float:
        return max(float(self.heights.max()) - self.low, MIN_RELIEF)

    @property
    def centre(self) -> tuple[float, float]:
        rows, cols = self.heights.shape
        return (
            self.origin[0] + 0.5 * (cols - 1) * self.resolution,
            self.origin[1] + 0.5 * (rows - 1) * self.resolution,
        )

    @property
    def half_size(self) -> tuple[float, float]:
        rows, cols = self.heights.shape
        return 0.5 * (cols - 1) * self.resolution, 0.5 * (rows - 1) * self.resolution

    def normalised(self) -> FloatArray:
        """Heights in [0, 1] of the relief, row-major (MuJoCo's ``hfield_data``)."""
        return ((self.heights - self.low) / self.relief).astype(np.float64).ravel()


def physics_settings(sim: SimConfig) -> PhysicsSettings:
    """The physics settings of a ``SimConfig`` (its fields of the same names)."""
    return PhysicsSettings(
        friction=sim.friction,
        timestep=sim.physics_timestep,
        hfield_resolution=sim.hfield_resolution,
        track_spacing=sim.track_spacing,
        flipper_spacing=sim.flipper_spacing,
        flipper_mass=sim.flipper_mass,
        belly_clearance=sim.belly_clearance,
        flipper_kp=sim.flipper_kp,
        flipper_kv=sim.flipper_kv,
        flipper_torque_max=sim.flipper_torque_max,
    )


def terrain_from_map(emap: ElevationMap, resolution: float) -> Terrain:
    """The map resampled to ``resolution`` (>= the map's: each new cell takes the highest map
    cell it covers, so no step edge is lowered). Raises ValueError for unknown cells: a
    physics world cannot drive over what nobody measured."""
    h = np.asarray(emap.heights, dtype=np.float64)
    if not np.all(np.isfinite(h)):
        n = int(np.count_nonzero(~np.isfinite(h)))
        raise ValueError(f"the map has {n} unknown cells; the physics world needs every height")
    if not resolution >= emap.resolution - 1e-12:
        raise ValueError(
            f"hfield_resolution {resolution} is finer than the map's {emap.resolution}"
        )
    k = max(1, int(round(resolution / emap.resolution)))
    if k == 1:
        return Terrain(h.copy(), emap.resolution, (float(emap.origin[0]), float(emap.origin[1])))
    rows, cols = (h.shape[0] // k) * k, (h.shape[1] // k) * k
    blocks = h[:rows, :cols].reshape(rows // k, k, cols // k, k).max(axis=(1, 3))
    res = emap.resolution * k
    # a block's centre: the mean of its k cell centres
    ox = float(emap.origin[0]) + 0.5 * (k - 1) * emap.resolution
    oy = float(emap.origin[1]) + 0.5 * (k - 1) * emap.resolution
    return Terrain(blocks, res, (ox, oy))


def _row(start: FloatArray, end: FloatArray, spacing: float, skip_first: bool) -> FloatArray:
    """Points (N, 3) from ``start`` to ``end`` at most ``spacing`` apart (ends included)."""
    n = max(1, math.ceil(float(np.linalg.norm(end - start)) / spacing - 1e-9))
    t = np.linspace(0.0, 1.0, n + 1)
    if skip_first:
        t = t[1:]
    return start + t[:, None] * (end - start)


def _f(v: float) -> str:
    return f"{v:.12g}"


def _v(v: FloatArray | tuple[float, ...]) -> str:
    return " ".join(_f(float(x)) for x in v)


def robot_mjcf(
    robot: RobotModel,
    terrain: Terrain,
    settings: PhysicsSettings,
    start: tuple[float, float, float],
    start_yaw: float,
) -> str:
    """The MJCF (an XML string) of the robot, with O at ``start`` (x, y, z) heading
    ``start_yaw`` (rad, level), on ``terrain``."""
    g = robot.geometry
    r = g.wheel_radius
    half = 0.5 * g.track_separation
    fm = settings.flipper_mass
    base_mass = robot.mass.mass - 4.0 * fm
    if not base_mass > 0.0:
        raise ValueError(
            f"flipper_mass {fm} kg x 4 leaves nothing of the robot's {robot.mass.mass} kg"
        )
    cog = np.asarray(robot.cog_body, dtype=np.float64)
    # the base's inertia: a solid box over the track footprint (L_b + 2r) x (w + 2r) x 2r
    lx, ly, lz = g.base_length + 2 * r, g.track_separation + 2 * r, 2 * r
    inertia = base_mass / 12.0 * np.array([ly * ly + lz * lz, lx * lx + lz * lz, lx * lx + ly * ly])
    solref = f"{_f(settings.solref_timeconst)} 1"
    mu = _f(settings.friction)
    geom = f'condim="3" solref="{solref}" friction="{mu} 0.005 0.0001"'

    def sphere(name: str, p: FloatArray) -> str:
        # a belt: MuJoCo enables a geom's surface velocity only when it is non-zero in the
        # model (checked with mujoco 4.0.1: all-zero at compile time, later values do nothing)
        return (
            f'<geom name="{name}" type="sphere" size="{_f(r)}" pos="{_v(p)}" {geom} '
            f'surfacevel="0 0 0 0 {_f(BELT_ENABLE)} 0"/>'
        )

    lines: list[str] = []
    add = lines.append
    add(f"<mujoco model={quoteattr(robot.name)}>")
    add(f'  <option timestep="{_f(settings.timestep)}" integrator="implicitfast"')
    add('          cone="elliptic" solver="Newton" gravity="0 0 -9.81"/>')
    add('  <compiler angle="radian" autolimits="true"/>')
    cx, cy = terrain.centre
    hx, hy = terrain.half_size
    rows, cols = terrain.heights.shape
    add("  <asset>")
    add(
        f'    <hfield name="terrain" nrow="{rows}" ncol="{cols}" '
        f'size="{_f(hx)} {_f(hy)} {_f(terrain.relief)} {_f(HFIELD_BASE)}"/>'
    )
    add("  </asset>")
    add("  <worldbody>")
    add('    <light pos="0 0 3" dir="0 0 -1" directional="true"/>')
    add(
        f'    <geom name="terrain" type="hfield" hfield="terrain" '
        f'pos="{_f(cx)} {_f(cy)} {_f(terrain.low)}" {geom} rgba="0.6 0.6 0.55 1"/>'
    )
    qw, qz = math.cos(0.5 * start_yaw), math.sin(0.5 * start_yaw)
    add(f'    <body name="base" pos="{_v(start)}" quat="{_f(qw)} 0 0 {_f(qz)}">')
    add('      <freejoint name="base"/>')
    add(f'      <inertial pos="{_v(cog)}" mass="{_f(base_mass)}" diaginertia="{_v(inertia)}"/>')
    for side, y in (("l", half), ("r", -half)):
        pts = _row(
            np.array([0.0, y, 0.0]),
            np.array([g.base_length, y, 0.0]),
            settings.track_spacing,
            False,
        )
        for i, p in enumerate(pts):
            add("      " + sphere(f"track_{side}_{i}", p))
    belly = r - settings.belly_clearance
    if not belly > 0.0:
        raise ValueError(f"belly_clearance {settings.belly_clearance} m >= the track radius {r} m")
    add(
        f'      <geom name="belly" type="box" size="{_f(0.5 * g.base_length)} {_f(half)} '
        f'{_f(belly)}" pos="{_f(0.5 * g.base_length)} 0 0" {geom} rgba="0.3 0.3 0.35 1"/>'
    )
    for name, (x0, y, length, axis, sx) in {
        "alpha_l": (g.base_length, half, g.front_flipper_length, "0 -1 0", 1.0),
        "alpha_r": (g.base_length, -half, g.front_flipper_length, "0 -1 0", 1.0),
        "beta_l": (0.0, half, g.rear_flipper_length, "0 1 0", -1.0),
        "beta_r": (0.0, -half, g.rear_flipper_length, "0 1 0", -1.0),
    }.items():
        add(f'      <body name="{name}" pos="{_f(x0)} {_f(y)} 0">')
        add(
            f'        <joint name="{name}" type="hinge" axis="{axis}" '
            f'range="{_f(robot.limits.flipper_min)} {_f(robot.limits.flipper_max)}" '
            f'damping="{_f(settings.flipper_damping)}" armature="{_f(settings.flipper_armature)}"/>'
        )
        tip = np.array([sx * length, 0.0, 0.0])
        add(
            f'        <inertial pos="{_v(0.5 * tip)}" mass="{_f(fm)}" '
            f'diaginertia="{_v(_rod_inertia(fm, length, r))}"/>'
        )
        for i, p in enumerate(_row(np.zeros(3), tip, settings.flipper_spacing, True)):
            add("        " + sphere(f"{name}_{i}", p))
        add("      </body>")
    add("    </body>")
    add("  </worldbody>")
    # no contact exclusions: MuJoCo already ignores parent-child (base-flipper) contacts
    add("  <actuator>")
    for name in FLIPPERS:
        add(
            f'    <position name="{name}" joint="{name}" kp="{_f(settings.flipper_kp)}" '
            f'kv="{_f(settings.flipper_kv)}" forcerange="{_f(-settings.flipper_torque_max)} '
            f'{_f(settings.flipper_torque_max)}" ctrlrange="{_f(robot.limits.flipper_min)} '
            f'{_f(robot.limits.flipper_max)}"/>'
        )
    add("  </actuator>")
    add("</mujoco>")
    return "\n".join(lines) + "\n"


def _rod_inertia(mass: float, length: float, radius: float) -> FloatArray:
    """Diagonal inertia (3,) of a rod along x (length, radius) about its centre."""
    axial = 0.5 * mass * radius * radius
    transverse = mass * (3.0 * radius * radius + length * length) / 12.0
    return np.array([axial, transverse, transverse])


def belt_geoms(names: list[str]) -> dict[str, list[int]]:
    """Indices (into ``names``, the model's geom names) of the belt spheres of each side:
    {"l": [...], "r": [...]} (main track and both flippers of that side)."""
    out: dict[str, list[int]] = {"l": [], "r": []}
    for i, n in enumerate(names):
        for side in ("l", "r"):
            if n.startswith((f"track_{side}_", f"alpha_{side}_", f"beta_{side}_")):
                out[side].append(i)
    return out
