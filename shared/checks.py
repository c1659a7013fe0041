"""The planner's checks on configurations and transitions (METHOD section 5, "The checks").

Everything is vectorised over configurations ``q`` (N, NQ) and works on the inflated map.
A failed check is reported by name (METHOD section 8); ``CHECKS`` is also the order in which
they are applied, so the index of the first failure says how far a candidate got.

The body is evaluated part by part, exactly over nearest-cell terrain: each track and flipper
is a segment (``shared.contact.segment_gaps``: the minimum of z - D over the whole segment),
the belly is a set of segments parallel to the tracks at most one cell apart. A part is
touching where some point is within ``eps`` above D; the touching stretches' ends make the
support polygon, whose exact margin (convex hull) decides static stability.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from shared.contact import (
    Grid,
    SegmentGaps,
    cost_terms,
    segment_gaps,
    segments_clear,
    sweep_verdicts,
)
from shared.kinematics import (
    FLIPPERS,
    OX,
    OZ,
    PITCH,
    ROLL,
    YAW,
    Skeleton,
    rotation_rows,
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


@dataclass(frozen=True)
class PartEval:
    """One body part of U configurations: clearance (U,), failed check (U,), touching (U,),
    support function of its touching points over the checker's directions (U, K; -inf when
    none; (U, 0) where it was not asked for), and the touching points themselves (U, P, 2)
    with their mask (U, P)."""

    clearance: FloatArray
    fail: NDArray[np.int16]
    touch: NDArray[np.bool_]
    support: FloatArray
    touch_xy: FloatArray
    touch_mask: NDArray[np.bool_]

    def subset(self, sel: NDArray[np.bool_] | NDArray[np.intp]) -> PartEval:
        return PartEval(
            self.clearance[sel],
            self.fail[sel],
            self.touch[sel],
            self.support[sel],
            self.touch_xy[sel],
            self.touch_mask[sel],
        )


class Checker:
    """Checks configurations against one inflated map and one robot."""

    def __init__(self, grid: Grid, robot: RobotModel, cfg: PlannerConfig) -> None:
        self.grid = grid
        self.robot = robot
        self.cfg = cfg
        g = robot.geometry
        n_lines = max(2, int(math.ceil(g.track_separation / grid.resolution)) + 1)
        self.belly_b = np.linspace(0.0, 1.0, n_lines)[1:-1]  # across, left -> right
        ang = np.linspace(0.0, 2 * np.pi, cfg.stability_directions, endpoint=False)
        self.dirs = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (K, 2)
        self._codes = np.array(
            [CODE["clearance"], CODE["unknown_cell"], CODE["outside_map"]], np.int16
        )
        self.cost_t = np.linspace(0.0, 1.0, cfg.cost_points)

    # ----------------------------------------------------------------------------------------
    def part(self, a: FloatArray, b: FloatArray, group: int = 1) -> PartEval:
        """Segments a -> b (U * group, 3), ``group`` consecutive segments forming one part."""
        return self._part_eval(segment_gaps(self.grid, a, b, self.cfg.eps), group)

    def parts_of(
        self, segments: list[tuple[FloatArray, FloatArray, int]], support: bool = True
    ) -> list[PartEval]:
        """``part`` of each (a, b, group) of ``segments``, the segments of all evaluated in
        one ``segment_gaps`` call (each segment's result is its own: the same as apart) and
        reduced to parts in one compiled loop (``shared.parts_kernels.parts_kernel``: what
        ``_part_eval`` gives, to the bit but for the sign of a zero clearance); without
        ``support``, the parts' support functions are left out ((U, 0))."""
        from shared.parts_kernels import parts_kernel

        pts_a = [np.asarray(s[0], np.float64).reshape(-1, 3) for s in segments]
        pts_b = [np.asarray(s[1], np.float64).reshape(-1, 3) for s in segments]
        sg = segment_gaps(self.grid, np.concatenate(pts_a), np.concatenate(pts_b), self.cfg.eps)
        sizes = [p.shape[0] for p in pts_a]
        groups = [int(s[2]) for s in segments]
        rows = [n // g for n, g in zip(sizes, groups, strict=True)]
        seg_start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.intp)
        row_start = np.concatenate([[0], np.cumsum(rows)]).astype(np.intp)
        n_rows = int(row_start[-1])
        clear = np.empty(n_rows)
        fail = np.empty(n_rows, np.int16)
        touching = np.empty(n_rows, bool)
        sup = np.empty((n_rows, self.dirs.shape[0]) if support else (1, self.dirs.shape[0]))
        parts_kernel(
            sg.min_gap,
            sg.unknown,
            sg.outside,
            sg.touch_xy,
            sg.touch,
            seg_start,
            np.asarray(groups, np.intp),
            row_start,
            np.full(len(segments), support),
            float(self.cfg.tol),
            self._codes,
            self.dirs,
            clear,
            fail,
            touching,
            sup,
        )
        out = []
        for p, (u, g) in enumerate(zip(rows, groups, strict=True)):
            r, s = slice(row_start[p], row_start[p + 1]), slice(seg_start[p], seg_start[p + 1])
            out.append(
                PartEval(
                    clear[r],
                    fail[r],
                    touching[r],
                    sup[r] if support else np.zeros((u, 0)),
                    sg.touch_xy[s].reshape(u, 2 * g, 2),
                    sg.touch[s].reshape(u, 2 * g),
                )
            )
        return out

    def _part_eval(self, sg: SegmentGaps, group: int, support: bool = True) -> PartEval:
        """The part of U configurations from its segments' gaps (U * group segments)."""
        u = sg.min_gap.shape[0] // group
        xy = sg.touch_xy.reshape(u, -1, 2)
        mask = sg.touch.reshape(u, -1)
        if group == 1:  # one segment per part: its own values
            clear, unknown, outside = sg.min_gap, sg.unknown, sg.outside
            touch = sg.touch[:, 0] | sg.touch[:, 1]
        else:
            clear = sg.min_gap.reshape(u, group).min(axis=1)
            unknown = np.asarray(sg.unknown.reshape(u, group).any(axis=1))
            outside = np.asarray(sg.outside.reshape(u, group).any(axis=1))
            touch = np.asarray(mask.any(axis=1))
        fail = np.zeros(u, np.int16)
        fail = np.where(clear < -self.cfg.tol, CODE["clearance"], fail)
        fail = np.where(unknown, CODE["unknown_cell"], fail)
        fail = np.where(outside, CODE["outside_map"], fail)
        return PartEval(
            clear,
            fail.astype(np.int16),
            np.asarray(touch),
            self._support(xy, mask) if support else np.zeros((u, 0)),
            xy,
            mask,
        )

    def _support(self, xy: FloatArray, mask: NDArray[np.bool_]) -> FloatArray:
        """Support function (U, K) of the touching points only; -inf where none touch."""
        from shared.stability_kernels import group_max_kernel

        out = np.full((xy.shape[0], self.dirs.shape[0]), -np.inf)
        iu, ip = np.nonzero(mask)
        if iu.size:
            proj = np.ascontiguousarray(_project(xy[iu, ip], self.dirs))
            group_max_kernel(proj, iu.astype(np.intp), out)
        return out

    def _support_numpy(self, xy: FloatArray, mask: NDArray[np.bool_]) -> FloatArray:
        """``_support`` with numpy's reduceat: the reference the tests compare against."""
        out = np.full((xy.shape[0], self.dirs.shape[0]), -np.inf)
        iu, ip = np.nonzero(mask)
        if iu.size:
            proj = _project(xy[iu, ip], self.dirs)
            starts = np.flatnonzero(np.r_[True, iu[1:] != iu[:-1]])
            out[iu[starts]] = np.maximum.reduceat(proj, starts, axis=0)
        return out

    def base_parts(self, sk: Skeleton) -> tuple[PartEval, PartEval, PartEval]:
        """Left track, right track and belly (flipper angles unused)."""
        left, right, belly = self.parts_of(self.base_segments(sk))
        return left, right, belly

    def base_segments(self, sk: Skeleton) -> list[tuple[FloatArray, FloatArray, int]]:
        """The (a, b, group) segments of the left track, the right track and the belly."""
        bb = self.belly_b[None, :, None]
        a = (sk.l2[:, None, :] + bb * (sk.r2 - sk.l2)[:, None, :]).reshape(-1, 3)
        b = (sk.l1[:, None, :] + bb * (sk.r1 - sk.l1)[:, None, :]).reshape(-1, 3)
        return [(sk.l2, sk.l1, 1), (sk.r2, sk.r1, 1), (a, b, self.belly_b.size)]

    def flipper_part(self, sk: Skeleton, which: int, angle: FloatArray) -> PartEval:
        """Flipper ``which`` (0 alpha_l, 1 alpha_r, 2 beta_l, 3 beta_r) at ``angle`` (U,)."""
        return self.part(*self.flipper_segment(sk, which, angle))

    def flipper_segment(
        self,
        sk: Skeleton,
        which: int,
        angle: FloatArray,
        rows: NDArray[np.intp] | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Pivot and tip (U, 3) of flipper ``which`` at ``angle`` (U,); with ``rows`` (U,),
        of the skeleton's configurations ``rows`` (what ``sk.take(rows)`` would give, the
        points it needs alone taken)."""
        g = self.robot.geometry
        c, s_ = np.cos(angle)[:, None], np.sin(angle)[:, None]
        piv = (sk.l1, sk.r1, sk.l2, sk.r2)[which]
        xb, zb = sk.x_b, sk.z_b
        if rows is not None:
            piv, xb, zb = piv[rows], xb[rows], zb[rows]
        if which < 2:
            tip = piv + g.front_flipper_length * (c * xb + s_ * zb)
        else:
            tip = piv + g.rear_flipper_length * (-c * xb + s_ * zb)
        return piv, tip

    def parts(self, q: FloatArray, support: bool = True) -> list[PartEval]:
        """All seven parts of configurations q: left, right track, belly, then the flippers
        alpha_l, alpha_r, beta_l, beta_r (without their support functions unless
        ``support``: the stability margins use the touching points themselves)."""
        sk = skeleton(q, self.robot)
        segs = self.base_segments(sk)
        for j, col in enumerate(FLIPPERS):
            piv, tip = self.flipper_segment(sk, j, q[:, col])
            segs.append((piv, tip, 1))
        return self.parts_of(segs, support)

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

    def clearance_only(self, q: FloatArray) -> tuple[FloatArray, NDArray[np.int16]]:
        """Minimum z - D over the body, and the failed check (outside / unknown / clearance)."""
        out_c = np.empty(q.shape[0])
        out_f = np.zeros(q.shape[0], np.int16)
        for a in range(0, q.shape[0], _CHUNK):
            sl = slice(a, a + _CHUNK)
            ps = self.parts(q[sl], support=False)
            out_c[sl] = np.min([p.clearance for p in ps], axis=0)
            out_f[sl] = first_failure([p.fail for p in ps])
        return out_c, out_f

    def assess(self, q: FloatArray) -> Assessment:
        """Every per-configuration check, with clearance, support, exact stability and cost."""
        n = q.shape[0]
        fail = np.zeros(n, np.int16)
        clear = np.empty(n)
        sup_l = np.zeros(n, bool)
        sup_r = np.zeros(n, bool)
        margin = np.empty(n)
        for a in range(0, n, _CHUNK):
            sl = slice(a, a + _CHUNK)
            ps = self.parts(q[sl], support=False)
            left, right, _, lf, rf, lr, rr = ps
            f = first_failure([p.fail for p in ps])
            sl_ = left.touch | lf.touch | lr.touch
            sr_ = right.touch | rf.touch | rr.touch
            m = margins_from_parts(ps, cog_xy(self, q[sl]))
            f = np.where((f == 0) & ~(sl_ & sr_), CODE["support"], f)
            f = np.where((f == 0) & (m < self.cfg.min_stability_margin), CODE["stability"], f)
            fail[sl] = f
            clear[sl] = np.min([p.clearance for p in ps], axis=0)
            sup_l[sl], sup_r[sl], margin[sl] = sl_, sr_, m
        rng = self.ranges(q)
        fail = np.where(rng != 0, rng, fail).astype(np.int16)
        return Assessment(fail, clear, sup_l, sup_r, margin, self.cost(q))

    def cost(self, q: FloatArray, x_b: FloatArray | None = None) -> FloatArray:
        """Sum over points of the base's middle line of (D - z)^2 (METHOD 5, step 4);
        ``x_b``: the configurations' body x axes (N, 3), when known (their skeleton's)."""
        if x_b is None:
            x_b = rotation_rows(q[:, YAW], q[:, PITCH], q[:, ROLL])[:, :, 0]
        c = self.cost_t * self.robot.geometry.base_length
        return np.asarray(np.nansum(cost_terms(self.grid, q[:, OX : OZ + 1], x_b, c), axis=1))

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

    def _sweep_samples(self, qa: FloatArray, qb: FloatArray) -> tuple[NDArray[np.intp], FloatArray]:
        """The interior samples (S, NQ) of the linear sweeps qa -> qb and their transition."""
        counts = self.sweep_counts(qa, qb)
        owner = np.repeat(np.arange(qa.shape[0]), counts - 1)
        starts = np.cumsum(counts - 1) - (counts - 1)
        k = np.arange(owner.size) - starts[owner] + 1
        t = (k / counts[owner])[:, None]
        return owner, qa[owner] + t * (qb[owner] - qa[owner])

    def body_segments(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The segments a -> b (N * S, 3) of every part of configurations q (N, NQ), as
        ``parts`` evaluates them, S per configuration: left and right track, the belly's
        lines, then the flippers alpha_l, alpha_r, beta_l, beta_r. A compiled loop
        (``shared.body_kernels``) on numpy's rotations and flipper cosines and sines: the
        segments of ``body_segments_numpy`` to the bit."""
        from shared.body_kernels import body_segments_kernel

        q = np.asarray(q, np.float64).reshape(-1, q.shape[-1])
        g = self.robot.geometry
        rot = np.ascontiguousarray(rotation_rows(q[:, YAW], q[:, PITCH], q[:, ROLL]))
        fl = q[:, list(FLIPPERS)]
        per = 2 + self.belly_b.size + 4
        a = np.empty((q.shape[0] * per, 3))
        b = np.empty((q.shape[0] * per, 3))
        body_segments_kernel(
            np.ascontiguousarray(q[:, OX : OZ + 1]),
            rot,
            np.ascontiguousarray(np.cos(fl)),
            np.ascontiguousarray(np.sin(fl)),
            0.5 * g.track_separation,
            g.base_length,
            g.front_flipper_length,
            g.rear_flipper_length,
            np.ascontiguousarray(self.belly_b, np.float64),
            a,
            b,
        )
        return a, b

    def body_segments_numpy(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``body_segments`` with numpy (``skeleton`` and ``flipper_segment``): the reference
        the tests compare against."""
        sk = skeleton(q, self.robot)
        bb = self.belly_b[None, :, None]
        starts = [sk.l2[:, None], sk.r2[:, None], sk.l2[:, None, :] + bb * (sk.r2 - sk.l2)[:, None]]
        ends = [sk.l1[:, None], sk.r1[:, None], sk.l1[:, None, :] + bb * (sk.r1 - sk.l1)[:, None]]
        for which, col in enumerate(FLIPPERS):
            piv, tip = self.flipper_segment(sk, which, q[:, col])
            starts.append(piv[:, None])
            ends.append(tip[:, None])
        a = np.concatenate(starts, axis=1).reshape(-1, 3)
        b = np.concatenate(ends, axis=1).reshape(-1, 3)
        return a, b

    def _sample_segments(
        self, qi: FloatArray
    ) -> tuple[FloatArray, FloatArray, int, NDArray[np.intp], NDArray[np.intp]]:
        """Sweep samples qi (S, NQ), S > 0, as segments: a, b (S * per, 3;
        ``body_segments``), ``per``, and each distinct base pose's first sample with each
        sample's distinct base (``unique_rows`` of the samples' pose: the same pose has the
        same tracks and belly, to the bit)."""
        a, b = self.body_segments(qi)
        first, inv = unique_rows(qi[:, : ROLL + 1])
        return a, b, a.shape[0] // qi.shape[0], first, inv

    def sweep_ok(self, qa: FloatArray, qb: FloatArray) -> NDArray[np.bool_]:
        """``sweep``'s ok (N,) alone, sooner: a sample fails when a part fails clearance,
        meets an unknown cell or leaves the map, so every segment of every sample must be
        clear (``shared.contact.segments_clear``'s verdict, which need not traverse most of
        them). ``shared.contact.sweep_verdicts`` checks the tracks and belly of each distinct
        base pose once (transitions from one parent to one pose with other flippers share
        them), the flippers of every sample, and stops at a transition's first blocked
        segment. ``sweep_ok_segments`` is the reference."""
        owner, qi = self._sweep_samples(qa, qb)
        if owner.size == 0:
            return np.ones(qa.shape[0], bool)
        a, b, per, first, inv = self._sample_segments(qi)
        n_base = per - len(FLIPPERS)
        return sweep_verdicts(
            self.grid, a, b, per, n_base, owner, first[inv], qa.shape[0], self.cfg.eps, self.cfg.tol
        )

    def sweep_ok_segments(self, qa: FloatArray, qb: FloatArray) -> NDArray[np.bool_]:
        """``sweep_ok`` by ``segments_clear`` over every distinct base's and every sample's
        flipper segments at once: the reference the tests compare with."""
        owner, qi = self._sweep_samples(qa, qb)
        if owner.size == 0:
            return np.ones(qa.shape[0], bool)
        a, b, per, first, inv = self._sample_segments(qi)
        s_n, n_base = owner.size, per - len(FLIPPERS)
        base_rows = (first[:, None] * per + np.arange(n_base)[None, :]).ravel()
        flip_rows = (np.arange(s_n)[:, None] * per + np.arange(n_base, per)[None, :]).ravel()
        rows = np.concatenate([base_rows, flip_rows])
        seg_ok = segments_clear(self.grid, a[rows], b[rows], self.cfg.eps, self.cfg.tol)
        base_ok = np.asarray(seg_ok[: base_rows.size].reshape(first.size, n_base).all(axis=1))
        flip_ok = np.asarray(seg_ok[base_rows.size :].reshape(s_n, len(FLIPPERS)).all(axis=1))
        sample_ok = base_ok[inv] & flip_ok
        bad = np.zeros(qa.shape[0], bool)
        np.logical_or.at(bad, owner, ~sample_ok)
        return ~bad

    def sweep(self, qa: FloatArray, qb: FloatArray) -> tuple[NDArray[np.bool_], FloatArray]:
        """Whether the body, interpolated linearly from qa to qb, stays out of the terrain.

        Returns (ok (N,), minimum clearance over the interior samples (N,)).
        """
        owner, qi = self._sweep_samples(qa, qb)
        if owner.size == 0:
            return np.ones(qa.shape[0], bool), np.full(qa.shape[0], np.inf)
        clear, fail = self.clearance_only(qi)
        worst = np.full(qa.shape[0], np.inf)
        np.minimum.at(worst, owner, clear)
        bad = np.zeros(qa.shape[0], bool)
        np.logical_or.at(bad, owner, fail != 0)
        return ~bad, worst


# ------------------------------------------------------------------------------------------------


def _project(pts: FloatArray, dirs: FloatArray) -> FloatArray:
    """Points (M, 2) projected on directions (K, 2): (M, K), each x cos + y sin in that order
    (a matmul would fuse the multiply-add in some entries and not others)."""
    return np.asarray(pts[:, 0:1] * dirs[:, 0] + pts[:, 1:2] * dirs[:, 1])


def unique_rows(key: FloatArray) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """What ``np.unique(key, axis=0, return_index=True, return_inverse=True)`` gives for rows
    (N, C): the index of each distinct row's first occurrence, the distinct rows in
    lexicographic order (first column first), and each row's distinct row (N,). A stable
    lexsort instead of numpy's sort of the rows as records, several times faster; rows with
    NaN go to np.unique itself."""
    n = key.shape[0]
    if n == 0 or not np.isfinite(key).all():
        _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
        return np.asarray(first, np.intp), np.asarray(inv, np.intp).reshape(-1)
    order = np.lexsort(key.T[::-1])
    s = key[order]
    new = np.empty(n, bool)
    new[0] = True
    new[1:] = (s[1:] != s[:-1]).any(axis=1)
    inv = np.empty(n, np.intp)
    inv[order] = np.cumsum(new) - 1
    return order[new], inv


def first_failure(fails: list[NDArray[np.int16]]) -> NDArray[np.int16]:
    """Element-wise the first non-zero failure code of the list, in list order."""
    out = np.zeros_like(fails[0])
    for f in fails:
        out = np.where(out == 0, f, out)
    return out.astype(np.int16)


def cog_xy(ck: Checker, q: FloatArray) -> FloatArray:
    """Ground projection (N, 2) of the centre of gravity."""
    rot = rotation_rows(q[:, YAW], q[:, PITCH], q[:, ROLL])
    cog = q[:, OX : OZ + 1] + np.einsum("nij,j->ni", rot, np.asarray(ck.robot.cog_body))
    return np.asarray(cog[:, :2])


def margins_from_parts(parts: list[PartEval], cog: FloatArray) -> FloatArray:
    """Exact stability margins (U,) from the touching points of all parts of U configs:
    ``exact_margin`` of each configuration, in one compiled loop
    (``shared.stability_kernels.margins_kernel``)."""
    from shared.stability_kernels import margins_kernel

    xy = np.ascontiguousarray(np.concatenate([p.touch_xy for p in parts], axis=1), np.float64)
    mask = np.ascontiguousarray(np.concatenate([p.touch_mask for p in parts], axis=1), np.bool_)
    c = np.ascontiguousarray(cog, np.float64)
    out = np.empty(c.shape[0])
    margins_kernel(xy, mask, c, out)
    return out


def margins_from_parts_numpy(parts: list[PartEval], cog: FloatArray) -> FloatArray:
    """``margins_from_parts`` one configuration at a time with ``exact_margin`` (scipy's
    ConvexHull): the reference the tests compare against."""
    xy = np.concatenate([p.touch_xy for p in parts], axis=1)
    mask = np.concatenate([p.touch_mask for p in parts], axis=1)
    return np.array([exact_margin(xy[i, mask[i]], cog[i]) for i in range(cog.shape[0])])


def exact_margins(ck: Checker, q: FloatArray) -> FloatArray:
    """Exact stability margins (N,) of configurations q (N, NQ)."""
    return margins_from_parts(ck.parts(q, support=False), cog_xy(ck, q))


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
