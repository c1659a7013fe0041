"""The simulated robot world: a quasi-static stand-in for the physical robot (pure numerics).

Model
-----
The world holds the robot's configuration ``q`` (``shared.kinematics``: O = S_middle,2, yaw,
pitch, roll, the four flipper angles), the measured track speeds and the measured flipper
angles. It knows no dynamics: at every step the tracks move O over the ground and the robot
then *rests*, i.e. takes the lowest-centre-of-gravity pose near its previous one whose body
does not penetrate the terrain.

- Body and terrain (METHOD 2, 3): the body is every point within the wheel radius r of the
  skeleton, so on the inflated map D it is enough that every skeleton point (the two tracks
  S2-S1, the four flippers S1-S0 and S2-S3 and the belly rectangle S_l2 S_l1 S_r1 S_r2) has
  z >= D(x, y), D sampled by nearest cell (flat-topped square columns). Unknown (NaN) cells are
  no ground: they never support and never block. A skeleton point over a cell outside the map
  raises :class:`WorldError` (the robot left the world).
- Rest pose (:func:`rest_pose`): for a fixed horizontal position of O, yaw and flippers, the
  lowest non-penetrating height at (pitch, roll) is ``z*(pitch, roll) = max_p (D(p) - dz_p)``
  (z is linear in the clearance, so it is eliminated), dz_p being the point's height above O;
  the pose minimises the CoG height ``z* + (R cog_body)_z`` over |pitch|, |roll| <=
  ``angle_bound`` (80 deg). It is a *local* solve, warm-started at the previous (pitch, roll),
  so the robot stays in the local rest a real one would: a pattern search whose polls try, in
  one vectorised batch, the 8 compass directions, the steepest-descent direction of the
  linearised max (the point of the binding gradients' convex hull nearest the origin: it
  follows the narrow valleys of a robot tipping about a diagonal support line, where compass
  moves stall) and the vertices of the linearised max (a Newton step onto a 3-contact rest).
  Steps grow while successes repeat and halve on failure down to ``step_min`` (0.05 deg); the
  search stops early at a certified strict local minimum (the binding points' gradients
  surround the origin: a V-shaped rest, e.g. level on flat ground).
- Exactness: the search runs over a sample of the body (tracks, flippers and belly edges every
  2 cells, the belly's interior every 5) plus *cuts*, exact constraints fixed in the world
  (:class:`Cuts`: "segment s clears the column of cell c", "the belly clears grid vertex v").
  The pose it finds is then checked exactly: along every skeleton segment by an exact
  traversal of the cells it crosses (z is linear within a cell, so the lowest point is at a
  cell boundary), and over the belly's interior at every grid vertex inside it (the lowest
  point of a plane over a cell's part of the rectangle is a cell corner or lies on the
  rectangle's edges). The violated exact constraints (and their neighbours along the segment)
  become cuts and the search resumes (cutting planes). Cuts track the contact as the pose
  moves, and those near contact are handed to the next solve. The sampled objective is a lower
  bound of the exact one, so a local rest of it where the two agree is a local rest of the
  exact body. The returned z is always the exact z*: the body never penetrates D.
- Rolling (METHOD 6): pitching by d_theta rolls the rear wheel along the ground, moving O by
  ``r * d_theta`` along the heading (the horizontal direction of x_B; nose up, d_theta < 0,
  moves it back). With ``rolling_radius = r`` the solve couples O's horizontal position to the
  pitch this way, so the pose it returns is at rest where O actually is.
- Tracks (:class:`QuasiStaticWorld`): each track's speed follows its command (clamped to the
  robot's ``track_speed_max``) with a first-order lag ``track_time_constant`` (exact
  discretisation; 0 = instant); the ground moves at ``(1 - track_slip)`` times the track speed
  (the measured joint state is the track's own speed). Yaw rate = (v_r - v_l) / w; O moves
  along the mid-step heading by ``v dt cos(pitch)``, v = (v_l + v_r) / 2.
- Flippers move toward their commands (clamped to the robot's flipper range) at most
  ``flipper_speed_max`` rad/s; a flipper pushing into the ground lifts the robot.
- Walls (beyond the brief, ``wall_height``): a translation that would push the resting body
  more than ``wall_height`` into the terrain (a wheel against the inflated face of a step it
  cannot climb) is refused: O and yaw stay, the tracks spin (``blocked`` is set), as on a real
  robot whose tracks slip against a wall. ``None`` lets the robot climb anything kinematically.

Not modelled: dynamics (tipping happens within one step), friction limits on slopes, servo
torque limits, sliding sideways, the rolling of the front wheel when the rear lifts.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.elevation import ElevationMap
from shared.kinematics import NQ, OX, OY, OZ, PITCH, ROLL, YAW, rotation
from shared.pose import rigid_body_pose, wrap_angle
from shared.robot import RobotModel

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "Cuts",
    "JointState",
    "Params",
    "QuasiStaticWorld",
    "RestPose",
    "SolverOptions",
    "WorldError",
    "WorldGrid",
    "WorldParams",
    "exact_clearance",
    "rest_pose",
]

_TIE = 1.0e-12  # m: a candidate must lower the CoG by more than this to be taken
_REST = 1.0e-7  # m: points this near the highest count as binding for a rest's certificate
_AGREE = 1.0e-9  # m: the sampled z* agrees with the exact one within this
_KEEP_BELOW = 0.003  # m: cuts needing less than z - this are dropped after a solve
_MAX_CELL_CUTS = 48
_MAX_VERTEX_CUTS = 24

_SEGMENT_NAMES = (
    "S_l2-S_l1",
    "S_r2-S_r1",
    "S_l1-S_l0",
    "S_r1-S_r0",
    "S_l2-S_l3",
    "S_r2-S_r3",
    "S_l2-S_r2",
    "S_l1-S_r1",
)


class WorldError(RuntimeError):
    """The world cannot go on: the robot left the map, or has no ground under it."""


class WorldParams(Protocol):
    """The world's physical parameters (``shared.deployment.SimConfig`` has them)."""

    @property
    def track_slip(self) -> float: ...

    @property
    def flipper_speed_max(self) -> float: ...

    @property
    def track_time_constant(self) -> float: ...


class World(Protocol):
    """What the sim service steps and reads: :class:`QuasiStaticWorld` or the MuJoCo one
    (``services.sim.mujoco_world.MujocoWorld``)."""

    @property
    def q(self) -> FloatArray: ...

    @property
    def flippers(self) -> FloatArray: ...

    def joint_state(self) -> JointState: ...

    def mocap(self) -> tuple[FloatArray, FloatArray]: ...

    def step(
        self,
        dt: float,
        track_left_cmd: float,
        track_right_cmd: float,
        flipper_cmd: ArrayLike | None = None,
    ) -> object: ...


@dataclass(frozen=True)
class Params:
    """A plain :class:`WorldParams` (defaults as ``SimConfig``'s)."""

    track_slip: float = 0.0
    flipper_speed_max: float = 4.8
    track_time_constant: float = 0.02


@dataclass(frozen=True)
class SolverOptions:
    """Settings of :func:`rest_pose`.

    ``angle_bound`` (rad): |pitch|, |roll| at most this. ``step_init``, ``step_max``,
    ``step_min`` (rad): the pattern search's first, largest and smallest steps. ``gain_min``
    (m): once a poll has failed, a success at a step <= 4 ``step_min`` lowering the CoG by less
    than this ends the search.
    ``segment_spacing``, ``belly_spacing`` (cells): the search sample along the tracks,
    flippers and belly edges, and over the belly's interior (the exact check makes up for what
    it misses). ``max_polls`` per search, ``max_rounds`` of search + exact check.
    """

    angle_bound: float = math.radians(80.0)
    step_init: float = math.radians(0.25)
    step_max: float = math.radians(8.0)
    step_min: float = math.radians(0.05)
    gain_min: float = 1.0e-5
    segment_spacing: float = 2.0
    belly_spacing: float = 5.0
    max_polls: int = 300
    max_rounds: int = 8


def _no_cells() -> NDArray[np.intp]:
    return np.zeros((0, 3), dtype=np.intp)


def _no_vertices() -> NDArray[np.intp]:
    return np.zeros((0, 2), dtype=np.intp)


@dataclass(frozen=True, eq=False)
class Cuts:
    """Exact constraints of the body, fixed in the world (cutting planes of the search).

    ``cells`` (C, 3) int (segment, row, col): skeleton segment 0..7 (tracks l, r; front
    flippers l, r; rear flippers l, r; the belly's rear and front edges) must clear the column
    of that cell wherever it passes over it. ``vertices`` (V, 2) int (i, j): the belly must
    clear the highest of the four cells around grid vertex (i, j) when it lies over it
    (vertex (i, j) is at x = x0 + (j - 1/2) h, y = y0 + (i - 1/2) h).
    """

    cells: NDArray[np.intp] = field(default_factory=_no_cells)
    vertices: NDArray[np.intp] = field(default_factory=_no_vertices)

    def __len__(self) -> int:
        return int(self.cells.shape[0] + self.vertices.shape[0])

    def merge(self, other: Cuts) -> Cuts:
        cells = np.concatenate([self.cells, other.cells]).astype(np.intp)
        verts = np.concatenate([self.vertices, other.vertices]).astype(np.intp)
        if cells.shape[0]:
            cells = np.unique(cells, axis=0)
        if verts.shape[0]:
            verts = np.unique(verts, axis=0)
        return Cuts(cells.reshape(-1, 3), verts.reshape(-1, 2))


@dataclass(frozen=True, eq=False)
class RestPose:
    """Where the robot rests.

    ``z`` (O's height, m), ``pitch``, ``roll`` (rad), ``clearance`` (exact minimum of z - D
    over the body, m: 0 up to rounding, as the robot rests on the terrain), ``x``, ``y`` (O,
    which moves with the pitch when rolling), ``cog_height`` (m), ``polls`` (candidate batches
    evaluated), ``rounds`` (exact checks) and ``cuts`` (the exact constraints near contact, to
    pass to the next solve).
    """

    z: float
    pitch: float
    roll: float
    clearance: float
    x: float
    y: float
    cog_height: float
    polls: int = 0
    rounds: int = 0
    cuts: Cuts = field(default_factory=Cuts, repr=False)


@dataclass(frozen=True, eq=False)
class JointState:
    """Measured joints: ``track_speeds`` (2,) left, right (m/s, the tracks' own speed) and
    ``flippers`` (4,) alpha_l, alpha_r, beta_l, beta_r (rad)."""

    track_speeds: FloatArray
    flippers: FloatArray


# --------------------------------------------------------------------------------------------
# the terrain


@dataclass(frozen=True, eq=False)
class WorldGrid:
    """An inflated map prepared for the world's lookups.

    ``d_pad`` (rows + 2, cols + 2): D with unknown cells and a one-cell border (outside) set
    to -inf (no ground); ``flat`` is it raveled. ``vertex_max`` (rows + 1, cols + 1): the
    highest D of the (up to four) cells around each grid vertex, vertex (i, j) lying at
    x = x0 + (j - 1/2) h, y = y0 + (i - 1/2) h.
    """

    resolution: float
    origin: tuple[float, float]
    shape: tuple[int, int]
    d_pad: FloatArray
    flat: FloatArray
    vertex_max: FloatArray

    @classmethod
    def from_map(cls, inflated: ElevationMap) -> WorldGrid:
        d = np.asarray(inflated.heights, dtype=np.float64)
        rows, cols = d.shape
        pad = np.full((rows + 2, cols + 2), -np.inf)
        pad[1:-1, 1:-1] = np.where(np.isnan(d), -np.inf, d)
        vmax = np.maximum(
            np.maximum(pad[:-1, :-1], pad[:-1, 1:]), np.maximum(pad[1:, :-1], pad[1:, 1:])
        )
        return cls(
            resolution=float(inflated.resolution),
            origin=(float(inflated.origin[0]), float(inflated.origin[1])),
            shape=(rows, cols),
            d_pad=pad,
            flat=pad.ravel(),
            vertex_max=vmax,
        )

    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the cells' outer edges."""
        h = self.resolution
        x0, y0 = self.origin
        return (
            x0 - h / 2,
            x0 + (self.shape[1] - 0.5) * h,
            y0 - h / 2,
            y0 + (self.shape[0] - 0.5) * h,
        )

    def inside(self, x: float, y: float) -> bool:
        """Whether the nearest cell of (x, y) is in the map."""
        col = round((x - self.origin[0]) / self.resolution)
        row = round((y - self.origin[1]) / self.resolution)
        return 0 <= row < self.shape[0] and 0 <= col < self.shape[1]


def _as_grid(grid: WorldGrid | ElevationMap) -> WorldGrid:
    return grid if isinstance(grid, WorldGrid) else WorldGrid.from_map(grid)


# --------------------------------------------------------------------------------------------
# the body


@dataclass(frozen=True)
class _Template:
    """What of the search sample depends on the robot and the grid only.

    ``plane`` (3, P): points of the base plane in B (the track lines and the belly's rear and
    front edges every ``segment_spacing`` cells, its interior every ``belly_spacing``);
    ``kind`` (F,), ``t`` (F,): flipper samples (flipper 0..3 at fraction t of its length).
    """

    plane: FloatArray
    kind: NDArray[np.intp]
    t: FloatArray
    length: float
    half_width: float
    front: float
    rear: float
    cog: FloatArray


_TEMPLATES: dict[tuple[object, ...], _Template] = {}


def _fractions(length: float, step: float) -> FloatArray:
    return np.linspace(0.0, 1.0, max(2, math.ceil(length / step - 1e-9) + 1))


def _template(robot: RobotModel, resolution: float, options: SolverOptions) -> _Template:
    g = robot.geometry
    key = (
        tuple(g.model_dump().values()),
        robot.cog_body,
        resolution,
        options.segment_spacing,
        options.belly_spacing,
    )
    cached = _TEMPLATES.get(key)
    if cached is not None:
        return cached
    lb, half = g.base_length, g.track_separation / 2
    seg = max(options.segment_spacing * resolution, 1e-4)
    bel = max(options.belly_spacing * resolution, seg)
    ta = _fractions(lb, seg) * lb
    tb = ((_fractions(2 * half, seg) - 0.5) * 2 * half)[1:-1]
    ia = _fractions(lb, bel)[1:-1] * lb
    ib = ((_fractions(2 * half, bel) - 0.5) * 2 * half)[1:-1]
    aa, bb = np.meshgrid(ia, ib, indexing="ij")
    px = np.concatenate([ta, ta, np.zeros_like(tb), np.full_like(tb, lb), aa.ravel()])
    py = np.concatenate([np.full_like(ta, half), np.full_like(ta, -half), tb, tb, bb.ravel()])
    kinds, ts = [], []
    for k, length in enumerate((g.front_flipper_length,) * 2 + (g.rear_flipper_length,) * 2):
        t = _fractions(length, seg)[1:]
        kinds.append(np.full(t.shape, k, dtype=np.intp))
        ts.append(t)
    tpl = _Template(
        plane=np.stack([px, py, np.zeros_like(px)]),
        kind=np.concatenate(kinds),
        t=np.concatenate(ts),
        length=lb,
        half_width=half,
        front=g.front_flipper_length,
        rear=g.rear_flipper_length,
        cog=np.asarray(robot.cog_body, dtype=np.float64),
    )
    if len(_TEMPLATES) > 64:
        _TEMPLATES.clear()
    _TEMPLATES[key] = tpl
    return tpl


def _flipper_points(
    tpl: _Template, flippers: FloatArray, kind: NDArray[np.intp], t: FloatArray
) -> FloatArray:
    """Points (3, n) in B at fractions ``t`` of flippers ``kind`` (0..3)."""
    front = kind < 2
    ang = flippers[kind]
    length = np.where(front, tpl.front, tpl.rear)
    x0 = np.where(front, tpl.length, 0.0)
    sx = np.where(front, 1.0, -1.0)
    y = np.where(kind % 2 == 0, tpl.half_width, -tpl.half_width)
    return np.stack([x0 + sx * t * length * np.cos(ang), y, t * length * np.sin(ang)])


@dataclass(frozen=True)
class _Body:
    """The robot's body for one solve, flippers fixed, in B: ``samples`` (3, N) the search
    sample; ``seg_a``, ``seg_b`` (8, 3) the skeleton's segments (see :class:`Cuts`)."""

    tpl: _Template
    samples: FloatArray
    seg_a: FloatArray
    seg_b: FloatArray

    @property
    def cog(self) -> FloatArray:
        return self.tpl.cog


_LAST_BODY: list[tuple[int, bytes, _Body]] = []


def _body(
    robot: RobotModel, flippers: FloatArray, resolution: float, options: SolverOptions
) -> _Body:
    tpl = _template(robot, resolution, options)
    key = flippers.tobytes()
    last = _LAST_BODY[-1] if _LAST_BODY else None
    if last is not None and last[0] == id(tpl) and last[1] == key:
        return last[2]
    body = _make_body(tpl, flippers)
    _LAST_BODY[:] = [(id(tpl), key, body)]
    return body


def _make_body(tpl: _Template, flippers: FloatArray) -> _Body:
    lb, half = tpl.length, tpl.half_width
    samples = np.concatenate([tpl.plane, _flipper_points(tpl, flippers, tpl.kind, tpl.t)], 1)
    tips = _flipper_points(tpl, flippers, np.arange(4), np.ones(4)).T
    l2, r2 = np.array([0.0, half, 0.0]), np.array([0.0, -half, 0.0])
    l1, r1 = np.array([lb, half, 0.0]), np.array([lb, -half, 0.0])
    return _Body(
        tpl=tpl,
        samples=samples,
        seg_a=np.stack([l2, r2, l1, r1, l2, r2, l2, l1]),
        seg_b=np.stack([l1, r1, tips[0], tips[1], tips[2], tips[3], r2, r1]),
    )


# --------------------------------------------------------------------------------------------
# the sampled objective (hot path)


def _sample_values(
    grid: WorldGrid,
    samples: FloatArray,
    rot: FloatArray,
    ox: FloatArray,
    oy: FloatArray,
) -> FloatArray:
    """D - dz (K, N) of every sample for K poses, dz being its height above O.

    ``rot`` (K, 3, 3); ``ox``, ``oy`` (K,). Samples over unknown or outside cells give -inf.
    """
    w = rot @ samples  # (K, 3, N)
    h = grid.resolution
    rows, cols = grid.shape
    inv = 1.0 / h
    col = w[:, 0, :] * inv
    col += ((ox - grid.origin[0]) * inv + 1.5)[:, None]
    row = w[:, 1, :] * inv
    row += ((oy - grid.origin[1]) * inv + 1.5)[:, None]
    np.clip(col, 0.0, cols + 1.0, out=col)
    np.clip(row, 0.0, rows + 1.0, out=row)
    idx = row.astype(np.intp)
    idx *= cols + 2
    idx += col.astype(np.intp)
    out = grid.flat[idx]
    out -= w[:, 2, :]
    return out


@dataclass(frozen=True)
class _CutData:
    """Cuts prepared for one solve: cell cuts' segment starts and directions in B, transposed
    (3, C), the cells' lower-left corners (2, C) and heights (C,); vertex cuts' world
    positions (2, V) and heights (V,)."""

    sa: FloatArray
    ds: FloatArray
    lo: FloatArray
    d_cell: FloatArray
    vxy: FloatArray
    d_vertex: FloatArray
    cell: float
    length: float
    half_width: float

    @property
    def size(self) -> int:
        return int(self.d_cell.shape[0] + self.d_vertex.shape[0])


def _cut_data(grid: WorldGrid, body: _Body, cuts: Cuts) -> _CutData:
    h = grid.resolution
    x0, y0 = grid.origin
    s, r, c = cuts.cells.T if cuts.cells.shape[0] else (np.zeros(0, np.intp),) * 3
    vi, vj = cuts.vertices.T if cuts.vertices.shape[0] else (np.zeros(0, np.intp),) * 2
    return _CutData(
        sa=np.ascontiguousarray(body.seg_a[s].T),
        ds=np.ascontiguousarray((body.seg_b[s] - body.seg_a[s]).T),
        lo=np.stack([x0 + (c - 0.5) * h, y0 + (r - 0.5) * h]),
        d_cell=grid.d_pad[r + 1, c + 1],
        vxy=np.stack([x0 + (vj - 0.5) * h, y0 + (vi - 0.5) * h]),
        d_vertex=grid.vertex_max[vi, vj],
        cell=h,
        length=body.tpl.length,
        half_width=body.tpl.half_width,
    )


def _cut_values(
    cd: _CutData, rot: FloatArray, ox: FloatArray, oy: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """What O must rise by (K, C + V) for each cut at K poses (-inf: the cut does not apply),
    and the body point (in B) that binds each (K, C + V, 3).

    A cell cut binds where the segment's horizontal track enters or leaves the cell's square
    (the lower end; the segment is straight); a vertex cut where the base plane is over it.
    """
    o = np.stack([ox, oy], axis=1)[:, :, None]  # (K, 2, 1)
    needs = []
    pts = []
    if cd.d_cell.shape[0]:
        a = rot @ cd.sa  # (K, 3, C)
        d = rot @ cd.ds
        dxy = d[:, :2, :]
        # a direction component of zero: a tiny one instead puts the entry and exit far
        # outside [0, 1] on the right sides
        dxy = np.where(np.abs(dxy) < 1e-12, 1e-12, dxy)
        t1 = (cd.lo - o - a[:, :2, :]) / dxy
        t2 = t1 + cd.cell / dxy
        u_lo = np.maximum(np.minimum(t1, t2).max(axis=1), 0.0)
        u_hi = np.minimum(np.maximum(t1, t2).min(axis=1), 1.0)
        z_lo = a[:, 2, :] + u_lo * d[:, 2, :]
        z_hi = a[:, 2, :] + u_hi * d[:, 2, :]
        lower = z_lo <= z_hi
        needs.append(np.where(u_lo <= u_hi, cd.d_cell - np.where(lower, z_lo, z_hi), -np.inf))
        u = np.where(lower, u_lo, u_hi)[..., None]
        pts.append(cd.sa.T[None] + u * cd.ds.T[None])
    if cd.d_vertex.shape[0]:
        rel = cd.vxy[None] - o  # (K, 2, V)
        m = rot[:, :2, :2]
        det = (m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0])[:, None]
        va = (m[:, 1, 1, None] * rel[:, 0] - m[:, 0, 1, None] * rel[:, 1]) / det
        vb = (m[:, 0, 0, None] * rel[:, 1] - m[:, 1, 0, None] * rel[:, 0]) / det
        inside = (va > 0.0) & (va < cd.length) & (np.abs(vb) < cd.half_width)
        vz = va * rot[:, 2, 0, None] + vb * rot[:, 2, 1, None]
        needs.append(np.where(inside, cd.d_vertex - vz, -np.inf))
        pts.append(np.stack([va, vb, np.zeros_like(va)], axis=-1))
    if not needs:
        return np.zeros((rot.shape[0], 0)), np.zeros((rot.shape[0], 0, 3))
    if len(needs) == 1:
        return needs[0], pts[0]
    return np.concatenate(needs, axis=1), np.concatenate(pts, axis=1)


def _rot(yaw: float, pitch: FloatArray, roll: FloatArray) -> FloatArray:
    """R (K, 3, 3) of one yaw and K (pitch, roll)."""
    return rotation(np.full(pitch.shape, yaw), pitch, roll)


def _rot1(yaw: float, pitch: float, roll: float) -> FloatArray:
    """R (3, 3) of one pose."""
    return rotation(np.array(yaw), np.array(pitch), np.array(roll))


def _gradients(points: FloatArray, cog: FloatArray, pitch: float, roll: float) -> FloatArray:
    """d(D - dz + cog_z)/d(pitch, roll) (n, 2) of body points (3, n) at fixed D (yaw-free)."""
    cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    rel = points - cog[:, None]
    # dz = -sp x + cp sr y + cp cr z
    d_pitch = -cp * rel[0] - sp * sr * rel[1] - sp * cr * rel[2]
    d_roll = cp * cr * rel[1] - cp * sr * rel[2]
    return -np.stack([d_pitch, d_roll], axis=1)


_ANGLES = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)
_HULL_DIRS = np.stack([np.cos(_ANGLES), np.sin(_ANGLES)])  # (2, 48)


def _support(g: FloatArray) -> NDArray[np.intp]:
    """Indices of the support points of ``g`` (m, 2) in 48 directions, in angular order
    (consecutive repeats removed): vertices of its convex hull, counter-clockwise."""
    idx = np.argmax(g @ _HULL_DIRS, axis=0)
    keep = np.ones(idx.shape, bool)
    keep[1:] = idx[1:] != idx[:-1]
    idx = idx[keep]
    if idx.shape[0] > 1 and idx[0] == idx[-1]:
        idx = idx[:-1]
    return idx


def _min_norm_point(g: FloatArray, support: NDArray[np.intp] | None = None) -> FloatArray:
    """The point of the convex hull of ``g`` (m, 2) nearest the origin (2,).

    The hull is approximated by the support points of 48 directions (true hull vertices, so
    the polygon lies inside the hull); the origin inside it gives (0, 0).
    """
    if g.shape[0] == 1:
        return np.asarray(g[0], dtype=np.float64)
    v = g[_support(g) if support is None else support]
    if v.shape[0] == 1:
        return np.asarray(v[0], dtype=np.float64)
    e = np.roll(v, -1, axis=0) - v
    if v.shape[0] >= 3 and np.all(e[:, 1] * v[:, 0] - e[:, 0] * v[:, 1] > 0.0):
        return np.zeros(2)
    ee = np.maximum((e * e).sum(axis=1), 1e-300)
    t = np.clip(-(v * e).sum(axis=1) / ee, 0.0, 1.0)
    p = v + t[:, None] * e
    return np.asarray(p[np.argmin((p * p).sum(axis=1))], dtype=np.float64)


_COMPASS = np.array(
    [[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=np.float64
)
_COMPASS[4:] /= math.sqrt(2.0)
_ALONG = np.array([1.0, 2.0, 4.0])


@dataclass(frozen=True)
class _State:
    """A point of the search: ``c`` (2,) pitch, roll; ``f`` the CoG height; ``row``
    (N + M,) what O must rise by for each sample and cut; ``cut_pts`` (M, 3) the cuts'
    binding body points."""

    c: FloatArray
    f: float
    row: FloatArray
    cut_pts: FloatArray


@dataclass
class _Search:
    """The sampled problem of one solve: fixed yaw, flippers and O (up to rolling)."""

    grid: WorldGrid
    body: _Body
    cuts: _CutData
    x: float
    y: float
    yaw: float
    rolling_radius: float
    pitch_ref: float
    bound: float

    def origin(self, pitch: FloatArray) -> tuple[FloatArray, FloatArray]:
        shift = self.rolling_radius * (pitch - self.pitch_ref)
        return self.x + shift * math.cos(self.yaw), self.y + shift * math.sin(self.yaw)

    def evaluate(self, cand: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """At candidates (K, 2) (pitch, roll): the CoG heights (K,) of the sampled body's
        rest, what O must rise by for each sample and cut (K, N + M) and the cuts' binding
        body points (K, M, 3)."""
        pitch, roll = cand[:, 0], cand[:, 1]
        rot = _rot(self.yaw, pitch, roll)
        ox, oy = self.origin(pitch)
        vals = _sample_values(self.grid, self.body.samples, rot, ox, oy)
        if self.cuts.size:
            need, pts = _cut_values(self.cuts, rot, ox, oy)
            vals = np.concatenate([vals, need], axis=1)
        else:
            pts = np.zeros((cand.shape[0], 0, 3))
        return vals.max(axis=1) + rot[:, 2, :] @ self.body.cog, vals, pts

    def _poll(self, cur: FloatArray, steps: FloatArray, fc: float) -> _State | None:
        cand = cur + steps
        np.clip(cand, -self.bound, self.bound, out=cand)
        f, v, p = self.evaluate(cand)
        j = int(np.argmin(f))
        if f[j] < fc - _TIE:
            return _State(cand[j].copy(), float(f[j]), v[j], p[j])
        return None

    def _active(self, st: _State, eps: float) -> tuple[FloatArray, FloatArray] | None:
        """Values (m,) and gradients (m, 2) of the samples and cuts within ``eps`` (m) of the
        highest, or None when no known ground is under the body."""
        row = st.row
        zmax = float(row.max())
        if not math.isfinite(zmax):
            return None
        active = row >= zmax - eps
        n = self.body.samples.shape[1]
        pts = self.body.samples[:, active[:n]]
        if st.cut_pts.shape[0] and active[n:].any():
            pts = np.concatenate([pts, st.cut_pts[active[n:]].T], axis=1)
        grads = _gradients(pts, self.body.cog, st.c[0], st.c[1])
        return row[active], grads

    def descend(
        self, pitch0: float, roll0: float, step: float, options: SolverOptions
    ) -> tuple[_State, int]:
        """Pattern search from (pitch0, roll0); returns the rest found and the polls.

        Each poll linearises the max over the samples and cuts that may bind within the step
        (a point <= 0.5 m from the CoG changes by <= 0.5 m/rad * step: those within twice
        that of the highest). If the gradients of the binding ones surround the origin, the
        pose is a strict local minimum: a rest. Else it tries, in one batch, the 8 compass
        directions, the steepest descent direction of the linearised max (the point of the
        gradients' convex hull nearest the origin) at 1, 2 and 4 steps, and the vertices of
        the linearised max within the step (Newton); the best that lowers the CoG is taken
        and the step doubles (up to ``step_max``), else the step halves.
        """
        start = np.array([pitch0, roll0])
        f0, v0, p0 = self.evaluate(start[None, :])
        st = _State(start, float(f0[0]), v0[0], p0[0])
        polls = streak = 0
        refining = False
        while step >= options.step_min and polls < options.max_polls:
            polls += 1
            act = self._active(st, step)
            if act is None:
                break
            val, g = act
            strict = val >= float(val.max()) - _REST
            if not np.any(_min_norm_point(g[strict])):
                break
            cands = [_COMPASS * step]
            sup = _support(g) if g.shape[0] > 1 else np.zeros(1, np.intp)
            xs = _min_norm_point(g, sup)
            norm = float(np.hypot(xs[0], xs[1]))
            if norm > 1e-9:
                cands.append(_ALONG[:, None] * (-step / norm * xs)[None, :])
            cands.append(_vertices(val, g, sup, step))
            hit = self._poll(st.c, np.concatenate(cands), st.f)
            if hit is None:
                step *= 0.5
                refining = True
                streak = 0
                continue
            gain = st.f - hit.f
            st = hit
            streak += 1
            if refining and gain < options.gain_min and step <= 4.0 * options.step_min:
                break
            if not refining and streak >= 2:
                step = min(2.0 * step, options.step_max)
        return st, polls


def _vertices(
    val: FloatArray, g: FloatArray, idx: NDArray[np.intp], radius: float, keep: int = 3
) -> FloatArray:
    """Steps (E, 2), |step| <= radius per axis, to the lowest vertices of the linearised max
    ``max_i val_i + g_i . step`` where three of the support points ``idx`` of the gradients
    (m, 2) bind equally (at most ``keep``)."""
    if idx.shape[0] < 3:
        return np.zeros((0, 2))
    val, g = val[idx], g[idx]
    tri = _TRIPLES.get(idx.shape[0])
    if tri is None:
        tri = np.array(list(itertools.combinations(range(idx.shape[0]), 3)), dtype=np.intp)
        _TRIPLES[idx.shape[0]] = tri
    # val_i + g_i . d = t for the three: subtract the first, solve 2 x 2 by Cramer's rule
    gt, vt = g[tri], val[tri]  # (T, 3, 2), (T, 3)
    e1, e2 = gt[:, 1] - gt[:, 0], gt[:, 2] - gt[:, 0]
    r1, r2 = vt[:, 0] - vt[:, 1], vt[:, 0] - vt[:, 2]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    ok = np.abs(det) > 1e-12
    if not ok.any():
        return np.zeros((0, 2))
    det, e1, e2, r1, r2 = det[ok], e1[ok], e2[ok], r1[ok], r2[ok]
    delta = np.stack(
        [(r1 * e2[:, 1] - r2 * e1[:, 1]) / det, (e1[:, 0] * r2 - e2[:, 0] * r1) / det], axis=1
    )
    delta = delta[np.all(np.abs(delta) <= radius, axis=1)]
    if delta.shape[0] == 0:
        return delta
    model = (val[None, :] + delta @ g.T).max(axis=1)
    return np.asarray(delta[np.argsort(model)[:keep]], dtype=np.float64)


_TRIPLES: dict[int, NDArray[np.intp]] = {}


# --------------------------------------------------------------------------------------------
# the exact body


@dataclass(frozen=True)
class _Exact:
    """The exact body at one pose (O at z = 0): ``z``, O's lowest non-penetrating height
    (-inf: no known ground under it); per segment and crossed cell (8, K) what O must rise by
    (``seg_need``), the cells (``seg_row``, ``seg_col``) and their centres along the segment
    (``seg_t``, m); per grid vertex inside the belly (M,) ``v_need``, ``vi``, ``vj``."""

    z: float
    seg_need: FloatArray
    seg_row: NDArray[np.intp]
    seg_col: NDArray[np.intp]
    seg_t: FloatArray
    v_need: FloatArray
    vi: NDArray[np.intp]
    vj: NDArray[np.intp]

    def cuts_above(self, level: float, window: float, margin: float, keep: int = 8) -> Cuts:
        """The exact constraints needing more than ``level``, with (for segments) the cells
        within ``window`` (m) of each that need more than ``level - margin``."""
        seg_max = self.seg_need.max(axis=1)
        cells = []
        for s in np.nonzero(seg_max > level)[0]:
            j = int(np.argmax(self.seg_need[s]))
            near = (np.abs(self.seg_t[s] - self.seg_t[s, j]) <= window) & (
                self.seg_need[s] > level - margin
            )
            near |= self.seg_need[s] > level
            c = np.nonzero(near)[0]
            cells.append(np.stack([np.full(c.shape, s), self.seg_row[s, c], self.seg_col[s, c]], 1))
        sel = np.nonzero(self.v_need > level)[0]
        sel = sel[np.argsort(self.v_need[sel])[::-1][:keep]]
        return Cuts(
            np.concatenate(cells).astype(np.intp) if cells else _no_cells(),
            np.stack([self.vi[sel], self.vj[sel]], axis=1).astype(np.intp),
        )


def _crossings(
    grid: WorldGrid, a: FloatArray, b: FloatArray
) -> tuple[FloatArray, NDArray[np.intp], NDArray[np.intp], FloatArray]:
    """Where segments a -> b (n, 3) cross cell boundaries: what O must rise by there for the
    segment to clear the higher of the two cells it passes between, that cell (row, col) and
    the crossing's fraction along the segment; each (n, Kx + Ky), -inf where there is none.
    The boundaries are x = x0 + (c + 1/2) h and y = y0 + (c + 1/2) h."""
    h = grid.resolution
    n = a.shape[0]
    rows, cols = grid.shape
    width = cols + 2  # of the padded grid
    # both axes at once: entries [:n] are the x boundaries, [n:] the y ones
    pa = np.concatenate([a[:, 0], a[:, 1]])
    pb = np.concatenate([b[:, 0], b[:, 1]])
    qa = np.concatenate([a[:, 1], a[:, 0]])
    qb = np.concatenate([b[:, 1], b[:, 0]])
    org = np.repeat(grid.origin, n)
    org_q = np.repeat(grid.origin[::-1], n)
    c_lo = np.ceil((np.minimum(pa, pb) - org) / h - 0.5)
    c_hi = np.floor((np.maximum(pa, pb) - org) / h - 0.5)
    k = int(max(float((c_hi - c_lo).max()), -1.0)) + 1
    c = c_lo[:, None] + np.arange(k)[None, :]
    dp = pb - pa
    moving = np.abs(dp) >= 1e-15
    valid = (c <= c_hi[:, None]) & moving[:, None]
    t = (org[:, None] + (c + 0.5) * h - pa[:, None]) / np.where(moving, dp, 1.0)[:, None]
    q = qa[:, None] + t * (qb - qa)[:, None]
    z = (
        np.concatenate([a[:, 2], a[:, 2]])[:, None]
        + t * np.concatenate([b[:, 2] - a[:, 2], b[:, 2] - a[:, 2]])[:, None]
    )
    n_c = np.repeat([cols, rows], n)[:, None]
    n_q = np.repeat([rows, cols], n)[:, None]
    ci = np.clip(c, -1, n_c - 1).astype(np.intp) + 1  # padded index of the lower cell
    qi = np.clip(np.rint((q - org_q[:, None]) / h), -1, n_q).astype(np.intp) + 1
    x_axis = (np.arange(2 * n) < n)[:, None]
    idx = np.where(x_axis, qi * width + ci, ci * width + qi)
    d1 = grid.flat[idx]
    d2 = grid.flat[idx + np.where(x_axis, 1, width)]
    upper = d2 > d1
    need = np.where(valid, np.maximum(d1, d2) - z, -np.inf)
    cell = ci - 1 + upper
    row = np.where(x_axis, qi - 1, cell)
    col = np.where(x_axis, cell, qi - 1)

    return (
        np.concatenate([need[:n], need[n:]], axis=1),
        np.concatenate([row[:n], row[n:]], axis=1).astype(np.intp),
        np.concatenate([col[:n], col[n:]], axis=1).astype(np.intp),
        np.concatenate([t[:n], t[n:]], axis=1),
    )


def _exact(
    grid: WorldGrid, body: _Body, x: float, y: float, yaw: float, pitch: float, roll: float
) -> _Exact:
    """The exact body at one pose; raises :class:`WorldError` when it is over cells outside
    the map.

    Along a segment z is linear within each cell, so its lowest point over a cell is at an end
    of the cell's stretch: a segment end, or a crossing of a cell boundary (where it is over
    both cells). A segment whose ends are over the map is over it all (the map is convex).
    """
    rot = _rot1(yaw, pitch, roll)
    o = np.array([x, y, 0.0])
    a = body.seg_a @ rot.T + o
    b = body.seg_b @ rot.T + o
    h = grid.resolution
    rows, cols = grid.shape
    ends = np.concatenate([a, b])
    ec = np.rint((ends[:, 0] - grid.origin[0]) / h).astype(np.intp)
    er = np.rint((ends[:, 1] - grid.origin[1]) / h).astype(np.intp)
    out = (ec < 0) | (ec >= cols) | (er < 0) | (er >= rows)
    if out.any():
        k = int(np.argmax(out)) % a.shape[0]
        x_min, x_max, y_min, y_max = grid.extent()
        raise WorldError(
            f"the robot left the world: skeleton segment {_SEGMENT_NAMES[k]} "
            f"({a[k, 0]:.3f}, {a[k, 1]:.3f}) -> ({b[k, 0]:.3f}, {b[k, 1]:.3f}) m passes over "
            f"cells outside the map (x {x_min:.3f}..{x_max:.3f}, y {y_min:.3f}..{y_max:.3f} m)"
        )
    n = a.shape[0]
    end_need = (grid.d_pad[er + 1, ec + 1] - ends[:, 2]).reshape(2, n).T
    cn, cr, cc, ct = _crossings(grid, a, b)
    seg_need = np.concatenate([end_need, cn], axis=1)
    seg_row = np.concatenate([er.reshape(2, n).T, cr], axis=1)
    seg_col = np.concatenate([ec.reshape(2, n).T, cc], axis=1)
    length = np.hypot(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1])[:, None]
    seg_t = np.concatenate([np.zeros((n, 1)), np.ones((n, 1)), ct], axis=1) * length
    z = float(seg_need.max())
    v_need, vi, vj = _belly(grid, body, rot, x, y, z)
    if v_need.size:
        z = max(z, float(v_need.max()))
    return _Exact(z, seg_need, seg_row, seg_col, seg_t, v_need, vi, vj)


def _belly(
    grid: WorldGrid, body: _Body, rot: FloatArray, x: float, y: float, floor: float
) -> tuple[FloatArray, NDArray[np.intp], NDArray[np.intp]]:
    """The belly's interior, exactly: the lowest point of the base plane over a cell's part of
    the rectangle is a cell corner inside it or lies on its edges (the edge segments). Returns
    what O must rise by for each grid vertex strictly inside (M,), and the vertices (M,) x 2;
    nothing when no vertex can need more than ``floor`` (the edges' need)."""
    none = (np.zeros(0), np.zeros(0, np.intp), np.zeros(0, np.intp))
    h = grid.resolution
    x0, y0 = grid.origin
    rows, cols = grid.shape
    m = rot[:2, :2]
    lb, hw = body.tpl.length, body.tpl.half_width
    if abs(float(np.linalg.det(m))) < 1e-9:
        return none
    corners = np.array([[0.0, hw], [0.0, -hw], [lb, hw], [lb, -hw]]) @ m.T + np.array([x, y])
    j0 = max(math.ceil((corners[:, 0].min() - x0) / h + 0.5), 0)
    j1 = min(math.floor((corners[:, 0].max() - x0) / h + 0.5), cols)
    i0 = max(math.ceil((corners[:, 1].min() - y0) / h + 0.5), 0)
    i1 = min(math.floor((corners[:, 1].max() - y0) / h + 0.5), rows)
    if j1 < j0 or i1 < i0:
        return none
    corner_z = np.array([[0.0, hw], [0.0, -hw], [lb, hw], [lb, -hw]]) @ rot[2, :2]
    if float(grid.vertex_max[i0 : i1 + 1, j0 : j1 + 1].max()) - float(corner_z.min()) <= floor:
        return none
    jj = np.arange(j0, j1 + 1)
    ii = np.arange(i0, i1 + 1)
    vx = (x0 - x + (jj - 0.5) * h)[None, :]
    vy = (y0 - y + (ii - 0.5) * h)[:, None]
    inv = np.linalg.inv(m)
    aa = inv[0, 0] * vx + inv[0, 1] * vy
    bb = inv[1, 0] * vx + inv[1, 1] * vy
    r_i, c_j = np.nonzero((aa > 0.0) & (aa < lb) & (np.abs(bb) < hw))
    a_v, b_v = aa[r_i, c_j], bb[r_i, c_j]
    vi, vj = ii[r_i], jj[c_j]
    need = grid.vertex_max[vi, vj] - (a_v * rot[2, 0] + b_v * rot[2, 1])
    return np.asarray(need, dtype=np.float64), vi, vj


def exact_clearance(grid: WorldGrid | ElevationMap, robot: RobotModel, q: ArrayLike) -> float:
    """Exact minimum of z - D over the skeleton of configuration ``q`` (NQ,), m.

    Unknown cells do not count (+inf when the body is over no known cell); a body over cells
    outside the map raises :class:`WorldError`.
    """
    wg = _as_grid(grid)
    qq = np.asarray(q, dtype=np.float64).reshape(NQ)
    body = _body(robot, qq[6:10], wg.resolution, SolverOptions())
    ex = _exact(wg, body, qq[OX], qq[OY], qq[YAW], qq[PITCH], qq[ROLL])
    return float(qq[OZ] - ex.z)


# --------------------------------------------------------------------------------------------
# the rest pose


def rest_pose(
    grid: WorldGrid | ElevationMap,
    robot: RobotModel,
    x: float,
    y: float,
    yaw: float,
    flippers: ArrayLike,
    pitch0: float = 0.0,
    roll0: float = 0.0,
    *,
    rolling_radius: float = 0.0,
    cuts: Cuts | None = None,
    options: SolverOptions | None = None,
    step: float | None = None,
) -> RestPose:
    """The lowest-CoG non-penetrating pose near (pitch0, roll0) with O over (x, y).

    ``grid``: the inflated map (a :class:`WorldGrid`, or an ``ElevationMap`` prepared on every
    call). ``flippers`` (4,) alpha_l, alpha_r, beta_l, beta_r (rad). With ``rolling_radius``
    r > 0, O's horizontal position is (x, y) + r (pitch - pitch0) (cos yaw, sin yaw) (the rear
    wheel rolls), returned as ``x``, ``y``. ``cuts``: exact constraints from a previous solve
    (its result's ``cuts``), to start from. ``step``: the first pattern step (rad; default
    ``options.step_init``). Raises :class:`WorldError` when the body is over cells outside the
    map or over no known ground.
    """
    opts = options or SolverOptions()
    wg = _as_grid(grid)
    fl = np.asarray(flippers, dtype=np.float64).reshape(4)
    if not (np.all(np.isfinite(fl)) and all(map(math.isfinite, (x, y, yaw, pitch0, roll0)))):
        raise ValueError("rest_pose: position, angles and flippers must be finite")
    if not wg.inside(x, y):
        x_min, x_max, y_min, y_max = wg.extent()
        raise WorldError(
            f"the robot left the world: O = ({x:.3f}, {y:.3f}) m is outside the map "
            f"(x {x_min:.3f}..{x_max:.3f}, y {y_min:.3f}..{y_max:.3f} m)"
        )
    body = _body(robot, fl, wg.resolution, opts)
    known = cuts if cuts is not None else Cuts()
    bound = opts.angle_bound
    pitch = float(np.clip(pitch0, -bound, bound))
    roll = float(np.clip(roll0, -bound, bound))
    first = opts.step_init if step is None else max(float(step), opts.step_min)
    window = 3.0 * wg.resolution
    polls = rounds = 0
    while True:
        cd = _cut_data(wg, body, known)
        search = _Search(wg, body, cd, x, y, yaw, rolling_radius, pitch0, bound)
        st, n = search.descend(pitch, roll, first, opts)
        pitch, roll = float(st.c[0]), float(st.c[1])
        polls += n
        rounds += 1
        o_x, o_y = search.origin(np.array(pitch))
        ox, oy = float(o_x), float(o_y)
        cog_dz = float(_rot1(yaw, pitch, roll)[2] @ body.cog)
        z_sampled = st.f - cog_dz
        ex = _exact(wg, body, ox, oy, yaw, pitch, roll)
        if not math.isfinite(ex.z):
            raise WorldError(f"no known ground under the robot at ({x:.3f}, {y:.3f}) m")
        if ex.z <= z_sampled + _AGREE or rounds >= opts.max_rounds:
            break
        # cutting planes: the exact constraints above the sampled rest (and the cells around
        # them, over which the contact slides as the pose moves) join the search
        known = known.merge(ex.cuts_above(z_sampled + _AGREE, window, 0.001))
        first = 4.0 * opts.step_min
    z = ex.z
    return RestPose(
        z=float(z),
        pitch=pitch,
        roll=roll,
        clearance=0.0,
        x=ox,
        y=oy,
        cog_height=float(z + cog_dz),
        polls=polls,
        rounds=rounds,
        cuts=_near_cuts(known, st.row[body.samples.shape[1] :], float(z)),
    )


def _near_cuts(cuts: Cuts, need: FloatArray, z: float) -> Cuts:
    """The cuts within ``_KEEP_BELOW`` of binding, given what each needs (C + V,) at the rest
    (the most binding first, at most ``_MAX_CELL_CUTS`` and ``_MAX_VERTEX_CUTS``)."""
    if len(cuts) == 0:
        return cuts
    nc = cuts.cells.shape[0]
    c_need, v_need = need[:nc], need[nc:]
    c_sel = np.nonzero(c_need > z - _KEEP_BELOW)[0]
    c_sel = c_sel[np.argsort(c_need[c_sel])[::-1][:_MAX_CELL_CUTS]]
    v_sel = np.nonzero(v_need > z - _KEEP_BELOW)[0]
    v_sel = v_sel[np.argsort(v_need[v_sel])[::-1][:_MAX_VERTEX_CUTS]]
    return Cuts(cuts.cells[c_sel], cuts.vertices[v_sel])


# --------------------------------------------------------------------------------------------
# the world


def _finite(name: str, value: ArrayLike, shape: tuple[int, ...]) -> FloatArray:
    a = np.asarray(value, dtype=np.float64)
    if a.shape != shape:
        a = a.reshape(shape) if a.size == math.prod(shape) else a
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite with shape {shape}, got {np.asarray(value)!r}")
    return a


class QuasiStaticWorld:
    """The simulated robot on an inflated map (see the module docstring for the model).

    ``inflated``: the world's inflated map D; ``params``: track slip, flipper speed and track
    time constant (e.g. a ``SimConfig``); (``x``, ``y``) O's start, ``yaw``, ``flippers`` (4,).
    ``rolling``: pitching rolls the rear wheel (METHOD 6); ``wall_height`` (m, None: off):
    refuse translations that push the resting body deeper than this into the terrain.
    """

    def __init__(
        self,
        inflated: ElevationMap | WorldGrid,
        robot: RobotModel,
        params: WorldParams | None = None,
        x: float = 0.0,
        y: float = 0.0,
        yaw: float = 0.0,
        flippers: Sequence[float] | FloatArray = (0.0, 0.0, 0.0, 0.0),
        *,
        rolling: bool = True,
        wall_height: float | None = 0.01,
        options: SolverOptions | None = None,
    ) -> None:
        p = params if params is not None else Params()
        if not 0.0 <= p.track_slip < 1.0:
            raise ValueError(f"track_slip must be in [0, 1), got {p.track_slip}")
        if not p.flipper_speed_max > 0.0:
            raise ValueError(f"flipper_speed_max must be > 0, got {p.flipper_speed_max}")
        if not p.track_time_constant >= 0.0:
            raise ValueError(f"track_time_constant must be >= 0, got {p.track_time_constant}")
        if wall_height is not None and not wall_height > 0.0:
            raise ValueError(f"wall_height must be > 0 or None, got {wall_height}")
        self.grid = _as_grid(inflated)
        self.robot = robot
        self.slip = float(p.track_slip)
        self.flipper_speed_max = float(p.flipper_speed_max)
        self.track_time_constant = float(p.track_time_constant)
        self.rolling = rolling
        self.wall_height = wall_height
        self.options = options or SolverOptions()
        lim = robot.limits
        fl = np.clip(_finite("flippers", flippers, (4,)), lim.flipper_min, lim.flipper_max)
        self._cuts = Cuts()
        self._tracks = np.zeros(2)
        self._flippers = fl.copy()
        self.blocked = False
        self.time = 0.0
        self._change = math.inf
        rest = rest_pose(
            self.grid,
            robot,
            float(x),
            float(y),
            float(yaw),
            fl,
            options=self.options,
            step=math.radians(2.0),
        )
        self._q = np.zeros(NQ)
        self._set(rest, float(yaw))
        self.last_rest = rest

    # -- state ---------------------------------------------------------------------------------

    @property
    def q(self) -> FloatArray:
        """The configuration (NQ,) (a copy)."""
        return self._q.copy()

    @property
    def track_speeds(self) -> FloatArray:
        """Measured track speeds (2,) left, right, m/s (a copy)."""
        return self._tracks.copy()

    @property
    def flippers(self) -> FloatArray:
        """Measured flipper angles (4,) alpha_l, alpha_r, beta_l, beta_r, rad (a copy)."""
        return self._flippers.copy()

    def joint_state(self) -> JointState:
        return JointState(self._tracks.copy(), self._flippers.copy())

    def mocap(self) -> tuple[FloatArray, FloatArray]:
        """The motion-capture rigid body: position (3,) and quaternion (4,) x, y, z, w."""
        q = self._q
        return rigid_body_pose(q[OX : OZ + 1], q[YAW], q[PITCH], q[ROLL], self.robot)

    def _set(self, rest: RestPose, yaw: float) -> None:
        self._q[OX], self._q[OY], self._q[OZ] = rest.x, rest.y, rest.z
        self._q[YAW] = float(wrap_angle(yaw))
        self._q[PITCH], self._q[ROLL] = rest.pitch, rest.roll
        self._q[6:10] = self._flippers
        self._cuts = rest.cuts

    # -- stepping ------------------------------------------------------------------------------

    def step(
        self,
        dt: float,
        track_left_cmd: float,
        track_right_cmd: float,
        flipper_cmd: ArrayLike | None = None,
    ) -> RestPose:
        """Advance by ``dt`` s under track speed commands (m/s) and flipper commands (4,) rad
        (None: hold the flippers where they are).

        Returns the new rest pose. Raises :class:`WorldError` when the robot leaves the map.
        """
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a positive number of seconds, got {dt}")
        cmd = _finite("track commands", [track_left_cmd, track_right_cmd], (2,))
        fcmd = self._flippers if flipper_cmd is None else _finite("flipper_cmd", flipper_cmd, (4,))
        lim = self.robot.limits
        vmax = lim.track_speed_max
        cmd = np.clip(cmd, -vmax, vmax)
        tau = self.track_time_constant
        gain = 1.0 if tau == 0.0 else -math.expm1(-dt / tau)
        self._tracks = self._tracks + gain * (cmd - self._tracks)
        target = np.clip(fcmd, lim.flipper_min, lim.flipper_max)
        reach = self.flipper_speed_max * dt
        self._flippers = self._flippers + np.clip(target - self._flippers, -reach, reach)

        q = self._q
        ground = (1.0 - self.slip) * self._tracks
        v = 0.5 * float(ground[0] + ground[1])
        omega = float(ground[1] - ground[0]) / self.robot.geometry.track_separation
        yaw0 = float(q[YAW])
        yaw1 = yaw0 + omega * dt
        heading = yaw0 + 0.5 * omega * dt
        travel = v * dt * math.cos(float(q[PITCH]))
        x1 = float(q[OX]) + travel * math.cos(heading)
        y1 = float(q[OY]) + travel * math.sin(heading)
        self.blocked = False
        moving = travel != 0.0 or omega != 0.0
        if self.wall_height is not None and moving and self._pushes_into_wall(x1, y1, yaw1):
            x1, y1, yaw1 = float(q[OX]), float(q[OY]), yaw0
            self.blocked = True
        rest = rest_pose(
            self.grid,
            self.robot,
            x1,
            y1,
            yaw1,
            self._flippers,
            float(q[PITCH]),
            float(q[ROLL]),
            rolling_radius=self.robot.geometry.wheel_radius if self.rolling else 0.0,
            cuts=self._cuts,
            options=self.options,
            step=self._next_step(),
        )
        self._change = math.hypot(rest.pitch - float(q[PITCH]), rest.roll - float(q[ROLL]))
        self._set(rest, yaw1)
        self.time += dt
        self.last_rest = rest
        return rest

    def _next_step(self) -> float:
        """First pattern step of the next solve: twice the last change of (pitch, roll),
        within [step_min, step_init] (the search doubles it while it succeeds)."""
        o = self.options
        return min(o.step_init, max(o.step_min, 2.0 * self._change))

    def _pushes_into_wall(self, x1: float, y1: float, yaw1: float) -> bool:
        """Whether moving O to (x1, y1, yaw1) at the current pitch and roll (new flippers)
        pushes the sampled body more than ``wall_height`` deeper into the terrain."""
        assert self.wall_height is not None
        q = self._q
        body = _body(self.robot, self._flippers, self.grid.resolution, self.options)
        pitch = np.full(2, q[PITCH])
        roll = np.full(2, q[ROLL])
        rot = rotation(np.array([q[YAW], yaw1]), pitch, roll)
        vals = _sample_values(
            self.grid, body.samples, rot, np.array([q[OX], x1]), np.array([q[OY], y1])
        )
        z = vals.max(axis=1)
        return bool(z[1] - max(z[0], q[OZ]) > self.wall_height)
