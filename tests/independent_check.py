"""An independent validator of plans, written from docs/METHOD.md sections 1-3 and 5 only.

It deliberately shares no code with the planner: it does not import ``shared.checks``,
``shared.contact``, ``shared.kinematics``, ``shared.inflation`` or ``shared.planner``. Only the
grid type (``shared.elevation.ElevationMap``) and the robot model (``shared.robot``) are used.

    validate_plan(plan, elevation, robot, *, tol=0.002, eps=0.005) -> list[str]

returns human-readable problems, one per failed check, each starting with ``config <i>:`` and
naming the check with METHOD section 8's names (``clearance``, ``support``, ``stability``,
``pitch_range``, ``roll_range``, ``flipper_range``, ``step_pitch``, ``step_roll``,
``step_height``, ``step_flipper``, ``sweep``, ``unknown_cell``, ``outside_map``) plus
``consistency`` (S_l2 - S_r2 must equal w * y_B) and ``malformed``. An empty list means valid.

Decisions (where METHOD leaves room):

- ``elevation`` is the RAW map. The inflated height D is computed here by brute force, per
  cell, lazily and cached: D(q) = max over cells p with |c(q) - c(p)| <= r (1e-9 relative slack
  so rim cells count) of h(p) + sqrt(r^2 - |c(q) - c(p)|^2). Cells outside the grid do not
  exist (they are not obstacles); any NaN cell within r makes D(q) NaN.
- A world point is sampled by its nearest cell (``ElevationMap.cell_of``, numpy ``rint``).
- The body is sampled: tracks S2-S1 and the four flippers every <= resolution / 2 (both ends
  included), the belly rectangle S_l2 S_l1 S_r1 S_r2 on a grid every <= resolution.
- Support of a side: some sample of its track or of its two flippers has z <= D + eps.
- Stability: the CoG (``robot.cog_body`` in B) is projected on the ground and compared with the
  convex hull of the ground projections of every touching sample (belly included). The margin
  is signed (positive inside: distance to the nearest hull edge; negative outside: minus the
  distance to the hull). Degenerate hulls (one point, collinear points) have no interior, so
  the margin is minus the distance to that point / segment. A problem is reported only when the
  margin is below -1 mm.
- Per-step bounds (defaults from METHOD 5): 0.6 rad per flipper, 15 deg pitch, 10 deg roll,
  3 cm of S_middle,2 height, each + 1e-9.
- ``check_sweep=True`` (off by default) also interpolates each consecutive pair linearly (O,
  yaw by the shortest way, pitch, roll, the four flippers; S_l2 / S_r2 rebuilt from O and the
  angles) at <= 1 deg and <= 3 mm and checks clearance / known cells at the interior poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, QhullError

from shared.elevation import ElevationMap
from shared.robot import RobotModel

__all__ = [
    "BruteInflation",
    "PART_NAMES",
    "body_points",
    "configuration_metrics",
    "rotation",
    "skeleton",
    "validate_plan",
]

PART_NAMES = (
    "left track",
    "left front flipper",
    "left rear flipper",
    "right track",
    "right front flipper",
    "right rear flipper",
    "belly",
)
LEFT_PARTS = (0, 1, 2)
RIGHT_PARTS = (3, 4, 5)
ANGLE_KEYS = ("yaw", "pitch", "roll", "alpha_l", "alpha_r", "beta_l", "beta_r")
FLIPPER_KEYS = ("alpha_l", "alpha_r", "beta_l", "beta_r")

CONSISTENCY_TOL = 0.001  # m
STABILITY_TOL = 0.001  # m, plus half a cell: touching stretches end between samples
LIMIT_SLACK = 1e-9


# ------------------------------------------------------------------------------------------
# inflation by brute force


class BruteInflation:
    """Inflated height D per cell of a raw map, computed by brute force on demand and cached."""

    def __init__(self, elevation: ElevationMap, radius: float) -> None:
        self.map = elevation
        self.h = np.asarray(elevation.heights, dtype=np.float64)
        self.rows, self.cols = self.h.shape
        res = float(elevation.resolution)
        r = float(radius)
        reach = int(math.floor(r / res)) + 1
        di, dj, c = [], [], []
        for a in range(-reach, reach + 1):
            for b in range(-reach, reach + 1):
                d2 = (a * a + b * b) * res * res
                if d2 <= r * r * (1.0 + 1e-9):
                    di.append(a)
                    dj.append(b)
                    c.append(math.sqrt(max(r * r - d2, 0.0)))
        self.di = np.array(di, dtype=np.intp)
        self.dj = np.array(dj, dtype=np.intp)
        self.c = np.array(c, dtype=np.float64)
        self.cache = np.full(self.h.shape, np.nan)
        self.done = np.zeros(self.h.shape, dtype=bool)

    def _fill(self, rows: NDArray[np.intp], cols: NDArray[np.intp]) -> None:
        """Compute D for the given (in-grid, not yet cached, unique) cells."""
        best = np.full(rows.shape, -np.inf)
        unknown = np.zeros(rows.shape, dtype=bool)
        for a, b, c in zip(self.di, self.dj, self.c, strict=True):
            pr = rows + a
            pc = cols + b
            ok = (pr >= 0) & (pr < self.rows) & (pc >= 0) & (pc < self.cols)
            v = np.full(rows.shape, -np.inf)
            v[ok] = self.h[pr[ok], pc[ok]]
            nan = np.isnan(v)
            unknown |= nan
            v[nan] = -np.inf
            np.maximum(best, v + c, out=best)
        best[unknown] = np.nan
        self.cache[rows, cols] = best
        self.done[rows, cols] = True

    def at_cells(self, rows: NDArray[np.intp], cols: NDArray[np.intp]) -> NDArray[np.float64]:
        """D at in-grid cells (arrays of one shape)."""
        rows = np.asarray(rows, dtype=np.intp)
        cols = np.asarray(cols, dtype=np.intp)
        need = ~self.done[rows, cols]
        if need.any():
            flat = np.unique(rows[need] * self.cols + cols[need])
            self._fill(flat // self.cols, flat % self.cols)
        return self.cache[rows, cols]

    def sample(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
        """(D, inside) at world points by nearest cell; D is NaN outside the grid."""
        row, col = self.map.cell_of(x, y)
        row = np.asarray(row, dtype=np.intp)
        col = np.asarray(col, dtype=np.intp)
        inside = (row >= 0) & (row < self.rows) & (col >= 0) & (col < self.cols)
        d = np.full(np.shape(x), np.nan)
        if inside.any():
            d[inside] = self.at_cells(row[inside], col[inside])
        return d, inside


# ------------------------------------------------------------------------------------------
# geometry


def rotation(yaw: float, pitch: float, roll: float) -> NDArray[np.float64]:
    """R = Rz(yaw) Ry(pitch) Rx(roll); columns are x_B, y_B, z_B in W."""
    cz, sz = math.cos(yaw), math.sin(yaw)
    cy, sy = math.cos(pitch), math.sin(pitch)
    cx, sx = math.cos(roll), math.sin(roll)
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class Pose:
    o: NDArray[np.float64]  # S_middle,2
    yaw: float
    pitch: float
    roll: float
    alpha_l: float
    alpha_r: float
    beta_l: float
    beta_r: float

    @property
    def rot(self) -> NDArray[np.float64]:
        return rotation(self.yaw, self.pitch, self.roll)


def skeleton(pose: Pose, robot: RobotModel) -> dict[str, NDArray[np.float64]]:
    """World positions of S_s0..S_s3 for s in {l, r}, keyed 'l0', 'l1', ..., 'r3'."""
    g = robot.geometry
    R = pose.rot
    xb, yb, zb = R[:, 0], R[:, 1], R[:, 2]
    out: dict[str, NDArray[np.float64]] = {}
    for side, sign, alpha, beta in (
        ("l", 1.0, pose.alpha_l, pose.beta_l),
        ("r", -1.0, pose.alpha_r, pose.beta_r),
    ):
        s2 = pose.o + sign * 0.5 * g.track_separation * yb
        s1 = s2 + g.base_length * xb
        s0 = s1 + g.front_flipper_length * (math.cos(alpha) * xb + math.sin(alpha) * zb)
        s3 = s2 + g.rear_flipper_length * (-math.cos(beta) * xb + math.sin(beta) * zb)
        out[side + "0"], out[side + "1"], out[side + "2"], out[side + "3"] = s0, s1, s2, s3
    return out


def _segment(
    a: NDArray, b: NDArray, step: float, cells: tuple[float, tuple[float, float]] | None = None
) -> NDArray[np.float64]:
    """Points along a -> b every <= step; with ``cells`` = (resolution, origin) also the points
    just before and after every crossing of a cell boundary (x or y = origin + (k + 1/2) res).
    Within one cell z is linear along the segment, so the lowest z - D of the segment is then
    at one of the points: the check is exact, not merely dense."""
    n = max(2, int(math.ceil(float(np.linalg.norm(b - a)) / step - 1e-12)) + 1)
    ts = [np.linspace(0.0, 1.0, n)]
    if cells is not None:
        res, origin = cells
        for axis in (0, 1):
            lo, hi = sorted((float(a[axis]), float(b[axis])))
            if hi - lo < 1e-12:
                continue
            k = np.arange(
                math.floor((lo - origin[axis]) / res - 0.5), math.ceil((hi - origin[axis]) / res)
            )
            lines = origin[axis] + (k + 0.5) * res
            t = (lines - a[axis]) / (b[axis] - a[axis])
            t = t[(t > 0.0) & (t < 1.0)]
            ts += [np.clip(t - 1e-9, 0.0, 1.0), np.clip(t + 1e-9, 0.0, 1.0)]
    t = np.sort(np.concatenate(ts))[:, None]
    return a[None, :] + t * (b - a)[None, :]


def body_points(
    pose: Pose,
    robot: RobotModel,
    resolution: float,
    origin: tuple[float, float] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Sample points of the body's skeleton (N x 3) and the part index of each (PART_NAMES).
    With the grid's ``origin``, tracks and flippers also get the points on both sides of every
    cell boundary they cross (see ``_segment``)."""
    sk = skeleton(pose, robot)
    seg_step = 0.5 * resolution
    pts: list[NDArray] = []
    part: list[NDArray] = []
    for k, (a, b) in enumerate(
        (
            ("l2", "l1"),
            ("l1", "l0"),
            ("l2", "l3"),
            ("r2", "r1"),
            ("r1", "r0"),
            ("r2", "r3"),
        )
    ):
        p = _segment(sk[a], sk[b], seg_step, None if origin is None else (resolution, origin))
        pts.append(p)
        part.append(np.full(len(p), k, dtype=np.intp))
    # the belly: lines parallel to the tracks at most one cell apart, each sampled like a
    # segment (with every cell-boundary crossing when the grid is known)
    g = robot.geometry
    nb = max(2, int(math.ceil(g.track_separation / resolution - 1e-12)) + 1)
    lines = []
    for u in np.linspace(0.0, 1.0, nb)[1:-1]:
        a = sk["r2"] + u * (sk["l2"] - sk["r2"])
        b = sk["r1"] + u * (sk["l1"] - sk["r1"])
        lines.append(_segment(a, b, seg_step, None if origin is None else (resolution, origin)))
    belly = np.concatenate(lines) if lines else np.zeros((0, 3))
    pts.append(belly)
    part.append(np.full(len(belly), 6, dtype=np.intp))
    return np.concatenate(pts), np.concatenate(part)


# ------------------------------------------------------------------------------------------
# stability


def _dist_point_segment(p: NDArray, a: NDArray, b: NDArray) -> float:
    ab = b - a
    den = float(ab @ ab)
    t = 0.0 if den <= 0.0 else min(1.0, max(0.0, float((p - a) @ ab) / den))
    return float(np.linalg.norm(p - (a + t * ab)))


def support_margin(points_xy: NDArray[np.float64], p: NDArray[np.float64]) -> float:
    """Signed distance of p to the convex hull of points_xy (+ inside, - outside)."""
    pts = np.unique(np.round(points_xy, 9), axis=0)
    if len(pts) == 0:
        return -math.inf
    if len(pts) == 1:
        return -float(np.linalg.norm(p - pts[0]))
    verts: NDArray | None = None
    if len(pts) >= 3:
        try:
            hull = ConvexHull(pts)
            if hull.volume > 1e-12:
                verts = pts[hull.vertices]  # counter-clockwise in 2-D
        except QhullError:
            verts = None
    if verts is None:  # collinear: the hull is the segment between the extremes
        centre = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - centre)
        t = (pts - centre) @ vt[0]
        return -_dist_point_segment(p, pts[int(np.argmin(t))], pts[int(np.argmax(t))])
    n = len(verts)
    inside = True
    dists = []
    for i in range(n):
        a, b = verts[i], verts[(i + 1) % n]
        e = b - a
        cross = e[0] * (p[1] - a[1]) - e[1] * (p[0] - a[0])
        if cross < 0.0:
            inside = False
        dists.append(_dist_point_segment(p, a, b))
    d = min(dists)
    return d if inside else -d


# ------------------------------------------------------------------------------------------
# evaluation of one configuration


def _pose_of(cfg: dict[str, Any], robot: RobotModel) -> tuple[Pose, list[str]]:
    """Pose from a plan configuration, with the consistency problems (S_l2 - S_r2 vs angles)."""
    sl = np.asarray(cfg["s_l2"], dtype=np.float64).reshape(3)
    sr = np.asarray(cfg["s_r2"], dtype=np.float64).reshape(3)
    ang = {k: float(cfg[k]) for k in ANGLE_KEYS}
    if not (np.isfinite(sl).all() and np.isfinite(sr).all()):
        raise ValueError("s_l2 / s_r2 not finite")
    for k, v in ang.items():
        if not math.isfinite(v):
            raise ValueError(f"{k} not finite")
    pose = Pose(o=0.5 * (sl + sr), **ang)
    yb = pose.rot[:, 1]
    err = float(np.linalg.norm((sl - sr) - robot.geometry.track_separation * yb))
    problems = []
    if err > CONSISTENCY_TOL:
        problems.append(
            f"consistency: |s_l2 - s_r2 - w*y_B| = {err * 1000:.1f} mm (> 1 mm): the axle points "
            f"do not match yaw/pitch/roll and the track separation"
        )
    return pose, problems


def _evaluate_pose(
    pose: Pose, elevation: ElevationMap, robot: RobotModel, infl: BruteInflation
) -> dict[str, Any]:
    pts, part = body_points(pose, robot, elevation.resolution, elevation.origin)
    d, inside = infl.sample(pts[:, 0], pts[:, 1])
    known = inside & np.isfinite(d)
    gap = np.where(known, pts[:, 2] - d, np.nan)
    return {"pts": pts, "part": part, "inside": inside, "known": known, "gap": gap}


def _geometry_problems(ev: dict[str, Any], tol: float, what: str = "") -> list[str]:
    """outside_map, unknown_cell and clearance problems of evaluated body samples."""
    out: list[str] = []
    pts, part, inside, known, gap = ev["pts"], ev["part"], ev["inside"], ev["known"], ev["gap"]
    for mask, check, text in (
        (~inside, "outside_map", "outside the map"),
        (inside & ~known, "unknown_cell", "over unknown cells (NaN within r)"),
    ):
        if mask.any():
            idx = np.flatnonzero(mask)
            parts = sorted({PART_NAMES[k] for k in part[idx]})
            p = pts[idx[0]]
            out.append(
                f"{check}{what}: {len(idx)} body points {text}, in {', '.join(parts)} "
                f"(e.g. at x={p[0]:.3f}, y={p[1]:.3f})"
            )
    bad = known & (gap < -tol)
    if bad.any():
        idx = np.flatnonzero(bad)
        worst = idx[int(np.argmin(gap[idx]))]
        parts = sorted({PART_NAMES[k] for k in part[idx]})
        p = pts[worst]
        out.append(
            f"clearance{what} {gap[worst] * 1000:.1f} mm at {PART_NAMES[part[worst]]} "
            f"(x={p[0]:.3f}, y={p[1]:.3f}, z={p[2]:.3f}; tol {tol * 1000:.1f} mm; "
            f"penetrating parts: {', '.join(parts)})"
        )
    return out


def _config_check(
    cfg: dict[str, Any],
    elevation: ElevationMap,
    robot: RobotModel,
    infl: BruteInflation,
    tol: float,
    eps: float,
) -> tuple[Pose, list[str], dict[str, Any]]:
    pose, problems = _pose_of(cfg, robot)
    lim = robot.limits
    ev = _evaluate_pose(pose, elevation, robot, infl)
    problems += _geometry_problems(ev, tol)
    part, known, gap, pts = ev["part"], ev["known"], ev["gap"], ev["pts"]

    touching = known & (gap <= eps)
    support = {}
    for side, parts in (("left", LEFT_PARTS), ("right", RIGHT_PARTS)):
        m = known & np.isin(part, parts)
        support[side] = bool((touching & m).any())
        if not support[side]:
            if m.any():
                idx = np.flatnonzero(m)
                low = idx[int(np.argmin(gap[idx]))]
                detail = f"lowest gap {gap[low] * 1000:.1f} mm at {PART_NAMES[part[low]]}"
            else:
                detail = "no known sample on that side"
            problems.append(f"support: {side} side not touching (z > D + eps, {detail})")

    for name, val, lo, hi in (
        ("pitch", pose.pitch, lim.pitch_min, lim.pitch_max),
        ("roll", pose.roll, lim.roll_min, lim.roll_max),
    ):
        if not (lo - LIMIT_SLACK <= val <= hi + LIMIT_SLACK):
            problems.append(
                f"{name}_range: {name} {math.degrees(val):.2f} deg outside "
                f"[{math.degrees(lo):.2f}, {math.degrees(hi):.2f}] deg"
            )
    for k in FLIPPER_KEYS:
        val = getattr(pose, k)
        if not (lim.flipper_min - LIMIT_SLACK <= val <= lim.flipper_max + LIMIT_SLACK):
            problems.append(
                f"flipper_range: {k} {math.degrees(val):.2f} deg outside "
                f"[{math.degrees(lim.flipper_min):.2f}, {math.degrees(lim.flipper_max):.2f}] deg"
            )

    cog = pose.o + pose.rot @ np.asarray(robot.cog_body, dtype=np.float64)
    if touching.any():
        margin = support_margin(pts[touching, :2], cog[:2])
        if margin < -(STABILITY_TOL + 0.5 * elevation.resolution):
            problems.append(
                f"stability: centre of gravity (x={cog[0]:.3f}, y={cog[1]:.3f}) projects "
                f"{-margin * 1000:.1f} mm outside the support polygon of the touching points"
            )
    else:
        margin = -math.inf
        problems.append("stability: no touching points, no support polygon")

    clearance = float(np.nanmin(gap)) if known.any() else math.nan
    metrics = {
        "clearance": clearance,
        "stability_margin": margin,
        "support": support,
        "n_points": int(len(pts)),
    }
    return pose, problems, metrics


# ------------------------------------------------------------------------------------------
# sweep between configurations


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _sweep_problems(
    a: Pose,
    b: Pose,
    elevation: ElevationMap,
    robot: RobotModel,
    infl: BruteInflation,
    tol: float,
    eps: float,
    max_angle: float,
    max_move: float,
) -> list[str]:
    dyaw = _wrap(b.yaw - a.yaw)
    dang = [dyaw] + [getattr(b, k) - getattr(a, k) for k in ANGLE_KEYS[1:]]
    ska, skb = skeleton(a, robot), skeleton(b, robot)
    move = max(
        float(np.linalg.norm(b.o - a.o)), *(float(np.linalg.norm(skb[k] - ska[k])) for k in ska)
    )
    n = max(1, int(math.ceil(max(max(abs(x) for x in dang) / max_angle, move / max_move) - 1e-12)))
    worst: tuple[float, str] | None = None
    for i in range(1, n):
        t = i / n
        p = Pose(
            o=a.o + t * (b.o - a.o),
            yaw=a.yaw + t * dyaw,
            **{k: getattr(a, k) + t * (getattr(b, k) - getattr(a, k)) for k in ANGLE_KEYS[1:]},
        )
        ev = _evaluate_pose(p, elevation, robot, infl)
        probs = _geometry_problems(ev, tol, what=f" at t={t:.3f}")
        if probs:
            g = float(np.nanmin(ev["gap"])) if ev["known"].any() else -math.inf
            if worst is None or g < worst[0]:
                worst = (g, "; ".join(probs))
    return [] if worst is None else [f"sweep: interpolated pose fails: {worst[1]}"]


# ------------------------------------------------------------------------------------------
# public API


def configuration_metrics(
    cfg: dict[str, Any],
    elevation: ElevationMap,
    robot: RobotModel,
    *,
    tol: float = 0.002,
    eps: float = 0.005,
    inflation: BruteInflation | None = None,
) -> dict[str, Any]:
    """This validator's own clearance (m), stability_margin (m, signed), support {left, right}
    and problems for one plan configuration (to compare with the metrics a plan records)."""
    infl = inflation or BruteInflation(elevation, robot.geometry.wheel_radius)
    _, problems, metrics = _config_check(cfg, elevation, robot, infl, tol, eps)
    return {**metrics, "problems": problems}


def validate_plan(
    plan: dict[str, Any],
    elevation: ElevationMap,
    robot: RobotModel,
    *,
    tol: float = 0.002,
    eps: float = 0.005,
    max_flipper_step: float = 0.6,
    max_pitch_step: float = math.radians(15.0),
    max_roll_step: float = math.radians(10.0),
    max_height_step: float = 0.03,
    check_sweep: bool = False,
    sweep_angle: float = math.radians(1.0),
    sweep_move: float = 0.003,
    inflation: BruteInflation | None = None,
) -> list[str]:
    """Every problem of ``plan`` (a plan JSON dict) on the RAW map ``elevation``; [] = valid."""
    configs = plan.get("configurations") if isinstance(plan, dict) else None
    if not isinstance(configs, list) or not configs:
        return ["plan: no configurations"]
    infl = inflation or BruteInflation(elevation, robot.geometry.wheel_radius)
    problems: list[str] = []
    prev: Pose | None = None
    prev_i = -1
    for i, cfg in enumerate(configs):
        try:
            pose, probs, _ = _config_check(cfg, elevation, robot, infl, tol, eps)
        except (KeyError, TypeError, ValueError) as exc:
            problems.append(f"config {i}: malformed configuration ({type(exc).__name__}: {exc})")
            prev = None
            continue
        problems += [f"config {i}: {p}" for p in probs]
        if prev is not None:
            steps = (
                ("step_pitch", abs(pose.pitch - prev.pitch), max_pitch_step, "deg"),
                ("step_roll", abs(pose.roll - prev.roll), max_roll_step, "deg"),
                ("step_height", abs(pose.o[2] - prev.o[2]), max_height_step, "mm"),
            )
            for check, val, bound, unit in steps:
                if val > bound + LIMIT_SLACK:
                    f = math.degrees if unit == "deg" else (lambda v: v * 1000.0)
                    problems.append(
                        f"config {i}: {check} {f(val):.2f} {unit} from config {prev_i} "
                        f"(max {f(bound):.2f} {unit})"
                    )
            for k in FLIPPER_KEYS:
                dv = abs(getattr(pose, k) - getattr(prev, k))
                if dv > max_flipper_step + LIMIT_SLACK:
                    problems.append(
                        f"config {i}: step_flipper {k} changes {dv:.3f} rad from config {prev_i} "
                        f"(max {max_flipper_step:.3f} rad)"
                    )
            if check_sweep:
                problems += [
                    f"config {i}: {p} (between config {prev_i} and {i})"
                    for p in _sweep_problems(
                        prev, pose, elevation, robot, infl, tol, eps, sweep_angle, sweep_move
                    )
                ]
        prev, prev_i = pose, i
    return problems
