"""The planner's checks on configurations and transitions (METHOD section 5, "The checks").

Everything is vectorised over configurations ``q`` (N, NQ) and works on the inflated map.
A failed check is reported by name (METHOD section 8); ``CHECKS`` is also the order in which
they are applied, so the index of the first failure says how far a candidate got.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from shared.contact import Grid
from shared.kinematics import (
    BELLY,
    FLIPPERS,
    LEFT_PARTS,
    LEFT_TRACK,
    OX,
    OZ,
    PITCH,
    RIGHT_PARTS,
    RIGHT_TRACK,
    ROLL,
    YAW,
    BodySampling,
    body_points,
    rotation,
    skeleton,
)
from shared.planner_config import PlannerConfig
from shared.robot import RobotModel

FloatArray = NDArray[np.float64]

CHECKS = (
    "outside_map",
    "unknown_cell",
    "pitch_range",
    "roll_range",
    "flipper_range",
    "flipper_above_limit",
    "clearance",
    "step_pitch",
    "step_roll",
    "step_height",
    "step_flipper",
    "support",
    "stability",
    "sweep",
)
CODE = {name: i + 1 for i, name in enumerate(CHECKS)}  # 0 = passed every check
_CHUNK = 256


@dataclass(frozen=True)
class Assessment:
    """Per configuration (N,): first failed check (0 = none) and the margins."""

    fail: NDArray[np.int16]
    clearance: FloatArray
    support_left: NDArray[np.bool_]
    support_right: NDArray[np.bool_]
    stability_margin: FloatArray
    cost: FloatArray


class Checker:
    """Checks configurations against one inflated map and one robot."""

    def __init__(self, grid: Grid, robot: RobotModel, cfg: PlannerConfig) -> None:
        self.grid = grid
        self.robot = robot
        self.cfg = cfg
        h = grid.resolution
        self.sampling = BodySampling.for_spacing(robot, 0.5 * h, belly_spacing=h)
        labels = self.sampling.labels()
        self.left_mask = np.isin(labels, LEFT_PARTS)
        self.right_mask = np.isin(labels, RIGHT_PARTS)
        self.belly_mask = labels == BELLY
        self.base_mask = np.isin(labels, (LEFT_TRACK, RIGHT_TRACK, BELLY))
        ang = np.linspace(0.0, 2 * np.pi, cfg.stability_directions, endpoint=False)
        self.dirs = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (K, 2)
        self.cost_t = np.linspace(0.0, 1.0, cfg.cost_points)

    # ----------------------------------------------------------------------------------------
    def ranges(self, q: FloatArray) -> NDArray[np.int16]:
        """First failed range check (pitch, roll, flipper) per configuration, 0 if none."""
        lim = self.robot.limits
        tiny = 1e-9
        fail = np.zeros(q.shape[0], np.int16)
        fl = q[:, list(FLIPPERS)]
        bad_f = ((fl < lim.flipper_min - tiny) | (fl > lim.flipper_max + tiny)).any(axis=1)
        bad_r = (q[:, ROLL] < lim.roll_min - tiny) | (q[:, ROLL] > lim.roll_max + tiny)
        bad_p = (q[:, PITCH] < lim.pitch_min - tiny) | (q[:, PITCH] > lim.pitch_max + tiny)
        for bad, name in ((bad_f, "flipper_range"), (bad_r, "roll_range"), (bad_p, "pitch_range")):
            fail = np.where(bad, CODE[name], fail).astype(np.int16)
        return fail

    def surface(self, q: FloatArray) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """Body points (N, P, 3), their z - D (N, P; NaN unknown) and inside mask (N, P)."""
        pts = body_points(skeleton(q, self.robot), self.sampling)
        inside = self.grid.inside(pts[..., 0], pts[..., 1])
        gap = pts[..., 2] - self.grid.at(pts[..., 0], pts[..., 1])
        return pts, gap, inside

    def clearance_only(self, q: FloatArray) -> tuple[FloatArray, NDArray[np.int16]]:
        """Minimum z - D over the body, and the failed check (outside / unknown / clearance)."""
        out_c = np.empty(q.shape[0])
        out_f = np.zeros(q.shape[0], np.int16)
        for a in range(0, q.shape[0], _CHUNK):
            sl = slice(a, a + _CHUNK)
            _, gap, inside = self.surface(q[sl])
            c, f = self._clearance(gap, inside)
            out_c[sl], out_f[sl] = c, f
        return out_c, out_f

    def _clearance(
        self, gap: FloatArray, inside: NDArray[np.bool_]
    ) -> tuple[FloatArray, NDArray[np.int16]]:
        clear = np.where(np.isnan(gap), np.inf, gap).min(axis=1)
        fail = np.zeros(gap.shape[0], np.int16)
        fail = np.where(clear < -self.cfg.tol, CODE["clearance"], fail)
        fail = np.where(np.isnan(gap).any(axis=1), CODE["unknown_cell"], fail)
        fail = np.where(~inside.all(axis=1), CODE["outside_map"], fail)
        return clear, fail.astype(np.int16)

    def assess(self, q: FloatArray) -> Assessment:
        """Every per-configuration check, with clearance, support, stability and cost."""
        n = q.shape[0]
        fail = np.zeros(n, np.int16)
        clear = np.empty(n)
        sup_l = np.zeros(n, bool)
        sup_r = np.zeros(n, bool)
        margin = np.empty(n)
        for a in range(0, n, _CHUNK):
            sl = slice(a, a + _CHUNK)
            qq = q[sl]
            pts, gap, inside = self.surface(qq)
            c, f = self._clearance(gap, inside)
            touch = np.where(np.isnan(gap), False, gap <= self.cfg.eps)
            sl_ = touch[:, self.left_mask].any(axis=1)
            sr_ = touch[:, self.right_mask].any(axis=1)
            cxy = cog_xy(self, qq)
            m = np.array([exact_margin(pts[i, touch[i], :2], cxy[i]) for i in range(qq.shape[0])])
            f = np.where((f == 0) & ~(sl_ & sr_), CODE["support"], f)
            f = np.where((f == 0) & (m < self.cfg.min_stability_margin), CODE["stability"], f)
            fail[sl], clear[sl], sup_l[sl], sup_r[sl], margin[sl] = f, c, sl_, sr_, m
        rng = self.ranges(q)
        fail = np.where(rng != 0, rng, fail).astype(np.int16)
        return Assessment(fail, clear, sup_l, sup_r, margin, self.cost(q))

    def cost(self, q: FloatArray) -> FloatArray:
        """Sum over points of the base's middle line of (D - z)^2 (METHOD 5, step 4)."""
        rot = rotation(q[:, YAW], q[:, PITCH], q[:, ROLL])
        o = q[:, OX : OZ + 1]
        line = (
            o[:, None, :]
            + (self.cost_t[None, :, None] * self.robot.geometry.base_length) * (rot[:, None, :, 0])
        )
        d = self.grid.at(line[..., 0], line[..., 1])
        return np.asarray(np.nansum((d - line[..., 2]) ** 2, axis=1))

    # ----------------------------------------------------------------------------------------
    def transition(self, qa: FloatArray, qb: FloatArray) -> NDArray[np.int16]:
        """Per-step bounds between consecutive configurations (N, NQ) -> first failure."""
        cfg = self.cfg
        tiny = 1e-9
        fail = np.zeros(qa.shape[0], np.int16)
        dfl = np.abs(qb[:, list(FLIPPERS)] - qa[:, list(FLIPPERS)]).max(axis=1)
        checks = (
            (dfl > cfg.max_step_flipper(self.robot.limits.flipper_rate) + tiny, "step_flipper"),
            (np.abs(qb[:, OZ] - qa[:, OZ]) > cfg.max_step_height + tiny, "step_height"),
            (np.abs(qb[:, ROLL] - qa[:, ROLL]) > cfg.max_step_roll + tiny, "step_roll"),
            (np.abs(qb[:, PITCH] - qa[:, PITCH]) > cfg.max_step_pitch + tiny, "step_pitch"),
        )
        for bad, name in checks:
            fail = np.where(bad, CODE[name], fail).astype(np.int16)
        return fail

    def sweep_counts(self, qa: FloatArray, qb: FloatArray) -> NDArray[np.intp]:
        """Interpolation intervals per transition: <= sweep_angle and <= sweep_distance."""
        cfg = self.cfg
        dang = np.abs(qb[:, YAW:] - qa[:, YAW:]).max(axis=1)
        dpos = np.linalg.norm(qb[:, OX : OZ + 1] - qa[:, OX : OZ + 1], axis=1)
        n = np.maximum(np.ceil(dang / cfg.sweep_angle), np.ceil(dpos / cfg.sweep_distance))
        return np.maximum(n, 1).astype(np.intp)

    def sweep(self, qa: FloatArray, qb: FloatArray) -> tuple[NDArray[np.bool_], FloatArray]:
        """Whether the body, interpolated linearly from qa to qb, stays out of the terrain.

        Returns (ok (N,), minimum clearance over the interior samples (N,)).
        """
        counts = self.sweep_counts(qa, qb)
        owner = np.repeat(np.arange(qa.shape[0]), counts - 1)
        if owner.size == 0:
            return np.ones(qa.shape[0], bool), np.full(qa.shape[0], np.inf)
        starts = np.cumsum(counts - 1) - (counts - 1)
        k = np.arange(owner.size) - starts[owner] + 1
        t = (k / counts[owner])[:, None]
        qi = qa[owner] + t * (qb[owner] - qa[owner])
        clear, fail = self.clearance_only(qi)
        worst = np.full(qa.shape[0], np.inf)
        np.minimum.at(worst, owner, clear)
        bad = np.zeros(qa.shape[0], bool)
        np.logical_or.at(bad, owner, fail != 0)
        return ~bad, worst


# ------------------------------------------------------------------------------------------------
# Factored evaluation for the search: the base once per pose, each flipper once per
# (pose, angle); a child's checks are then a combination of gathers. ``Checker.assess`` is
# the reference it must agree with (tests compare them).


@dataclass(frozen=True)
class PartEval:
    """Per evaluated part (U,): clearance, failure, touching, support function (U, K)."""

    clearance: FloatArray
    fail: NDArray[np.int16]
    touch: NDArray[np.bool_]
    support: FloatArray


def _part_eval(ck: Checker, pts: FloatArray) -> PartEval:
    inside = ck.grid.inside(pts[..., 0], pts[..., 1])
    gap = pts[..., 2] - ck.grid.at(pts[..., 0], pts[..., 1])
    clear, fail = ck._clearance(gap, inside)
    touch = np.where(np.isnan(gap), False, gap <= ck.cfg.eps)
    proj = np.where(touch[..., None], pts[..., :2] @ ck.dirs.T, -np.inf)
    return PartEval(clear, fail, np.asarray(touch.any(axis=1)), proj.max(axis=1))


def evaluate_base(ck: Checker, q: FloatArray) -> tuple[PartEval, PartEval, PartEval]:
    """Left track, right track and belly of poses q (M, NQ) (flipper angles unused)."""
    sk = skeleton(q, ck.robot)
    t = ck.sampling.seg_t[None, :, None]
    left = sk.l2[:, None, :] + t * (sk.l1 - sk.l2)[:, None, :]
    right = sk.r2[:, None, :] + t * (sk.r1 - sk.r2)[:, None, :]
    a = ck.sampling.belly_a[None, :, None]
    b = ck.sampling.belly_b[None, :, None]
    lb = sk.l2[:, None, :] + a * (sk.l1 - sk.l2)[:, None, :]
    rb = sk.r2[:, None, :] + a * (sk.r1 - sk.r2)[:, None, :]
    return _part_eval(ck, left), _part_eval(ck, right), _part_eval(ck, lb + b * (rb - lb))


def evaluate_flipper(ck: Checker, q: FloatArray, which: int, angle: FloatArray) -> PartEval:
    """Flipper ``which`` (0 alpha_l, 1 alpha_r, 2 beta_l, 3 beta_r) of poses q at ``angle``."""
    g = ck.robot.geometry
    sk = skeleton(q, ck.robot)
    c, s_ = np.cos(angle)[:, None], np.sin(angle)[:, None]
    if which < 2:
        piv = sk.l1 if which == 0 else sk.r1
        tip_dir = c * sk.x_b + s_ * sk.z_b
        length = g.front_flipper_length
    else:
        piv = sk.l2 if which == 2 else sk.r2
        tip_dir = -c * sk.x_b + s_ * sk.z_b
        length = g.rear_flipper_length
    pts = piv[:, None, :] + (ck.sampling.seg_t[None, :, None] * length) * tip_dir[:, None, :]
    return _part_eval(ck, pts)


def cog_xy(ck: Checker, q: FloatArray) -> FloatArray:
    rot = rotation(q[:, YAW], q[:, PITCH], q[:, ROLL])
    cog = q[:, OX : OZ + 1] + np.einsum("nij,j->ni", rot, np.asarray(ck.robot.cog_body))
    return np.asarray(cog[:, :2])


def exact_margin(points_xy: FloatArray, c: FloatArray) -> float:
    """Signed distance of ``c`` (2,) inside the convex hull of ``points_xy`` (P, 2): positive
    inside (distance to the nearest edge), negative outside (minus the distance to the hull);
    -inf with no points. Degenerate hulls (a point, a segment) give minus the distance."""
    from scipy.spatial import ConvexHull, QhullError

    pts = np.unique(np.round(points_xy, 6), axis=0)
    if pts.shape[0] == 0:
        return -math.inf
    try:
        hull = ConvexHull(pts)
    except (QhullError, ValueError):
        return -_distance_to_segments(pts[:, None, :], pts[None, :, :], c)
    eq = hull.equations  # n . x + d <= 0 inside, n unit
    signed = eq[:, :2] @ c + eq[:, 2]
    if np.all(signed <= 0):
        return float(-signed.max())
    v = pts[hull.vertices]
    return -_distance_to_segments(v, np.roll(v, -1, axis=0), c)


def _distance_to_segments(a: FloatArray, b: FloatArray, c: FloatArray) -> float:
    a, b = np.broadcast_arrays(a, b)
    ab = b - a
    den = np.maximum((ab * ab).sum(-1), 1e-18)
    t = np.clip(((c - a) * ab).sum(-1) / den, 0.0, 1.0)
    return float(np.linalg.norm(a + t[..., None] * ab - c, axis=-1).min())


def exact_margins(ck: Checker, q: FloatArray) -> FloatArray:
    """Exact stability margins (N,) of configurations q (N, NQ)."""
    pts, gap, _ = ck.surface(q)
    touch = np.where(np.isnan(gap), False, gap <= ck.cfg.eps)
    cxy = cog_xy(ck, q)
    return np.array([exact_margin(pts[i, touch[i], :2], cxy[i]) for i in range(q.shape[0])])
