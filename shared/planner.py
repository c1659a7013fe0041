"""Path search over full configurations (METHOD sections 4 and 5).

The paper's greedy step-by-step search, made complete enough to cross its own step: per step
the reference side's S2 advances by ``step`` along the heading; pose candidates (height,
pitch from contact and near the previous pitches, roll from contact) are generated once for
the whole beam; flippers follow their first contact as fast as the flipper rate allows, or
are held where they are; every candidate passes every check (``shared.checks``) before it may
enter a beam of the best partial paths, at most one per (height, pitch, roll sign) bucket.
The search refuses, with the place and the check, only when no partial path can be extended.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from shared.checks import (
    CHECKS,
    CODE,
    Assessment,
    Checker,
    PartEval,
    cog_xy,
    first_failure,
    margins_from_parts,
    unique_rows,
)
from shared.contact import (
    Grid,
    roll_first_contact,
    segment_gaps,
    tilted_first_contact,
    vertical_first_contact,
)
from shared.elevation import ElevationMap
from shared.kinematics import (
    ALPHA_L,
    ALPHA_R,
    BETA_L,
    BETA_R,
    FLIPPERS,
    NQ,
    OX,
    OY,
    OZ,
    PITCH,
    ROLL,
    YAW,
    Skeleton,
    origin_from_reference,
    skeleton,
)
from shared.planner_config import PlannerConfig
from shared.robot import RobotModel

log = logging.getLogger(__name__)
_PITCH_QUANTUM = math.radians(0.5)  # pitch candidates closer than this are one
_HEIGHT_QUANTUM = 0.002  # m: height candidates closer than this are one
_FLIPPER_OFFSETS = tuple(math.radians(d) for d in (10.0, 20.0, -10.0, -20.0))

FloatArray = NDArray[np.float64]


class PlanInputError(ValueError):
    """Start, goal or start configuration that cannot be planned from (bad input)."""


@dataclass
class Refusal:
    """Why no valid path exists: where (arc length s and position) and the failed check."""

    s: float
    position: tuple[float, float]
    check: str
    message: str


@dataclass
class PlanResult:
    """A valid path (``configurations`` (M, NQ)) or a refusal with the partial path."""

    configurations: FloatArray
    s: FloatArray
    assessment: Assessment
    heading: float
    refusal: Refusal | None = None
    stats: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.refusal is None


@dataclass
class _Beam:
    q: FloatArray  # (B, NQ)
    parent: NDArray[np.intp]  # (B,) index into the previous beam
    cost: FloatArray  # (B,) configuration cost
    total: FloatArray  # (B,) accumulated cost


class Planner:
    """Plans over one inflated map for one robot with one configuration."""

    def __init__(self, inflated: ElevationMap, robot: RobotModel, cfg: PlannerConfig) -> None:
        self.grid = Grid(np.asarray(inflated.heights), inflated.resolution, inflated.origin)
        self.robot = robot
        self.cfg = cfg
        self.checker = Checker(self.grid, robot, cfg)
        self.eps_u = inflated.resolution
        self._width = cfg.beam_width

    # ----------------------------------------------------------------------------------------
    def plan(
        self,
        start: tuple[float, float],
        goal: tuple[float, float],
        start_configuration: FloatArray | None = None,
    ) -> PlanResult:
        """Plan from S_middle,2 at ``start`` to the goal's projection on the heading."""
        t0 = time.perf_counter()
        sx, sy = _finite_point(start, "start")
        gx, gy = _finite_point(goal, "goal")
        dist = math.hypot(gx - sx, gy - sy)
        if dist < 1e-6:
            raise PlanInputError("goal equals start: nothing to plan")
        for name, (px, py) in (("start", (sx, sy)), ("goal", (gx, gy))):
            if not bool(self.grid.inside(np.array(px), np.array(py))):
                raise PlanInputError(f"{name} ({px:.3f}, {py:.3f}) is outside the map")
        d = np.array([(gx - sx) / dist, (gy - sy) / dist])
        yaw = math.atan2(d[1], d[0])
        ctx = _Leg(np.array([sx, sy]), d, yaw, dist)
        s_values = list(np.arange(0.0, dist, self.cfg.step)) + [dist]
        if len(s_values) > 1 and s_values[-1] - s_values[-2] < 1e-9:
            s_values.pop(-2)

        first: list[_Beam] = []
        if start_configuration is not None:
            q0 = np.asarray(start_configuration, dtype=np.float64).reshape(1, NQ)
            a0 = self.checker.assess(q0)
            if a0.fail[0] != 0:
                raise PlanInputError(
                    f"start configuration fails the check {CHECKS[a0.fail[0] - 1]}"
                )
            s0 = float((q0[0, OX : OY + 1] - ctx.start) @ d)
            s_values = [s0] + [s for s in s_values if s > s0 + 1e-9]
            first.append(_Beam(q0, np.array([-1]), a0.cost, a0.cost.copy()))
        stats = {"steps": 0.0, "candidates": 0.0, "sweeps": 0.0}
        # a narrow beam first; after a refusal, the search again with each wider beam: the
        # answer is a refusal only when the widest beam has no partial path left either
        widths = [self.cfg.beam_width, *self.cfg.retry_beam_widths]
        result: PlanResult | None = None
        for width in sorted(set(widths)):
            self._width = width
            stats["beam_width"] = float(width)
            result = self._search(ctx, s_values, list(first), stats, t0)
            if result.ok or (result.refusal is not None and result.refusal.check == "time_budget"):
                break
            log.debug("beam %d refused (%s); widening", width, result.refusal)
        assert result is not None
        return result

    def _search(
        self,
        ctx: _Leg,
        s_values: list[float],
        beams: list[_Beam],
        stats: dict[str, float],
        t0: float,
    ) -> PlanResult:
        """One beam search at width ``self._width`` over the steps ``s_values``."""
        for k, s in enumerate(s_values):
            if k == 0 and beams:
                continue
            if time.perf_counter() - t0 > self.cfg.time_budget:
                return self._refuse(beams, ctx, s, "time_budget", stats, t0)
            prev = beams[-1] if beams else None
            beam, worst, _ = self._step(ctx, s, prev, stats)
            stats["steps"] += 1
            if beam is None:
                return self._refuse(beams, ctx, s, worst, stats, t0)
            beams.append(beam)
        return self._finish(beams, ctx, stats, t0)

    # ----------------------------------------------------------------------------------------
    def _step(
        self, ctx: _Leg, s: float, prev: _Beam | None, stats: dict[str, float]
    ) -> tuple[_Beam | None, str, int]:
        cand, cand_fail = self._pose_candidates(ctx, s, prev)
        worst = int(cand_fail.max()) if cand_fail.size else 0
        if cand.z.size == 0:
            return None, _name(worst or CODE["clearance"]), 0
        # the roll (the costly solve) is found lazily: candidates in the order of the cost they
        # would have unrolled, in growing batches, until the beam is full
        proxy = np.round(self.checker.cost(cand.unrolled(ctx, self.robot)), 12)
        order = np.argsort(proxy, kind="stable")
        sel = _Selection()
        n_children = 0
        # the start is the robot at rest (METHOD 5, step 1): one configuration, the cheapest
        width = self._width if prev is not None else 1
        size = 4 * self._width
        start = 0
        while start < order.size and len(sel.q) < width:
            stop = _tie_end(proxy[order], min(start + size, order.size))
            idx = order[start:stop]
            start, size = stop, 2 * size
            poses, f = self._rolled(ctx, cand.subset(idx), prev)
            worst = max(worst, int(f.max()) if f.size else 0)
            poses = poses[f == 0]
            if poses.shape[0] == 0:
                continue
            w, n = self._place(poses, prev, sel, width, stats)
            worst, n_children = max(worst, w), n_children + n
        stats["candidates"] += n_children
        if not sel.q:
            return None, _name(worst) if sel.sweep_failed == 0 else "sweep", n_children
        q = np.asarray(sel.q)
        costs = np.asarray(sel.cost)
        par = np.asarray(sel.parent, dtype=np.intp)
        tot = costs + (prev.total[par] if prev is not None else 0.0)
        return _Beam(q, par, costs, tot), "", n_children

    def _place(
        self,
        poses: FloatArray,
        prev: _Beam | None,
        sel: _Selection,
        width: int,
        stats: dict[str, float],
    ) -> tuple[int, int]:
        """Check the bases of rolled poses, place their flippers cheapest pose first and add
        the best children to ``sel``. Returns the deepest failure seen and the child count."""
        worst = 0
        sk = skeleton(poses, self.robot)  # flipper-independent parts only are used below
        base = self.checker.base_parts(sk)
        bfail = first_failure([p.fail for p in base])
        if (bfail != 0).any():
            worst = int(bfail.max())
            keep = bfail == 0
            poses = poses[keep]
            sk = sk.take(keep)
            base = (base[0].subset(keep), base[1].subset(keep), base[2].subset(keep))
        if poses.shape[0] == 0:
            return worst, 0
        # children's cost is their pose's cost and each beam bucket holds one pose: place the
        # flippers of the cheapest poses first and stop as soon as the beam is full
        pcost = self.checker.cost(poses, sk.x_b)
        order = np.lexsort((np.round(np.abs(poses[:, ROLL]), 9), np.round(pcost, 12)))
        # the cheapest pose of each bucket first, the others only if those fail
        first, _ = unique_rows(_buckets(self.cfg, poses[order]))
        lead = np.zeros(order.size, bool)
        lead[first] = True
        order = np.concatenate([order[lead], order[~lead]])
        rank = np.column_stack([np.round(pcost, 12), np.round(np.abs(poses[:, ROLL]), 9)])[order]
        n_children = 0
        size = self._width
        start = 0
        while start < order.size and len(sel.q) < width:
            stop = _tie_end(rank, min(start + size, order.size))
            idx = order[start:stop]
            start, size = stop, 2 * size
            sub = poses[idx]
            sub_base = (base[0].subset(idx), base[1].subset(idx), base[2].subset(idx))
            sub_sk = sk.take(idx)
            contacts, blocked = self._flipper_contacts(sub, sub_sk)
            # the children that failed a transition or flipper-option check already are not
            # assessed: their first failure is that one whatever the other checks say
            children, parent, pose_of, worst_early, keys = self._children(
                sub, contacts, blocked, prev
            )
            n_children += children.shape[0]
            if children.shape[0] == 0:
                worst = max(worst, worst_early)
                continue
            a, flippers = self._assess_children(
                sub, sub_sk, pcost[idx], sub_base, children, pose_of, keys
            )
            good = np.nonzero(a.fail == 0)[0]
            if good.size == 0:
                worst = max(worst, worst_early, int(a.fail.max()))
                continue
            poses_of = _PoseParts(sub_sk, sub_base, pose_of, flippers, keys[1])
            self._select(sel, children, parent, a, good, prev, stats, width, poses_of)
        return worst, n_children

    def _assess_children(
        self,
        poses: FloatArray,
        sk: Skeleton,
        pose_cost: FloatArray,
        base: tuple[PartEval, PartEval, PartEval],
        children: FloatArray,
        pose_of: NDArray[np.intp],
        keys: _FlipperKeys,
    ) -> tuple[Assessment, list[PartEval]]:
        """Every configuration check of the children (which passed their transition and
        flipper-option checks), from per-pose and per-flipper parts (``sk``: the poses'
        skeletons, of which the flipper-independent points are used; ``pose_cost``: the poses'
        ``Checker.cost``; ``keys``: the children's ``_flipper_keys``; rows that no child uses
        are evaluated too), and those flipper parts (each flipper's, of its ``keys`` rows)."""
        ck = self.checker
        # each flipper's distinct (pose, angle): their segments evaluated in one call
        segs = []
        distinct, invs = keys
        for j, rows in enumerate(distinct):
            piv, tip = ck.flipper_segment(sk, j, rows[:, 1], rows[:, 0].astype(np.intp))
            segs.append((piv, tip, 1))
        flippers = ck.parts_of(segs)
        cog_proj = cog_xy(ck, poses)[pose_of] @ ck.dirs.T  # (C, K), the children's rows
        clear, ffail, sup_l, sup_r, margin = _combine_children_parts(
            base, flippers, invs, pose_of, cog_proj
        )
        fail = ck.ranges(children)
        fail = np.where(fail == 0, ffail, fail).astype(np.int16)
        fail = np.where((fail == 0) & ~(sup_l & sup_r), CODE["support"], fail)
        fail = np.where(
            (fail == 0) & (margin < self.cfg.min_stability_margin), CODE["stability"], fail
        ).astype(np.int16)
        cost = pose_cost[pose_of]
        return Assessment(fail, clear, sup_l, sup_r, margin, cost), flippers

    def _pose_candidates(
        self, ctx: _Leg, s: float, prev: _Beam | None
    ) -> tuple[_Unrolled, NDArray[np.int16]]:
        """Unrolled pose candidates (reference side, its S2, pitch) that pass the cheap
        prefilter, and the failed checks of those that did not."""
        cfg, g, lim = self.cfg, self.robot.geometry, self.robot.limits
        parts: list[_Unrolled] = []
        fails: list[NDArray[np.int16]] = []
        left = np.array([-ctx.d[1], ctx.d[0]])
        centre = ctx.start + s * ctx.d
        ref = skeleton(prev.q, self.robot) if prev is not None else None
        prev_p = np.unique(np.round(prev.q[:, PITCH], 4)) if prev is not None else None
        near_prev = np.zeros(0)  # the pitches near the previous ones, for every height
        if prev_p is not None:
            offs = np.asarray(cfg.pitch_offsets)
            near_prev = np.concatenate(
                [
                    (prev_p[:, None] + offs[None, :]).ravel(),
                    (prev_p[:, None] - offs[None, :]).ravel(),
                ]
            )
        # each side's reference S2 and its heights, then both sides' contact pitches in one
        # call, then each side's pitch candidates, then both sides' prefilter in one call
        sides: list[tuple[int, FloatArray, float, FloatArray]] = []
        for side in (1, -1):
            ph = centre + side * 0.5 * g.track_separation * left
            d_p = float(self.grid.at(np.array(ph[0]), np.array(ph[1])))
            if not math.isfinite(d_p):
                inside = bool(self.grid.inside(np.array(ph[0]), np.array(ph[1])))
                fails.append(
                    np.array([CODE["unknown_cell" if inside else "outside_map"]], np.int16)
                )
                continue
            zs = [d_p + k * cfg.height_step for k in range(cfg.height_samples)]
            if ref is not None:
                zr = (ref.l2 if side == 1 else ref.r2)[:, 2]
                zs.extend((zr[:, None] + np.asarray(cfg.height_offsets)[None, :]).ravel())
            z = _dedup(np.asarray(zs), _HEIGHT_QUANTUM)
            z = z[z >= d_p - cfg.tol]
            if z.size:
                sides.append((side, ph, d_p, z))
        if not sides:
            return _Unrolled.join(parts), np.concatenate(fails) if fails else np.zeros(0, np.int16)
        # S2-S1 and S2-S1-S0 held straight, per side
        piv = [
            np.column_stack([np.full(z.size, ph[0]), np.full(z.size, ph[1]), z])
            for _, ph, _, z in sides
        ]
        reach = np.concatenate(
            [
                np.repeat([g.base_length, g.base_length + g.front_flipper_length], z.size)
                for *_, z in sides
            ]
        )
        g12 = vertical_first_contact(
            self.grid,
            np.concatenate([np.concatenate([p, p]) for p in piv]),
            ctx.d,
            reach,
            self.eps_u,
        )
        chosen: list[tuple[int, FloatArray, float, FloatArray, FloatArray]] = []
        at0 = 0
        for side, ph, d_p, z in sides:
            g1, g2 = g12[at0 : at0 + z.size], g12[at0 + z.size : at0 + 2 * z.size]
            at0 += 2 * z.size
            # per height: its contact pitches and those near the previous ones, deduplicated
            per_z = []
            for i in range(z.size):
                per_z.append(
                    self._pitch_candidates(float(g1[i]), float(g2[i]), z[i] <= d_p + cfg.eps)
                )
                per_z.append(near_prev)
            sizes = np.array([c.size for c in per_z]).reshape(-1, 2).sum(axis=1)
            pp_a, at = _dedup_groups(
                np.concatenate(per_z), np.repeat(np.arange(z.size), sizes), _PITCH_QUANTUM
            )
            in_range = (pp_a >= lim.pitch_min) & (pp_a <= lim.pitch_max)
            pp_a, zz_a = pp_a[in_range], z[at[in_range]]
            if pp_a.size == 0:
                fails.append(np.array([CODE["pitch_range"]], np.int16))
                continue
            chosen.append((side, ph, d_p, zz_a, pp_a))
        if chosen:
            ph_rows = np.concatenate([np.tile(ph, (zz.size, 1)) for _, ph, _, zz, _ in chosen])
            pre = self._prefilter(
                ctx,
                ph_rows,
                np.concatenate([np.full(zz.size, d_p) for _, _, d_p, zz, _ in chosen]),
                np.concatenate([zz for *_, zz, _ in chosen]),
                np.concatenate([pp for *_, pp in chosen]),
                prev,
            )
            at0 = 0
            for side, _, _, zz_a, pp_a in chosen:
                rows = slice(at0, at0 + zz_a.size)
                keep = pre[rows] == 0
                fails.append(pre[rows][~keep])
                parts.append(
                    _Unrolled(
                        np.full(int(keep.sum()), side), ph_rows[rows][keep], zz_a[keep], pp_a[keep]
                    )
                )
                at0 += zz_a.size
        fail = np.concatenate(fails) if fails else np.zeros(0, np.int16)
        return _Unrolled.join(parts), fail

    def _rolled(
        self, ctx: _Leg, cand: _Unrolled, prev: _Beam | None
    ) -> tuple[FloatArray, NDArray[np.int16]]:
        """Poses (M, NQ; flipper angles NaN) of unrolled candidates with the roll of first
        contact, and their failed check (0 = ok)."""
        if cand.z.size == 0:
            return np.full((0, NQ), np.nan), np.zeros(0, np.int16)
        q, f = self._roll(ctx, cand.side, cand.ph, cand.z, cand.pitch)
        # some parent must reach the pose within the per-step bounds (roll now known)
        if prev is not None and (f == 0).any():
            ok = np.nonzero(f == 0)[0]
            cfg = self.cfg
            reach = (
                (np.abs(q[ok, None, PITCH] - prev.q[None, :, PITCH]) <= cfg.max_step_pitch + 1e-9)
                & (np.abs(q[ok, None, ROLL] - prev.q[None, :, ROLL]) <= cfg.max_step_roll + 1e-9)
                & (np.abs(q[ok, None, OZ] - prev.q[None, :, OZ]) <= cfg.max_step_height + 1e-9)
            ).any(axis=1)
            f[ok[~reach]] = CODE["step_roll"]
        return q, f

    def _prefilter(
        self,
        ctx: _Leg,
        ph: FloatArray,
        d_p: FloatArray,
        z: FloatArray,
        pitch: FloatArray,
        prev: _Beam | None,
    ) -> NDArray[np.int16]:
        """Cheap rejections before the roll is solved (roll-independent facts only) of M
        unrolled candidates (the reference S2's ground point (M, 2) and height there, its
        height and pitch (M,)): the reference track (its line does not depend on the roll)
        must be free; a hovering reference S2 must be within a flipper's reach of the
        ground; some parent must be within the per-step pitch bound and, allowing for any
        roll, the height bound."""
        cfg, g = self.cfg, self.robot.geometry
        m = z.size
        fail = np.zeros(m, np.int16)
        xb = np.column_stack([np.cos(pitch) * ctx.d[0], np.cos(pitch) * ctx.d[1], -np.sin(pitch)])
        p2 = np.stack([ph[:, 0], ph[:, 1], z], axis=1)
        # the track's clearance alone (its touching points and flags are not used here)
        track = segment_gaps(self.grid, p2, p2 + g.base_length * xb, cfg.eps)
        fail = np.where(track.min_gap < -cfg.tol, CODE["clearance"], fail)
        reach = max(g.front_flipper_length, g.rear_flipper_length) + cfg.eps
        fail = np.where((fail == 0) & (z - d_p > reach), CODE["support"], fail)
        if prev is not None:
            dp = np.abs(pitch[:, None] - prev.q[None, :, PITCH]).min(axis=1)
            fail = np.where(
                (fail == 0) & (dp > cfg.max_step_pitch + 1e-9), CODE["step_pitch"], fail
            )
            slack = g.track_separation * math.sin(
                max(abs(self.robot.limits.roll_min), abs(self.robot.limits.roll_max))
            )
            dz = np.abs(z[:, None] - prev.q[None, :, OZ]).min(axis=1)
            fail = np.where(
                (fail == 0) & (dz > cfg.max_step_height + slack), CODE["step_height"], fail
            )
        return fail.astype(np.int16)

    def _pitch_candidates(self, g1: float, g2: float, on_surface: bool) -> FloatArray:
        """Contact pitches: S2-S1 alone, and (on the surface) up to S2-S1-S0 held straight."""
        lim = self.robot.limits
        if g1 == -math.inf:
            return np.array([lim.pitch_max])  # hangs nose down to its limit
        if g1 == math.inf:
            return np.zeros(0)
        if not on_surface or g2 <= g1 or not math.isfinite(g2):
            return np.array([-g1])
        n = max(1, int(math.ceil((g2 - g1) / self.cfg.pitch_sample)))
        return np.asarray(-np.linspace(g2, g1, n + 1))

    def _roll(
        self,
        ctx: _Leg,
        side: NDArray[np.int_],
        ph: FloatArray,
        z: FloatArray,
        pitch: FloatArray,
    ) -> tuple[FloatArray, NDArray[np.int16]]:
        """Poses (M, NQ; flipper angles NaN) of M unrolled candidates (reference side (M,),
        its S2's ground point (M, 2), height and pitch (M,)) with the roll of first
        contact, and their failed check; each row's its own, whatever the others are."""
        g, lim = self.robot.geometry, self.robot.limits
        m = z.size
        left3 = np.array([-ctx.d[1], ctx.d[0], 0.0])
        axis = np.column_stack([np.cos(pitch) * ctx.d[0], np.cos(pitch) * ctx.d[1], -np.sin(pitch)])
        toward = -side[:, None] * left3  # +-left3, exactly
        upper = np.where(side == 1, -lim.roll_min, lim.roll_max) * np.ones(m)
        p_ref = np.column_stack([ph[:, 0], ph[:, 1], z])
        e = roll_first_contact(
            self.grid,
            p_ref,
            axis,
            toward,
            g.base_length,
            g.track_separation,
            upper,
            2.0 * self.grid.resolution,
        )
        fail = np.zeros(m, np.int16)
        fail = np.where(e == -np.inf, CODE["support"], fail)
        fail = np.where(e == np.inf, CODE["roll_range"], fail).astype(np.int16)
        roll = np.where(np.isfinite(e), -side * e, 0.0)
        out = (roll < lim.roll_min - 1e-9) | (roll > lim.roll_max + 1e-9)
        fail = np.where((fail == 0) & out, CODE["roll_range"], fail).astype(np.int16)
        yaw = np.full(m, ctx.yaw)
        o = origin_from_reference(p_ref, side, yaw, pitch, roll, self.robot)
        q = np.full((m, NQ), np.nan)
        q[:, OX : OZ + 1] = o
        q[:, YAW], q[:, PITCH], q[:, ROLL] = yaw, pitch, roll
        return q, fail

    def _flipper_contacts(
        self, poses: FloatArray, sk: Skeleton
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """First-contact flipper angles (M, 4) in the order alpha_l, alpha_r, beta_l, beta_r,
        at their lower limit where nothing is touched; ``blocked`` (M, 4) where the flipper
        touches already at its upper limit. ``sk``: the poses' skeletons (the pivots and the
        body axes are used: they do not depend on the flipper angles)."""
        g, lim = self.robot.geometry, self.robot.limits
        m = poses.shape[0]
        q = poses
        xb, zb = sk.x_b, sk.z_b
        out = np.empty((4, m))  # alpha_l, alpha_r, beta_l, beta_r
        flat = np.abs(q[:, ROLL]) < 1e-12
        lo, hi = lim.flipper_min, lim.flipper_max
        # the four flippers in one call of each contact function (per length, for the tilted
        # one); front flippers point along x_b, rear ones against it
        pivots = (sk.l1, sk.r1, sk.l2, sk.r2)
        sgn = np.array([1.0, 1.0, -1.0, -1.0])
        lengths = np.array([g.front_flipper_length] * 2 + [g.rear_flipper_length] * 2)
        if flat.any():
            nfl = int(flat.sum())
            heading = np.column_stack([np.cos(q[flat, YAW]), np.sin(q[flat, YAW])])
            gam = vertical_first_contact(
                self.grid,
                np.concatenate([p[flat] for p in pivots]),
                np.concatenate([s_ * heading for s_ in sgn]),
                np.repeat(lengths, nfl),
                self.eps_u,
            ).reshape(4, nfl)
            # front: alpha = gamma + theta ; rear: beta = gamma - theta
            theta = q[flat, PITCH][None, :]
            a = gam + sgn[:, None] * theta
            gmax = hi - sgn[:, None] * theta
            out[:, flat] = np.where(gam >= gmax, np.inf, a)
        if (~flat).any():
            nf = ~flat
            for length in np.unique(lengths):
                which = np.nonzero(lengths == length)[0]
                k = which.size * int(nf.sum())
                out[np.ix_(which, nf)] = tilted_first_contact(
                    self.grid,
                    np.concatenate([pivots[j][nf] for j in which]),
                    np.concatenate([sgn[j] * xb[nf] for j in which]),
                    np.tile(zb[nf], (which.size, 1)),
                    float(length),
                    np.full(k, lo),
                    np.full(k, hi),
                ).reshape(which.size, -1)
        out = out.T
        blocked = out == np.inf
        out = np.where(blocked, hi, out)
        out = np.where(out < lo, lo, out)
        return out, blocked

    def _children(
        self,
        poses: FloatArray,
        contacts: FloatArray,
        blocked: NDArray[np.bool_],
        prev: _Beam | None,
    ) -> tuple[FloatArray, NDArray[np.intp], NDArray[np.intp], int, _FlipperKeys]:
        """Children (C, NQ) of every (parent, pose, flipper variant) that pass the transition
        and flipper-option checks: their parent and pose indices, the first failed check of
        those that did not (0 = none failed; the code a child that fails would carry), and
        the children's flippers' distinct (pose, angle) rows (``_flipper_keys``; rows of
        children that failed may be among them)."""
        m = poses.shape[0]
        fl = list(FLIPPERS)
        pose_bad = np.asarray(blocked.any(axis=1), dtype=bool)
        above = CODE["flipper_above_limit"]
        if prev is None:
            good = np.nonzero(~pose_bad)[0]
            q = poses[good]
            q[:, fl] = contacts[good]
            worst = above if pose_bad.any() else 0
            return q, np.full(good.size, -1, np.intp), good, worst, _flipper_keys(q, good)
        b = prev.q.shape[0]
        pi = np.repeat(np.arange(b), m)
        mi = np.tile(np.arange(m), b)
        qa = prev.q[pi]
        qb = poses[mi].copy()
        qb[:, fl] = qa[:, fl]
        tfail = self.checker.transition(qa, qb)  # flipper change is 0 here: pose bounds only
        keep = tfail == 0
        none = np.zeros(0, np.intp)
        if not keep.any():
            return np.zeros((0, NQ)), none, none, int(tfail[0]), ([], [])
        # every child of a pose whose flipper touches already at its upper limit fails that
        # check; identical children are only ever children of one pose, so dropping those
        # poses' pairs leaves the others' children and their order as they were
        worst = above if pose_bad[mi[keep]].any() else 0
        keep &= ~pose_bad[mi]
        pi, mi, qa = pi[keep], mi[keep], qa[keep]
        if pi.size == 0:
            return np.zeros((0, NQ)), none, none, worst, ([], [])
        rate = self.cfg.max_step_flipper(self.robot.limits.flipper_rate)
        hi = self.robot.limits.flipper_max
        c = contacts[mi]
        prev_f = qa[:, fl]
        # per flipper: follow the contact at the rate limit, hold, or move +-10 / +-20 deg
        # (METHOD 5: raised above contact early, while other contacts support the robot)
        options = [np.clip(c, prev_f - rate, prev_f + rate), prev_f]
        for delta in _FLIPPER_OFFSETS:
            options.append(prev_f + delta)
        opt = np.stack(options, axis=2)  # (C0, 4, V)
        opt_ok = (opt >= c[:, :, None] - 1e-9) & (opt <= hi + 1e-9)
        opt_ok &= np.abs(opt - prev_f[:, :, None]) <= rate + 1e-9
        ang, ok = _flipper_variants(opt, opt_ok)
        nvar = ang.shape[0] // pi.size
        p_, m_ = np.tile(pi, nvar), np.tile(mi, nvar)
        # identical children (same pose and flippers from different parents): of those whose
        # parent reaches the flippers within the rate, keep the one whose parent has the
        # lowest accumulated cost
        if not ok.all():
            worst = max(worst, CODE["step_flipper"])
        order = _tiled_stable_order(prev.total[pi], nvar)
        order = order[ok[order]]
        sel, keys = _first_children(opt, mi, order)
        q = poses[m_[sel]]
        q[:, fl] = ang[sel]
        return q, p_[sel], m_[sel], worst, keys

    def _select(
        self,
        sel: _Selection,
        children: FloatArray,
        parent: NDArray[np.intp],
        a: Assessment,
        good: NDArray[np.intp],
        prev: _Beam | None,
        stats: dict[str, float],
        width: int,
        poses_of: _PoseParts,
    ) -> None:
        """Add the best candidates to ``sel``: one per bucket (``_buckets``), each with a
        clean sweep from its parent, until ``width`` are chosen (``poses_of``: the
        children's poses, their skeletons and base parts)."""
        cfg = self.cfg
        cost = a.cost[good]
        roll = np.abs(children[good, ROLL])
        if prev is not None:
            dfl = np.abs(
                children[good][:, list(FLIPPERS)] - prev.q[parent[good]][:, list(FLIPPERS)]
            )
            change = dfl.sum(axis=1)
        else:
            change = np.zeros(good.size)
        # mirror-symmetric tie-breaks: cost, |roll|, flipper change, then the flippers of the
        # raised side before the lowered side's
        hs = _high_side_flippers(children[good])
        order = np.lexsort(
            tuple(np.round(hs[:, k], 9) for k in range(3, -1, -1))
            + (np.round(change, 9), np.round(roll, 9), np.round(cost, 12))
        )
        cand = good[order]
        bucket = [tuple(row) for row in _buckets(cfg, children[cand]).tolist()]
        rank = np.column_stack(
            [np.round(cost, 12), np.round(roll, 9), np.round(change, 9), np.round(hs, 9)]
        )[order]
        pos = 0
        while sel.room(width, rank[pos] if pos < cand.size else None) and pos < cand.size:
            batch: list[int] = []
            seen: set[tuple[float, ...]] = set()
            while pos < cand.size and len(batch) < 2 * self._width:
                key = bucket[pos]
                if key not in sel.taken and key not in seen:
                    batch.append(pos)
                    seen.add(key)
                pos += 1
            if not batch:
                break
            idx = cand[np.asarray(batch)]
            # the support-function margin is an estimate: confirm it exactly
            margins = self._exact_margins(children[idx], poses_of, idx)
            ok = margins >= cfg.min_stability_margin
            # "sweeps" counts the candidates offered to the sweep check; each is swept only
            # when it would enter the beam (``_LazySweeps``), which chooses the same ones
            stats["sweeps"] += int(ok.sum()) if prev is not None else 0
            sweeps = _LazySweeps(self.checker, prev, parent[idx], children[idx], ok)
            for j, p in enumerate(batch):
                key = bucket[p]
                if (
                    ok[j]
                    and key not in sel.taken
                    and sel.room(width, rank[p])
                    and sweeps.clean(j, max(1, width - len(sel.q)), sel)
                ):
                    sel.taken.add(key)
                    sel.last_rank = rank[p]
                    c = int(cand[p])
                    sel.q.append(children[c])
                    sel.parent.append(int(parent[c]))
                    sel.cost.append(float(a.cost[c]))

    def _exact_margins(
        self, children: FloatArray, poses_of: _PoseParts, idx: NDArray[np.intp]
    ) -> FloatArray:
        """``exact_margins`` of the children ``idx`` (their rows ``children`` (C, NQ)): the
        touching points of their poses' base parts and of their flippers, as
        ``_assess_children`` evaluated them (each flipper at its angle rounded to 1e-9 rad,
        the ``_flipper_keys`` row it shares with the children of its pose at that angle:
        1e-9 rad moves a tip by 1.4e-10 m); the centre of mass at the child's own angles."""
        ck = self.checker
        rows = poses_of.pose_of[idx]
        parts = [p.subset(rows) for p in poses_of.base] + [
            f.subset(inv[idx])
            for f, inv in zip(poses_of.flippers, poses_of.flipper_row, strict=True)
        ]
        return margins_from_parts(parts, cog_xy(ck, children))

    # ----------------------------------------------------------------------------------------
    def _backtrack(self, beams: list[_Beam], last: int) -> FloatArray:
        path = []
        idx = last
        for beam in reversed(beams):
            path.append(beam.q[idx])
            idx = int(beam.parent[idx])
        return np.asarray(path[::-1])

    def _result(
        self,
        beams: list[_Beam],
        ctx: _Leg,
        stats: dict[str, float],
        t0: float,
        refusal: Refusal | None,
    ) -> PlanResult:
        if beams:
            best = int(np.argmin(beams[-1].total))
            q = self._backtrack(beams, best)
        else:
            q = np.zeros((0, NQ))
        a = (
            self.checker.assess(q)
            if q.shape[0]
            else Assessment(
                np.zeros(0, np.int16),
                np.zeros(0),
                np.zeros(0, bool),
                np.zeros(0, bool),
                np.zeros(0),
                np.zeros(0),
            )
        )
        s = (q[:, OX : OY + 1] - ctx.start) @ ctx.d if q.shape[0] else np.zeros(0)
        stats = dict(stats)
        stats["planning_time"] = time.perf_counter() - t0
        return PlanResult(q, s, a, ctx.yaw, refusal, stats)

    def _finish(
        self,
        beams: list[_Beam],
        ctx: _Leg,
        stats: dict[str, float],
        t0: float,
    ) -> PlanResult:
        res = self._result(beams, ctx, stats, t0, None)
        # defence in depth: the returned path must pass every check again, as a whole
        bad = np.nonzero(res.assessment.fail)[0]
        if bad.size:
            i = int(bad[0])
            raise AssertionError(
                f"internal: configuration {i} fails {CHECKS[res.assessment.fail[i] - 1]}"
            )
        if res.configurations.shape[0] > 1:
            qa, qb = res.configurations[:-1], res.configurations[1:]
            tf = self.checker.transition(qa, qb)
            ok, _ = self.checker.sweep(qa, qb)
            if (tf != 0).any() or not ok.all():
                raise AssertionError("internal: the chosen path fails a transition check")
        return res

    def _reach_leaves_map(self, ctx: _Leg, pos: FloatArray) -> bool:
        """Whether the rectangle the robot with S_middle,2 at ``pos`` (2,) can reach, flippers
        stretched out along the heading, has a corner outside the map."""
        g = self.robot.geometry
        left = np.array([-ctx.d[1], ctx.d[0]])
        back, front = -g.rear_flipper_length, g.base_length + g.front_flipper_length
        corners = np.array(
            [
                pos + a * ctx.d + b * 0.5 * g.track_separation * left
                for a in (back, front)
                for b in (-1.0, 1.0)
            ]
        )
        return not bool(self.grid.inside(corners[:, 0], corners[:, 1]).all())

    def _refuse(
        self,
        beams: list[_Beam],
        ctx: _Leg,
        s: float,
        check: str,
        stats: dict[str, float],
        t0: float,
    ) -> PlanResult:
        pos = ctx.start + s * ctx.d
        msg = (
            f"no valid configuration at s = {s:.3f} m ({pos[0]:.3f}, {pos[1]:.3f}): "
            f"every candidate failed, the furthest by the check '{check}'"
        )
        if check != "outside_map" and self._reach_leaves_map(ctx, pos):
            # cells outside the map block like unknown ones: the map may be what is missing
            msg += (
                "; the robot's reach there (flippers stretched out) leaves the map, whose cells"
                " outside count as blocked: a larger map may have a path"
            )
        ref = Refusal(float(s), (float(pos[0]), float(pos[1])), check, msg)
        return self._result(beams, ctx, stats, t0, ref)


@dataclass(frozen=True)
class _Unrolled:
    """Pose candidates before their roll is solved: reference side (+1 left, -1 right),
    its S2's ground position (M, 2), height (M,) and pitch (M,)."""

    side: NDArray[np.intp]
    ph: FloatArray
    z: FloatArray
    pitch: FloatArray

    @staticmethod
    def join(parts: list[_Unrolled]) -> _Unrolled:
        if not parts:
            return _Unrolled(np.zeros(0, np.intp), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
        return _Unrolled(
            np.concatenate([p.side for p in parts]),
            np.concatenate([p.ph for p in parts]),
            np.concatenate([p.z for p in parts]),
            np.concatenate([p.pitch for p in parts]),
        )

    def subset(self, idx: NDArray[np.intp]) -> _Unrolled:
        return _Unrolled(self.side[idx], self.ph[idx], self.z[idx], self.pitch[idx])

    def unrolled(self, ctx: _Leg, robot: RobotModel) -> FloatArray:
        """The poses at zero roll (M, NQ): what the lazy roll is ordered by."""
        p_ref = np.column_stack([self.ph, self.z])
        zero = np.zeros(self.z.size)
        yaw = np.full(self.z.size, ctx.yaw)
        q = np.zeros((self.z.size, NQ))
        q[:, OX : OZ + 1] = origin_from_reference(p_ref, self.side, yaw, self.pitch, zero, robot)
        q[:, YAW], q[:, PITCH] = yaw, self.pitch
        return q


@dataclass
class _Selection:
    """The beam being filled during one step."""

    q: list[FloatArray] = field(default_factory=list)
    parent: list[int] = field(default_factory=list)
    cost: list[float] = field(default_factory=list)
    taken: set[tuple[float, ...]] = field(default_factory=set)
    sweep_failed: int = 0
    last_rank: FloatArray | None = None

    def room(self, width: int, rank: FloatArray | None) -> bool:
        """Below ``width``, or tied with the last one taken: mirror images (equal cost, |roll|
        and flipper change) are kept together, so the beam stays mirror-symmetric."""
        if len(self.q) < width:
            return True
        return (
            rank is not None and self.last_rank is not None and bool((rank == self.last_rank).all())
        )


class _LazySweeps:
    """The sweep checks (``Checker.sweep_ok``) of one batch of B candidates, from their
    parents in ``prev``, done only when asked for: candidate j's verdict is found together
    with those of the next candidates that may be needed, in one call. Candidates asked for
    in batch order get exactly the verdicts a sweep of the whole batch gives (each
    transition's verdict is its own), so the beam takes the same ones; fewer are swept."""

    def __init__(
        self,
        checker: Checker,
        prev: _Beam | None,
        parent: NDArray[np.intp],
        children: FloatArray,
        offered: NDArray[np.bool_],
    ) -> None:
        self._checker = checker
        self._prev = prev
        self._parent = parent  # (B,) index into prev
        self._children = children  # (B, NQ)
        self._offered = offered  # (B,) candidates that may be swept
        self._done = np.zeros(offered.size, bool)
        self._ok = np.zeros(offered.size, bool)

    def clean(self, j: int, wanted: int, sel: _Selection) -> bool:
        """Whether candidate j (offered) sweeps clean from its parent; when not known yet, the
        sweeps of j and of the next offered candidates, ``wanted`` in all, are checked (the
        failures counted in ``sel.sweep_failed``). Always clean without a previous beam."""
        if self._prev is None:
            return True
        if not self._done[j]:
            todo = np.nonzero(self._offered & ~self._done)[0]
            todo = todo[todo >= j][:wanted]
            sw = self._checker.sweep_ok(self._prev.q[self._parent[todo]], self._children[todo])
            self._done[todo] = True
            self._ok[todo] = sw
            sel.sweep_failed += int((~sw).sum())
        return bool(self._ok[j])


@dataclass(frozen=True)
class _PoseParts:
    """The poses of a batch of children: the poses' skeletons and base parts (left track,
    right track, belly; each of P poses), each child's pose (C,), and the flippers' parts
    (alpha_l, alpha_r, beta_l, beta_r; each of its ``_flipper_keys`` rows) with each child's
    row (C,) in each."""

    sk: Skeleton
    base: tuple[PartEval, PartEval, PartEval]
    pose_of: NDArray[np.intp]
    flippers: list[PartEval]
    flipper_row: list[NDArray[np.intp]]


@dataclass(frozen=True)
class _Leg:
    start: FloatArray
    d: FloatArray
    yaw: float
    length: float


_ChildParts = tuple[FloatArray, NDArray[np.int16], NDArray[np.bool_], NDArray[np.bool_], FloatArray]


def _combine_children_parts(
    base: tuple[PartEval, PartEval, PartEval],
    flippers: list[PartEval],
    invs: list[NDArray[np.intp]],
    pose_of: NDArray[np.intp],
    cog_proj: FloatArray,
) -> _ChildParts:
    """C children's clearance, first failed flipper check, left and right support (C,) and
    support-function margin (C,) from their poses' base parts (left track, right track,
    belly; of P poses, ``pose_of`` (C,)) and their flippers' parts (alpha_l, alpha_r,
    beta_l, beta_r; each child's row ``invs[j]`` (C,)); ``cog_proj`` (C, K): the centres of
    gravity projected on the support directions. One compiled loop
    (``shared.stability_kernels.children_parts_kernel``); ``_combine_children_parts_numpy``
    is the reference."""
    from shared.stability_kernels import children_parts_kernel

    left, right, belly = base
    c = pose_of.shape[0]
    offsets = np.cumsum([0] + [f.clearance.shape[0] for f in flippers[:-1]])
    inv = np.ascontiguousarray(np.stack(invs) + offsets[:, None], np.intp)
    clear = np.empty(c)
    ffail = np.empty(c, np.int16)
    sup_l = np.empty(c, bool)
    sup_r = np.empty(c, bool)
    margin = np.empty(c)
    children_parts_kernel(
        np.ascontiguousarray(pose_of, np.intp),
        np.minimum(np.minimum(left.clearance, right.clearance), belly.clearance),
        np.ascontiguousarray(left.touch),
        np.ascontiguousarray(right.touch),
        np.maximum(np.maximum(left.support, right.support), belly.support),
        inv,
        np.concatenate([f.clearance for f in flippers]),
        np.concatenate([f.fail for f in flippers]).astype(np.int16),
        np.concatenate([f.touch for f in flippers]),
        np.ascontiguousarray(np.concatenate([f.support for f in flippers]), np.float64),
        np.ascontiguousarray(cog_proj, np.float64),
        clear,
        ffail,
        sup_l,
        sup_r,
        margin,
    )
    return clear, ffail, sup_l, sup_r, margin


def _combine_children_parts_numpy(
    base: tuple[PartEval, PartEval, PartEval],
    flippers: list[PartEval],
    invs: list[NDArray[np.intp]],
    pose_of: NDArray[np.intp],
    cog_proj: FloatArray,
) -> _ChildParts:
    """``_combine_children_parts`` with numpy, one flipper at a time: the reference the
    tests compare with."""
    left, right, belly = base
    clear = np.minimum(np.minimum(left.clearance, right.clearance), belly.clearance)[pose_of]
    sup_l = left.touch[pose_of].copy()
    sup_r = right.touch[pose_of].copy()
    sf = np.maximum(np.maximum(left.support, right.support), belly.support)[pose_of]
    ffail = np.zeros(pose_of.shape[0], np.int16)
    for j, (part, inv) in enumerate(zip(flippers, invs, strict=True)):
        clear = np.minimum(clear, part.clearance[inv])
        ffail = np.where(ffail == 0, part.fail[inv], ffail).astype(np.int16)
        if j in (0, 2):
            sup_l |= part.touch[inv]
        else:
            sup_r |= part.touch[inv]
        sf = np.maximum(sf, part.support[inv])
    margin = (sf - cog_proj).min(axis=1)
    return clear, ffail, sup_l, sup_r, margin


def _dedup(values: FloatArray, quantum: float) -> FloatArray:
    """Sorted values with at most one per ``quantum`` bin, keeping original values (the
    first listed wins, so contact values listed first are kept exactly)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    _, first = np.unique(np.floor(v / quantum + 0.5), return_index=True)
    return np.sort(v[first])


def _dedup_groups(
    values: FloatArray, group: NDArray[np.intp], quantum: float
) -> tuple[FloatArray, NDArray[np.intp]]:
    """``_dedup`` of each group's values at once: values (N,) of groups (N,) -> the kept
    values and their groups, by group and, within one, sorted (the first listed of a
    ``quantum`` bin wins, as in ``_dedup``)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    fin = np.isfinite(v)
    v, g = v[fin], np.asarray(group, np.intp)[fin]
    key = np.floor(v / quantum + 0.5)
    order = np.lexsort((key, g))  # stable: by group, then bin, then position
    ks, gs = key[order], g[order]
    new = np.ones(order.size, bool)
    new[1:] = (ks[1:] != ks[:-1]) | (gs[1:] != gs[:-1])
    vf, gf = v[order[new]], g[order[new]]
    out = np.lexsort((vf, gf))
    return vf[out], gf[out]


_FlipperKeys = tuple[list[FloatArray], list[NDArray[np.intp]]]


def _flipper_keys(children: FloatArray, pose_of: NDArray[np.intp]) -> _FlipperKeys:
    """Per flipper (alpha_l, alpha_r, beta_l, beta_r) of children (C, NQ) of poses
    ``pose_of`` (C,): its distinct (pose, angle rounded to 1e-9) rows (U_j, 2) in
    ``unique_rows``' order and each child's row (C,). All four found in one dedup, the
    flipper first in the key, so that each flipper's rows are those of its own dedup
    (``_flipper_keys_apart``, the reference)."""
    c = children.shape[0]
    key = np.column_stack(
        [
            np.repeat(np.arange(4.0), c),
            np.tile(pose_of, 4),
            np.round(children[:, list(FLIPPERS)].T.ravel(), 9),
        ]
    )
    first, inv = unique_rows(key)
    uk = key[first]
    bounds = np.searchsorted(uk[:, 0], np.arange(5.0))
    rows = [uk[bounds[j] : bounds[j + 1], 1:] for j in range(4)]
    invs = [inv[j * c : (j + 1) * c] - bounds[j] for j in range(4)]
    return rows, invs


def _first_children(
    opt: FloatArray, pose: NDArray[np.intp], order: NDArray[np.intp]
) -> tuple[NDArray[np.intp], _FlipperKeys]:
    """The first of each kind of the variants (``_flipper_variants``) of the options ``opt``
    (C0, 4, V) of C0 (parent, pose) pairs of poses ``pose`` (C0,), taken in ``order`` (a
    sequence of variant slots), and their flipper keys: the slots ``_first_of_each`` chooses
    (K,) and, per flipper, the rows of ``_option_flipper_ids`` (U_j, 2) with each chosen
    slot's row (K,). Compiled loops (``shared.planner_kernels.option_rows_kernel`` and
    ``first_variants_kernel``); those two functions are the reference, and take over where
    an angle is not finite or the rows' product would overflow one integer."""
    from shared.planner_kernels import first_variants_kernel, option_rows_kernel

    c0, _, nv = opt.shape
    opt_r = np.round(opt, 9)
    n = c0 * nv
    order = np.ascontiguousarray(order, np.intp)
    if np.isfinite(opt_r).all():
        rows_pose = np.empty((4, n))
        rows_ang = np.empty((4, n))
        counts = np.empty(4, np.int64)
        inv = np.empty((4, n), np.intp)
        option_rows_kernel(np.asarray(pose, np.float64), opt_r, rows_pose, rows_ang, counts, inv)
        if float(np.prod(counts.astype(np.float64))) < 2.0**62:
            out = np.empty(order.size, np.intp)
            out_ids = np.empty((order.size, 4), np.intp)
            k = first_variants_kernel(order, inv, counts, c0, nv, out, out_ids)
            rows = [
                np.column_stack([rows_pose[j, : counts[j]], rows_ang[j, : counts[j]]])
                for j in range(4)
            ]
            return out[:k], (rows, [out_ids[:k, j] for j in range(4)])
    rows, ids = _option_flipper_ids(opt, pose)
    sel = _first_of_each(order, ids, [r.shape[0] for r in rows])
    return sel, (rows, [ids[sel, j] for j in range(4)])


def _option_flipper_ids(
    opt: FloatArray, pose: NDArray[np.intp]
) -> tuple[list[FloatArray], NDArray[np.intp]]:
    """The flippers' distinct (pose, angle rounded to 1e-9) rows of the variants
    (``_flipper_variants``) of the options ``opt`` (C0, 4, V) of C0 (parent, pose) pairs of
    poses ``pose`` (C0,): per flipper, its rows (U_j, 2) in ``unique_rows``' order, found
    from the C0 V options instead of the V V C0 variants; and each variant row's row of each
    flipper (V V C0, 4). Children that are variants, with every variant a child or identical
    to one, have these rows as their ``_flipper_keys``."""
    c0, _, nv = opt.shape
    options = np.zeros((c0 * nv, NQ))
    options[:, list(FLIPPERS)] = opt.transpose(0, 2, 1).reshape(-1, 4)  # row pair V + v
    rows, inv_opt = _flipper_keys(options, np.repeat(pose, nv))
    slot = np.arange(nv * nv * c0)
    pair, variant = slot % c0, slot // c0
    front, rear = pair * nv + variant // nv, pair * nv + variant % nv
    ids = np.column_stack([inv_opt[j][front if j < 2 else rear] for j in range(4)])
    return rows, ids


def _tiled_stable_order(values: FloatArray, n_tiles: int) -> NDArray[np.intp]:
    """``np.argsort(np.tile(values, n_tiles), kind="stable")`` (``values`` (C,)), from the
    stable order of the C values alone (``_tiled_stable_order_numpy``: the reference) in a
    compiled loop (``shared.planner_kernels.tiled_order_kernel``); NaNs, sorted last, tie."""
    from shared.planner_kernels import tiled_order_kernel

    pair_order = np.argsort(values, kind="stable")
    v = values[pair_order]
    tie = (v[1:] == v[:-1]) | (np.isnan(v[1:]) & np.isnan(v[:-1]))
    starts = np.flatnonzero(np.r_[True, ~tie, True])
    out = np.empty(n_tiles * values.shape[0], np.intp)
    tiled_order_kernel(pair_order.astype(np.intp), starts.astype(np.intp), int(n_tiles), out)
    return out


def _tiled_stable_order_numpy(values: FloatArray, n_tiles: int) -> NDArray[np.intp]:
    """``_tiled_stable_order`` by numpy's stable argsort: the reference the tests compare
    with."""
    return np.asarray(np.argsort(np.tile(values, n_tiles), kind="stable"), np.intp)


def _first_of_each(
    order: NDArray[np.intp], ids: NDArray[np.intp], sizes: list[int]
) -> NDArray[np.intp]:
    """The first of each group of identical variants in ``order`` (V V C0,), in their order
    of position there: variants are identical when their four flippers' rows ``ids``
    (V V C0, 4; flipper j's < ``sizes[j]``) are, that is, the same pose and the same rounded
    angles. What ``unique_rows`` of (pose, rounded angles) gives (``_first_of_each_rows``,
    the reference), from one integer per variant."""
    if float(np.prod(np.asarray(sizes, np.float64))) >= 2.0**62:  # one integer would overflow
        first, _ = unique_rows(ids[order].astype(np.float64))
        return order[np.sort(first)]
    code = np.zeros(ids.shape[0], np.int64)
    for j in range(4):
        code = code * sizes[j] + ids[:, j]
    _, first = np.unique(code[order], return_index=True)
    return order[np.sort(first)]


def _first_of_each_rows(
    order: NDArray[np.intp], pose: NDArray[np.intp], ang: FloatArray
) -> NDArray[np.intp]:
    """``_first_of_each`` from the variants' poses (V V C0,) and flipper angles (V V C0, 4)
    by ``unique_rows``: the reference the tests compare with."""
    key = np.column_stack([pose[order], np.round(ang[order], 9)])
    first, _ = unique_rows(key)
    return order[np.sort(first)]


def _flipper_keys_apart(
    children: FloatArray, pose_of: NDArray[np.intp]
) -> tuple[list[FloatArray], list[NDArray[np.intp]]]:
    """``_flipper_keys`` one flipper at a time: the reference the tests compare with."""
    rows, invs = [], []
    for col in FLIPPERS:
        key = np.column_stack([pose_of, np.round(children[:, col], 9)])
        first, inv = unique_rows(key)
        rows.append(key[first])
        invs.append(inv)
    return rows, invs


def _flipper_variants(
    opt: FloatArray, opt_ok: NDArray[np.bool_]
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Every combination of a front option and a rear option (both sides alike) of C
    children: options ``opt`` (C, 4, V) of the flippers alpha_l, alpha_r, beta_l, beta_r and
    whether each is allowed ``opt_ok`` (C, 4, V). Returns the flipper angles (V * V * C, 4)
    and whether all four are allowed (V * V * C,), variant-major: variant (vf, vr) = vf V + vr
    holds rows [(vf V + vr) C, (vf V + vr + 1) C). A compiled copy
    (``shared.planner_kernels.flipper_variants_kernel``); ``_flipper_variants_loop`` is the
    reference."""
    from shared.planner_kernels import flipper_variants_kernel

    c, _, nv = opt.shape
    ang = np.empty((nv * nv * c, 4))
    ok = np.empty(nv * nv * c, bool)
    flipper_variants_kernel(
        np.ascontiguousarray(opt, np.float64), np.ascontiguousarray(opt_ok, np.bool_), ang, ok
    )
    return ang, ok


def _flipper_variants_loop(
    opt: FloatArray, opt_ok: NDArray[np.bool_]
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """``_flipper_variants`` one variant at a time: the reference the tests compare with."""
    angs, oks = [], []
    four = np.arange(4)
    for vf in range(opt.shape[2]):
        for vr in range(opt.shape[2]):
            pick = np.array([vf, vf, vr, vr])
            angs.append(opt[:, four, pick])
            oks.append(opt_ok[:, four, pick].all(axis=1))
    return np.concatenate(angs), np.concatenate(oks)


def _tie_end(rank: NDArray[np.float64], stop: int) -> int:
    """``stop`` moved past every entry equal to the one before it (``rank`` rows in order),
    so that equals, such as mirror images, are never split between batches."""
    while stop < rank.shape[0] and np.all(rank[stop] == rank[stop - 1]):
        stop += 1
    return stop


def _buckets(cfg: PlannerConfig, q: FloatArray) -> FloatArray:
    """Beam buckets (N, 6): height of S_middle,2, pitch, the sign of the roll and, when the roll
    is zero, the sign of the flippers' left-right difference (a configuration and its mirror
    image are always in different buckets, so both survive or neither does), and the front
    and rear flipper postures (so lifting a flipper early survives beside following contact).
    Unplaced flippers (NaN) count as 0."""
    level = np.abs(q[:, ROLL]) < 1e-9
    sign = np.where(level, 0.0, np.sign(q[:, ROLL]))
    lr = q[:, ALPHA_L] + q[:, BETA_L] - q[:, ALPHA_R] - q[:, BETA_R]
    lr_sign = np.where(level & (np.abs(lr) > 1e-9), np.sign(lr), 0.0)
    front = 0.5 * (q[:, ALPHA_L] + q[:, ALPHA_R])
    rear = 0.5 * (q[:, BETA_L] + q[:, BETA_R])
    # NaN as 0 (np.nan_to_num, whose infinities become the largest floats, also infinite
    # once divided by the bucket size below), several times faster on these small arrays
    front = np.where(np.isnan(front), 0.0, front)
    rear = np.where(np.isnan(rear), 0.0, rear)
    return np.column_stack(
        [
            np.floor(q[:, OZ] / cfg.bucket_height),
            np.floor(q[:, PITCH] / cfg.bucket_pitch),
            sign,
            lr_sign,
            np.floor(front / cfg.bucket_flipper),
            np.floor(rear / cfg.bucket_flipper),
        ]
    )


def _high_side_flippers(q: FloatArray) -> FloatArray:
    """Flipper angles (N, 4) as (front high, front low, rear high, rear low): the high side is
    the one the roll raises or, with zero roll, the one with the larger flippers (front first):
    invariant under mirroring."""
    roll = np.where(np.abs(q[:, ROLL]) < 1e-9, 0.0, q[:, ROLL])
    lr = np.round(q[:, ALPHA_L] + q[:, BETA_L] - q[:, ALPHA_R] - q[:, BETA_R], 9)
    front = np.round(q[:, ALPHA_L] - q[:, ALPHA_R], 9)
    left_high = (roll > 0) | ((roll == 0) & ((lr > 0) | ((lr == 0) & (front >= 0))))
    return np.column_stack(
        [
            np.where(left_high, q[:, ALPHA_L], q[:, ALPHA_R]),
            np.where(left_high, q[:, ALPHA_R], q[:, ALPHA_L]),
            np.where(left_high, q[:, BETA_L], q[:, BETA_R]),
            np.where(left_high, q[:, BETA_R], q[:, BETA_L]),
        ]
    )


def _name(code: int) -> str:
    return CHECKS[code - 1] if code > 0 else "clearance"


def _finite_point(p: tuple[float, float], name: str) -> tuple[float, float]:
    try:
        x, y = float(p[0]), float(p[1])
    except (TypeError, ValueError, IndexError):
        raise PlanInputError(f"{name} must be two numbers (x, y), got {p!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise PlanInputError(f"{name} must be finite, got ({x}, {y})")
    return x, y


__all__ = ["Planner", "PlanResult", "Refusal", "PlanInputError"]
