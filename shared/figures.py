"""One-page PNG of a plan (or of a refusal and its partial path) for people, not for programs.

``plot_plan`` draws, from the inflated map and the plan's per-configuration dicts (the CLI's
plan JSON format, METHOD sections 1-5):

- a top view: the inflated map D coloured by height, the path of S_middle,2 and the robot's
  footprint (tracks, belly outline, four flippers) at every k-th configuration;
- a side view: D under the left and the right track lines along the heading, and the skeleton
  projected on the (s, z) plane (left side solid blue, right side dashed orange);
- plots against s: pitch and roll, the four flipper angles (with their limits), clearance
  (with -tol) and stability margin (with 0), and which side is supported.

A refusal is marked by a red X at its position (top and side views), a red line at its s and
its check in the title. Matplotlib is used through ``Figure`` + ``FigureCanvasAgg`` only: no
pyplot, no global backend state.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import ListedColormap, Normalize
from matplotlib.figure import Figure, SubFigure
from numpy.typing import NDArray

from shared.elevation import ElevationMap, sample_nearest
from shared.kinematics import Skeleton, skeleton
from shared.plan_io import dicts_to_configurations
from shared.robot import RobotModel

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

FIGSIZE = (16.0, 10.0)
DPI = 110
TARGET_DRAWN = 12  # configurations drawn in the top and side views by default
CROP_MARGIN = 0.35  # m around the path in the top view
DEFAULT_TOL = 0.002  # m, METHOD section 3
SIDE_RATIO = 0.17  # z range / s range the side view aims at (its panel's shape)

LEFT_COLOUR = "tab:blue"
RIGHT_COLOUR = "tab:orange"
FAIL_COLOUR = "red"
LIMIT_STYLE: dict[str, Any] = {"linestyle": "--", "linewidth": 1.0, "alpha": 0.8}
PROGRESS_CMAP = "plasma"
_X_STYLE: dict[str, Any] = {
    "marker": "X",
    "color": FAIL_COLOUR,
    "mec": "white",
    "ms": 16,
    "mew": 1.5,
    "zorder": 6,
}
TERRAIN_CMAP = ("terrain", 0.25, 0.95)  # colormap and the part of it used (light, no blue)
PROGRESS_RANGE = (0.0, 0.78)  # part of PROGRESS_CMAP used (no light yellow on light terrain)


@dataclass(frozen=True)
class _Series:
    """A plan's configurations as arrays (N = number of configurations)."""

    q: FloatArray  # (N, NQ)
    s: FloatArray  # (N,)
    clearance: FloatArray  # (N,) m, NaN when absent
    margin: FloatArray  # (N,) m, NaN when absent
    support: FloatArray  # (N, 2) left, right: 1.0 / 0.0, NaN when absent

    @property
    def n(self) -> int:
        return int(self.s.size)


@dataclass(frozen=True)
class _Frame:
    """The heading line: s(p) = s0 + (p - p0) . d, lateral n = left of d."""

    p0: FloatArray  # (2,) world xy where s = s0
    s0: float
    d: FloatArray  # (2,) unit heading
    n: FloatArray  # (2,) unit left normal

    def s_of(self, xy: FloatArray) -> FloatArray:
        return np.asarray(self.s0 + (xy - self.p0) @ self.d, dtype=np.float64)

    def xy_of(self, s: FloatArray, lateral: float) -> FloatArray:
        return self.p0 + np.outer(s - self.s0, self.d) + lateral * self.n


# --------------------------------------------------------------------------------------------
# data


def _num(c: dict[str, Any], key: str) -> float:
    v = c.get(key)
    try:
        return float(v) if v is not None else math.nan
    except (TypeError, ValueError):
        return math.nan


def _support(c: dict[str, Any]) -> tuple[float, float]:
    sup = c.get("support")
    if not isinstance(sup, dict):
        return (math.nan, math.nan)
    left, right = (float(bool(sup[k])) if k in sup else math.nan for k in ("left", "right"))
    return (left, right)


def _series(configurations: Sequence[dict[str, Any]]) -> _Series:
    q = dicts_to_configurations(configurations)
    s = np.array([_num(c, "s") for c in configurations], dtype=np.float64)
    clearance = np.array([_num(c, "clearance") for c in configurations], dtype=np.float64)
    margin = np.array([_num(c, "stability_margin") for c in configurations], dtype=np.float64)
    support = np.array([_support(c) for c in configurations], dtype=np.float64).reshape(-1, 2)
    return _Series(q, s, clearance, margin, support)


def _frame(series: _Series, refusal: dict[str, Any] | None, heading: float | None) -> _Frame:
    """The heading line through the first configuration (or the refusal's position)."""
    if heading is None:
        heading = float(series.q[0, 3]) if series.n else 0.0
    d = np.array([math.cos(heading), math.sin(heading)])
    n = np.array([-d[1], d[0]])
    if series.n and math.isfinite(series.s[0]):
        return _Frame(series.q[0, 0:2].copy(), float(series.s[0]), d, n)
    if series.n:
        return _Frame(series.q[0, 0:2].copy(), 0.0, d, n)
    if refusal is not None and "position" in refusal:
        s_ref = _num(refusal, "s")
        p = np.asarray(refusal["position"], dtype=np.float64)
        return _Frame(p, s_ref if math.isfinite(s_ref) else 0.0, d, n)
    return _Frame(np.zeros(2), 0.0, d, n)


def drawn_indices(n: int, every: int | None) -> NDArray[np.intp]:
    """Every k-th configuration (default: about TARGET_DRAWN of them), always with the last."""
    if n == 0:
        return np.zeros(0, dtype=np.intp)
    k = every if every is not None and every > 0 else max(1, math.ceil(n / TARGET_DRAWN))
    idx = list(range(0, n, k))
    if idx[-1] != n - 1:
        idx.append(n - 1)
    return np.asarray(idx, dtype=np.intp)


def _refusal_xy(refusal: dict[str, Any] | None) -> FloatArray | None:
    if refusal is None or refusal.get("position") is None:
        return None
    p = np.asarray(refusal["position"], dtype=np.float64).reshape(-1)
    return p[:2] if p.size >= 2 and np.isfinite(p[:2]).all() else None


def _refusal_s(refusal: dict[str, Any] | None, frame: _Frame) -> float | None:
    if refusal is None:
        return None
    s = _num(refusal, "s")
    if math.isfinite(s):
        return s
    p = _refusal_xy(refusal)
    return float(frame.s_of(p[None])[0]) if p is not None else None


def _sample(inflated: ElevationMap, xy: FloatArray) -> FloatArray:
    return sample_nearest(
        np.asarray(inflated.heights), inflated.resolution, inflated.origin, xy[..., 0], xy[..., 1]
    )


# --------------------------------------------------------------------------------------------
# top view


def _crop(
    inflated: ElevationMap, points: FloatArray
) -> tuple[tuple[float, float], tuple[float, float]]:
    """x and y limits: the points' bounding box plus CROP_MARGIN, within the map."""
    x0, x1, y0, y1 = inflated.extent
    if points.size == 0:
        return (x0, x1), (y0, y1)
    lo = np.nanmin(points, axis=0) - CROP_MARGIN
    hi = np.nanmax(points, axis=0) + CROP_MARGIN
    xl = (max(x0, float(lo[0])), min(x1, float(hi[0])))
    yl = (max(y0, float(lo[1])), min(y1, float(hi[1])))
    if xl[0] >= xl[1] or yl[0] >= yl[1]:  # path entirely off the map: show the map
        return (x0, x1), (y0, y1)
    return xl, yl


def _footprint_segments(sk: Skeleton, i: int) -> tuple[list[FloatArray], list[FloatArray]]:
    """(tracks + belly outline, flippers) of configuration i as xy segments."""

    def seg(a: FloatArray, b: FloatArray) -> FloatArray:
        return np.stack([a[i, :2], b[i, :2]])

    body = [seg(sk.l2, sk.l1), seg(sk.r2, sk.r1), seg(sk.l1, sk.r1), seg(sk.l2, sk.r2)]
    flippers = [seg(sk.l1, sk.l0), seg(sk.r1, sk.r0), seg(sk.l2, sk.l3), seg(sk.r2, sk.r3)]
    return body, flippers


def _truncated(name: str, lo: float, hi: float) -> ListedColormap:
    return ListedColormap(colormaps[name](np.linspace(lo, hi, 256)), name=f"{name}_{lo}_{hi}")


def _draw_map(ax: Axes, fig: SubFigure, inflated: ElevationMap) -> None:
    cmap = _truncated(*TERRAIN_CMAP).with_extremes(bad="0.5")
    h = np.ma.masked_invalid(np.asarray(inflated.heights))
    im = ax.imshow(
        h,
        origin="lower",
        extent=inflated.extent,
        cmap=cmap,
        interpolation="nearest",
        aspect="equal",
    )
    cb = fig.colorbar(im, ax=ax, shrink=0.85, pad=0.01, fraction=0.04)
    cb.set_label("inflated height D (m)")


def _draw_footprints(
    ax: Axes, fig: SubFigure, sk: Skeleton, series: _Series, drawn: NDArray[np.intp]
) -> None:
    if drawn.size == 0:
        return
    s = series.s[drawn] if np.isfinite(series.s[drawn]).all() else drawn.astype(np.float64)
    norm = Normalize(float(s.min()), float(s.max()) if s.max() > s.min() else float(s.min()) + 1)
    cmap = _truncated(PROGRESS_CMAP, *PROGRESS_RANGE)
    body: list[FloatArray] = []
    flip: list[FloatArray] = []
    body_c: list[Any] = []
    flip_c: list[Any] = []
    for j, i in enumerate(drawn):
        b, f = _footprint_segments(sk, int(i))
        colour = cmap(norm(s[j]))
        body += b
        flip += f
        body_c += [colour] * len(b)
        flip_c += [colour] * len(f)
    widths = [3.0, 3.0, 1.0, 1.0] * drawn.size
    ax.add_collection(LineCollection(body, colors=body_c, linewidths=widths, zorder=3))
    ax.add_collection(LineCollection(flip, colors=flip_c, linewidths=1.2, zorder=3))
    tips = np.stack([f[1] for f in flip])  # flipper tips S0 / S3
    ax.scatter(tips[:, 0], tips[:, 1], c=flip_c, s=9, zorder=4, label="flipper tips S0 / S3")
    mappable = ScalarMappable(norm=norm, cmap=cmap)
    cb = fig.colorbar(mappable, ax=ax, shrink=0.85, pad=0.01, fraction=0.04)
    cb.set_label("s of drawn footprint (m)")


def _draw_top(
    ax: Axes,
    fig: SubFigure,
    inflated: ElevationMap,
    sk: Skeleton,
    series: _Series,
    drawn: NDArray[np.intp],
    fail_xy: FloatArray | None,
) -> None:
    _draw_map(ax, fig, inflated)
    mid = series.q[:, 0:2]
    if series.n:
        ax.plot(mid[:, 0], mid[:, 1], color="white", lw=3.0, zorder=2)
        ax.plot(mid[:, 0], mid[:, 1], color="black", lw=1.2, zorder=2, label="S_middle,2 path")
        ax.plot(
            *mid[0],
            marker="o",
            color="lime",
            mec="black",
            ms=8,
            zorder=4,
            ls="none",
            label="first configuration",
        )
        ax.plot(
            *mid[-1],
            marker="s",
            color="white",
            mec="black",
            ms=7,
            zorder=4,
            ls="none",
            label="last configuration",
        )
    _draw_footprints(ax, fig, sk, series, drawn)
    if fail_xy is not None:
        ax.plot(*fail_xy, ls="none", label="refusal", **_X_STYLE)
    pts = [mid] + [getattr(sk, a)[:, :2] for a in ("l0", "r0", "l3", "r3")]
    if fail_xy is not None:
        pts.append(fail_xy[None])
    xl, yl = _crop(inflated, np.concatenate(pts, axis=0))
    ax.set_xlim(*xl)
    ax.set_ylim(*yl)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(
        "top view: inflated map, S_middle,2 path, footprints (tracks, belly, flippers)", fontsize=10
    )
    if series.n or fail_xy is not None:
        ax.legend(loc="upper left", fontsize=8, framealpha=0.85)


# --------------------------------------------------------------------------------------------
# side view


def _profile_s(series: _Series, frame: _Frame, sk: Skeleton, fail_s: float | None) -> FloatArray:
    """Where to sample the terrain along the heading: around every skeleton point."""
    vals: list[FloatArray] = [series.s]
    for name in ("l0", "r0", "l3", "r3"):
        vals.append(frame.s_of(getattr(sk, name)[:, :2]))
    if fail_s is not None:
        vals.append(np.array([fail_s]))
    s = np.concatenate(vals)
    s = s[np.isfinite(s)]
    if s.size == 0:
        return np.array([-0.5, 0.5])
    return np.array([float(s.min()) - 0.1, float(s.max()) + 0.1])


def _draw_terrain_profiles(
    ax: Axes, inflated: ElevationMap, robot: RobotModel, frame: _Frame, s_range: FloatArray
) -> FloatArray:
    """D sampled along the left and the right track lines (nearest cell, as the planner);
    returns the sampled heights (finite ones) for the view's limits."""
    ds = 0.5 * inflated.resolution
    s = np.arange(s_range[0], s_range[1] + ds, ds)
    half = 0.5 * robot.geometry.track_separation
    d_l = _sample(inflated, frame.xy_of(s, +half))
    d_r = _sample(inflated, frame.xy_of(s, -half))
    ax.step(s, d_l, where="mid", color=LEFT_COLOUR, lw=2.4, alpha=0.6, label="D, left track line")
    ax.step(s, d_r, where="mid", color=RIGHT_COLOUR, lw=1.2, ls="--", label="D, right track line")
    ground = np.fmax(d_l, d_r)
    ax.fill_between(s, ground, -1e3, color="0.88", step="mid", zorder=0)
    both = np.concatenate([d_l, d_r])
    return both[np.isfinite(both)]


def _side_polyline(sk: Skeleton, frame: _Frame, i: int, side: str) -> tuple[FloatArray, FloatArray]:
    pts = np.stack([getattr(sk, f"{side}{k}")[i] for k in (3, 2, 1, 0)])
    return frame.s_of(pts[:, :2]), pts[:, 2]


def _ramp(name: str, j: int, n: int) -> Any:
    """Colour j of n from a sequential colormap, light (early) to dark (late)."""
    return colormaps[name](0.35 + 0.65 * (j / max(n - 1, 1)))


def _draw_side(
    ax: Axes,
    inflated: ElevationMap,
    robot: RobotModel,
    sk: Skeleton,
    series: _Series,
    frame: _Frame,
    drawn: NDArray[np.intp],
    fail: tuple[float, FloatArray | None] | None,
) -> None:
    fail_s = fail[0] if fail is not None else None
    s_range = _profile_s(series, frame, sk, fail_s)
    z_seen = [_draw_terrain_profiles(ax, inflated, robot, frame, s_range)]
    for j, i in enumerate(drawn):
        last = j == drawn.size - 1
        for side, cmap, ls, lw in (("l", "Blues", "-", 2.6), ("r", "Oranges", "--", 1.3)):
            s, z = _side_polyline(sk, frame, int(i), side)
            name = "left" if side == "l" else "right"
            label = f"{name} skeleton S3-S2-S1-S0" if last else None
            colour = _ramp(cmap, j, drawn.size)
            z_seen.append(z)
            # dots on the axles S2, S1 tell the base from the flippers
            ax.plot(
                s, z, color=colour, ls=ls, lw=lw, marker="o", ms=4, markevery=[1, 2], label=label
            )
    if series.n:
        ax.plot(series.s, series.q[:, 2], color="black", lw=0.8, label="S_middle,2 height")
    if fail is not None and fail_s is not None:
        z_fail = _fail_height(inflated, series, fail[1])
        if z_fail is not None:
            ax.plot(fail_s, z_fail, ls="none", label="refusal", **_X_STYLE)
    ax.set_xlim(*s_range)
    ax.set_ylim(*_side_zlim(s_range, np.concatenate(z_seen)))
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("s along the heading (m)")
    ax.set_ylabel("z (m)")
    ax.set_title(
        "side view: D under the track lines and the skeleton projected on (s, z), "
        "every k-th configuration (lighter = earlier)",
        fontsize=10,
    )
    ax.grid(True, alpha=0.3)
    ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)


def _side_zlim(s_range: FloatArray, z: FloatArray) -> tuple[float, float]:
    """z limits: the data plus a margin, stretched to about SIDE_RATIO of the s range so the
    equal-aspect view fills its panel (the box adjusts the rest)."""
    z = z[np.isfinite(z)]
    lo, hi = (float(z.min()), float(z.max())) if z.size else (0.0, 0.1)
    lo, hi = lo - 0.03, hi + 0.03
    extra = SIDE_RATIO * float(s_range[1] - s_range[0]) - (hi - lo)
    if extra > 0:  # a third below (ground), two thirds above (flippers, legend space)
        lo, hi = lo - extra / 3, hi + 2 * extra / 3
    return lo, hi


def _fail_height(
    inflated: ElevationMap, series: _Series, fail_xy: FloatArray | None
) -> float | None:
    if fail_xy is not None:
        z = float(_sample(inflated, fail_xy[None])[0])
        if math.isfinite(z):
            return z
    if series.n:
        return float(series.q[-1, 2])
    return None


# --------------------------------------------------------------------------------------------
# plots against s


def _vline_fail(axes: Sequence[Axes], fail_s: float | None) -> None:
    if fail_s is None:
        return
    for ax in axes:
        ax.axvline(fail_s, color=FAIL_COLOUR, lw=1.2, alpha=0.8)


def _plot_angles(ax: Axes, series: _Series, robot: RobotModel) -> None:
    lim = robot.limits
    for col, name, colour, lo, hi in (
        (4, "pitch", "tab:green", lim.pitch_min, lim.pitch_max),
        (5, "roll", "tab:purple", lim.roll_min, lim.roll_max),
    ):
        ax.plot(series.s, np.degrees(series.q[:, col]), color=colour, lw=1.5, label=name)
        for v in (lo, hi):
            ax.axhline(math.degrees(v), color=colour, **LIMIT_STYLE)
    ax.set_ylabel("deg")
    ax.set_title("pitch (> 0 nose down) and roll (> 0 left up); limits dashed", fontsize=9)


def _plot_flippers(ax: Axes, series: _Series, robot: RobotModel) -> None:
    # left thick and pale under right thin, so equal angles on both sides stay visible
    for col, name, colour, ls, lw in (
        (6, "alpha_l (front left)", LEFT_COLOUR, "-", 2.6),
        (7, "alpha_r (front right)", RIGHT_COLOUR, "-", 1.2),
        (8, "beta_l (rear left)", LEFT_COLOUR, "-.", 2.6),
        (9, "beta_r (rear right)", RIGHT_COLOUR, "-.", 1.2),
    ):
        alpha = 0.6 if lw > 2 else 1.0
        ax.plot(
            series.s,
            np.degrees(series.q[:, col]),
            color=colour,
            ls=ls,
            lw=lw,
            alpha=alpha,
            label=name,
        )
    for v in (robot.limits.flipper_min, robot.limits.flipper_max):
        ax.axhline(math.degrees(v), color="0.3", **LIMIT_STYLE)
    ax.set_ylabel("deg")
    ax.set_title("flipper angles (tip up > 0); limits dashed", fontsize=9)


def _pad_ylim(ax: Axes, data: FloatArray, line: float, pad: float) -> None:
    """y limits holding the data and a reference line with ``pad`` to spare."""
    d = data[np.isfinite(data)]
    lo = min(float(d.min()) if d.size else line, line) - pad
    hi = max(float(d.max()) if d.size else line, line) + pad
    ax.set_ylim(lo, hi)


def _plot_clearance(ax: Axes, series: _Series, tol: float) -> None:
    ax.plot(
        series.s,
        1e3 * series.clearance,
        color="tab:brown",
        lw=1.5,
        marker=".",
        ms=3,
        label="clearance",
    )
    ax.axhline(-1e3 * tol, color=FAIL_COLOUR, label=f"-tol = {-1e3 * tol:.0f} mm", **LIMIT_STYLE)
    _pad_ylim(ax, 1e3 * series.clearance, -1e3 * tol, 1.0)
    ax.set_ylabel("mm")
    ax.set_title("clearance: lowest body point above D", fontsize=9)


def _plot_margin(ax: Axes, series: _Series) -> None:
    ax.plot(
        series.s,
        1e3 * series.margin,
        color="tab:cyan",
        lw=1.5,
        marker=".",
        ms=3,
        label="stability margin",
    )
    ax.axhline(0.0, color=FAIL_COLOUR, label="0", **LIMIT_STYLE)
    _pad_ylim(ax, 1e3 * series.margin, 0.0, 5.0)
    ax.set_ylabel("mm")
    ax.set_title("stability margin: CoG inside the support polygon by", fontsize=9)


def _plot_support(ax: Axes, series: _Series) -> None:
    if series.n:
        s = series.s
        if s.size > 1:
            mids = 0.5 * (s[1:] + s[:-1])
            edges = np.concatenate([[2 * s[0] - mids[0]], mids, [2 * s[-1] - mids[-1]]])
        else:
            edges = np.array([s[0] - 0.005, s[0] + 0.005])
        data = np.ma.masked_invalid(series.support.T)  # rows: left, right
        cmap = ListedColormap(["#d9534f", "#5cb85c"]).with_extremes(bad="0.8")
        ax.pcolormesh(edges, [0.0, 1.0, 2.0], data, cmap=cmap, vmin=0, vmax=1)
        ax.axhline(1.0, color="white", lw=1.5)
    ax.set_yticks([0.5, 1.5], ["left", "right"], fontsize=8)
    ax.set_ylim(0, 2)
    ax.invert_yaxis()
    ax.set_title("support (green = side touching, red = not)", fontsize=9)
    ax.set_xlabel("s along the heading (m)")


def _draw_vs_s(
    subfig: SubFigure, series: _Series, robot: RobotModel, tol: float, fail_s: float | None
) -> None:
    axes = subfig.subplots(5, 1, sharex=True, height_ratios=[1.0, 1.0, 0.8, 0.8, 0.45])
    _plot_angles(axes[0], series, robot)
    _plot_flippers(axes[1], series, robot)
    _plot_clearance(axes[2], series, tol)
    _plot_margin(axes[3], series)
    _plot_support(axes[4], series)
    _vline_fail(axes, fail_s)
    for ax in axes[:4]:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)
    if series.n == 0:
        axes[0].text(
            0.5,
            0.5,
            "no configurations",
            transform=axes[0].transAxes,
            ha="center",
            va="center",
            fontsize=12,
            color="0.4",
        )
        if fail_s is not None:
            axes[0].set_xlim(fail_s - 0.1, fail_s + 0.1)
    elif np.isfinite(series.s).any():
        s = series.s[np.isfinite(series.s)]
        lo = float(min(s.min(), fail_s if fail_s is not None else s.min()))
        hi = float(max(s.max(), fail_s if fail_s is not None else s.max()))
        pad = 0.02 * max(hi - lo, 0.05)
        axes[0].set_xlim(lo - pad, hi + pad)


# --------------------------------------------------------------------------------------------
# the figure


def _suptitle(
    title: str,
    series: _Series,
    drawn: NDArray[np.intp],
    refusal: dict[str, Any] | None,
    fail_s: float | None,
) -> str:
    lines = [title]
    stats = f"{series.n} configurations"
    if series.n:
        stats += f", s = {np.nanmin(series.s):.3f} .. {np.nanmax(series.s):.3f} m"
        stats += f"; top and side views show {drawn.size} of them"
    if refusal is not None:
        where = f" at s = {fail_s:.3f} m" if fail_s is not None else ""
        msg = str(refusal.get("message", "")).strip()
        lines.append(
            f"REFUSED: check '{refusal.get('check', '?')}' failed{where}"
            + (f" ({msg})" if msg else "")
        )
        stats += " (partial path)"
    lines.append(stats)
    return "\n".join(lines)


def _subfigures(
    parent: Figure | SubFigure, nrows: int, ncols: int, **kwargs: Any
) -> list[SubFigure]:
    subs = np.asarray(parent.subfigures(nrows, ncols, **kwargs), dtype=object).ravel()
    return [cast(SubFigure, s) for s in subs]


def build_figure(
    inflated: ElevationMap,
    robot: RobotModel,
    configurations: Sequence[dict[str, Any]],
    *,
    title: str,
    refusal: dict[str, Any] | None = None,
    every: int | None = None,
    tol: float = DEFAULT_TOL,
    heading: float | None = None,
) -> Figure:
    """The plan figure (see ``plot_plan``), not yet written."""
    series = _series(configurations)
    frame = _frame(series, refusal, heading)
    sk = skeleton(series.q, robot)
    drawn = drawn_indices(series.n, every)
    fail_xy = _refusal_xy(refusal)
    fail_s = _refusal_s(refusal, frame)

    fig = Figure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
    head = _suptitle(title, series, drawn, refusal, fail_s)
    fig.suptitle(head, fontsize=12, color=FAIL_COLOUR if refusal is not None else "black")
    upper, lower = _subfigures(fig, 2, 1, height_ratios=[0.66, 0.34])
    left, right = _subfigures(upper, 1, 2, width_ratios=[1.15, 1.0])
    _draw_top(left.subplots(), left, inflated, sk, series, drawn, fail_xy)
    _draw_vs_s(right, series, robot, tol, fail_s)
    fail = (fail_s, fail_xy) if fail_s is not None else None
    _draw_side(lower.subplots(), inflated, robot, sk, series, frame, drawn, fail)
    return fig


def plot_plan(
    path: str | Path,
    inflated: ElevationMap,
    robot: RobotModel,
    configurations: list[dict[str, Any]],
    *,
    title: str,
    refusal: dict[str, Any] | None = None,
    every: int | None = None,
    tol: float = DEFAULT_TOL,
    heading: float | None = None,
) -> None:
    """Write a PNG of a plan, or of a refusal and its partial path, to ``path``.

    ``configurations``: the plan's per-configuration dicts (``s_l2``, ``s_r2``, ``yaw``,
    ``pitch``, ``roll``, ``alpha_l``, ``alpha_r``, ``beta_l``, ``beta_r``, ``s``,
    ``clearance``, ``stability_margin``, ``support``), possibly empty for a refusal.
    ``refusal``: ``{check, s, position, message}`` or None. ``every``: draw every k-th
    configuration in the top and side views (default: about 12 drawn, the last always).
    ``tol``: the clearance tolerance drawn as -tol (m). ``heading``: the s axis's direction
    (rad; default: the first configuration's yaw, else 0).
    """
    fig = build_figure(
        inflated,
        robot,
        configurations,
        title=title,
        refusal=refusal,
        every=every,
        tol=tol,
        heading=heading,
    )
    out = Path(path)
    FigureCanvasAgg(fig)
    fig.savefig(out, dpi=DPI, format="png")
    log.info("plan figure written to %s (%d configurations)", out, len(configurations))
