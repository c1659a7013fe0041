"""The run report: how the robot followed a plan in closed loop (METHOD section 6).

An observer records the system's message streams during a run into a :class:`RunLog` (every
series with its receive times ``t`` in seconds since the run's start, monotonic):

- ``tracker/pose``: the tracked rigid body's position and quaternion (x, y, z, w), and whether
  the tracker called the pose valid;
- ``servo/command``: the track speeds and the four flipper angles commanded;
- ``servo/state``: the track speeds and the four flipper angles measured;
- ``follower/status``: the follower's state, target configuration index, progress and stop
  reason.

Flipper arrays are (.., 4) in the configuration vector's order ``alpha_l, alpha_r, beta_l,
beta_r`` (:data:`shared.kinematics.FLIPPER_NAMES`), in radians, tip-up positive; track speeds
are the track surface speeds in m/s.

:func:`write_run_report` turns a plan document, the log and the robot into a folder: the plan
(``plan.json``, ``plan.png``), figures of position, orientation, flippers and tracks, and
``summary.json`` (:func:`run_summary`). Decisions:

- The tracked O = S_middle,2 comes from the rigid body through the robot file's offset
  (:func:`shared.pose.base_from_rigid_body`), *without* the follower's pitch compensation: the
  report shows where the skeleton point actually was.
- A pose counts when the tracker marked it valid and it is finite with a unit quaternion
  (norm within 1e-3); the others are counted but not used.
- The target configuration at a time is the ``target_index`` of the latest status received at
  or before it (step-hold), configuration 0 before the first status, clipped to the plan.
- Lateral deviation is the signed distance to the plan's O polyline (left positive), with the
  first and last segments extended as lines so that standing behind the start or past the end
  is not counted as lateral error.
- ``success``: the follower reported ``done``, never ``stopped``, the last valid tracked O is
  within ``final_tolerance`` (3-D distance) of the plan's last configuration's O and the largest
  lateral deviation is within ``corridor``.
- Attitude (not part of ``success``, the paper's criteria; warned about in ``warnings``): the
  time the tracked pitch or roll was beyond the robot file's limits
  (``attitude_outside_limits_s``), and the time it was more than ``ATTITUDE_ERROR_WARN`` off
  the target configuration's (``attitude_error_over_warn_s``).

Matplotlib is used through ``Figure`` + ``FigureCanvasAgg`` only (no pyplot).
"""

from __future__ import annotations

import logging
import math
import os
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import PathPatch
from matplotlib.path import Path as MplPath
from numpy.typing import ArrayLike, NDArray

from shared.elevation import ElevationMap
from shared.kinematics import FLIPPER_NAMES, FLIPPERS, NQ, OX, OY, OZ, PITCH, ROLL, YAW
from shared.plan_io import dicts_to_configurations, validate_plan, write_json_atomic
from shared.pose import base_from_rigid_body, wrap_angle
from shared.robot import RobotModel

_logger = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_CORRIDOR",
    "DEFAULT_FINAL_TOLERANCE",
    "LOG_SCHEMA",
    "REPORT_FILES",
    "SUMMARY_SCHEMA",
    "RunAnalysis",
    "RunLog",
    "analyse_run",
    "arc_length",
    "lateral_errors",
    "period_stats",
    "run_summary",
    "sample_and_hold",
    "save_figure",
    "target_indices",
    "write_run_report",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

LOG_SCHEMA = "flipper.run_log/1"
SUMMARY_SCHEMA = "flipper.run_report/1"
DEFAULT_FINAL_TOLERANCE = 0.03  # m
DEFAULT_CORRIDOR = 0.05  # m, METHOD section 6
ATTITUDE_ERROR_WARN = math.radians(15.0)  # rad: a pitch or roll error the report warns about
STATE_DONE = "done"
STATE_STOPPED = "stopped"
QUATERNION_TOLERANCE = 1e-3  # as shared.pose.matrix_from_quaternion
MOVING_SPEED = 1e-6  # m/s: a track command above this is "driving"
REPORT_FILES = (
    "plan.json",
    "plan.png",
    "position.png",
    "orientation.png",
    "flippers.png",
    "tracks.png",
    "summary.json",
)

DPI = 100
MEASURED_COLOUR = "tab:blue"
COMMAND_COLOUR = "tab:orange"
TARGET_COLOUR = "tab:red"
ERROR_COLOUR = "tab:purple"
_CHUNK = 2048  # points per block in lateral_errors (memory: chunk x segments x 2)


# --------------------------------------------------------------------------------------------
# the log


def _floats(v: ArrayLike, tail: tuple[int, ...], name: str) -> FloatArray:
    a = np.array(v, dtype=np.float64)
    if a.size == 0:
        a = a.reshape((0, *tail))
    if a.ndim != 1 + len(tail) or a.shape[1:] != tail:
        want = ", ".join(["N", *(str(n) for n in tail)])
        raise ValueError(f"RunLog.{name}: expected shape ({want}), got {a.shape}")
    return a


def _ints(v: ArrayLike, name: str) -> IntArray:
    a = np.array(v)
    if a.size == 0:
        return np.zeros(0, dtype=np.int64)
    if a.ndim != 1 or not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.bool_)):
        if a.ndim == 1 and np.issubdtype(a.dtype, np.floating) and np.all(a == np.round(a)):
            return a.astype(np.int64)
        raise ValueError(f"RunLog.{name}: expected integers of shape (N,), got {a.dtype} {a.shape}")
    return a.astype(np.int64)


def _bools(v: ArrayLike, name: str) -> BoolArray:
    a = np.array(v, dtype=bool)
    if a.size == 0:
        return np.zeros(0, dtype=bool)
    if a.ndim != 1:
        raise ValueError(f"RunLog.{name}: expected shape (N,), got {a.shape}")
    return a


@dataclass(frozen=True, eq=False)
class RunLog:
    """The message streams of one closed-loop run, as arrays (N poses, K commands, J servo
    states, S statuses). Times are receive times in s since the run's start.

    Constructing one coerces array-likes (lists) to arrays of the shapes below and checks that
    each stream's series have one length; ValueError otherwise.
    """

    pose_t: FloatArray  # (N,)
    pose_position: FloatArray  # (N, 3) rigid-body position in W (m)
    pose_quaternion: FloatArray  # (N, 4) rigid-body orientation, (x, y, z, w)
    pose_valid: BoolArray  # (N,) the tracker's valid flag
    command_t: FloatArray  # (K,)
    command_track_left: FloatArray  # (K,) m/s
    command_track_right: FloatArray  # (K,) m/s
    command_flippers: FloatArray  # (K, 4) rad, alpha_l, alpha_r, beta_l, beta_r
    state_t: FloatArray  # (J,)
    state_track_left: FloatArray  # (J,) m/s measured
    state_track_right: FloatArray  # (J,) m/s measured
    state_flippers: FloatArray  # (J, 4) rad measured
    status_t: FloatArray  # (S,)
    status_state: tuple[str, ...]  # (S,) follower state names
    status_target_index: IntArray  # (S,) index of the target configuration
    status_progress: FloatArray  # (S,) as reported by the follower
    status_reason: tuple[str | None, ...]  # (S,) stop reason or None

    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        put("pose_t", _floats(self.pose_t, (), "pose_t"))
        put("pose_position", _floats(self.pose_position, (3,), "pose_position"))
        put("pose_quaternion", _floats(self.pose_quaternion, (4,), "pose_quaternion"))
        put("pose_valid", _bools(self.pose_valid, "pose_valid"))
        for prefix in ("command", "state"):
            put(f"{prefix}_t", _floats(getattr(self, f"{prefix}_t"), (), f"{prefix}_t"))
            for side in ("left", "right"):
                name = f"{prefix}_track_{side}"
                put(name, _floats(getattr(self, name), (), name))
            name = f"{prefix}_flippers"
            put(name, _floats(getattr(self, name), (4,), name))
        put("status_t", _floats(self.status_t, (), "status_t"))
        put("status_state", tuple(str(s) for s in self.status_state))
        put("status_target_index", _ints(self.status_target_index, "status_target_index"))
        put("status_progress", _floats(self.status_progress, (), "status_progress"))
        put("status_reason", tuple(None if r is None else str(r) for r in self.status_reason))
        for prefix, names in (
            ("pose", ("position", "quaternion", "valid")),
            ("command", ("track_left", "track_right", "flippers")),
            ("state", ("track_left", "track_right", "flippers")),
            ("status", ("state", "target_index", "progress", "reason")),
        ):
            n = len(getattr(self, f"{prefix}_t"))
            for name in names:
                m = len(getattr(self, f"{prefix}_{name}"))
                if m != n:
                    raise ValueError(f"RunLog.{prefix}_{name}: {m} entries, but {prefix}_t has {n}")

    @classmethod
    def empty(cls) -> RunLog:
        """A log with no message in any stream."""
        z: dict[str, Any] = {f.name: np.zeros(0) for f in fields(cls)}
        z.update(
            pose_position=np.zeros((0, 3)),
            pose_quaternion=np.zeros((0, 4)),
            pose_valid=np.zeros(0, dtype=bool),
            command_flippers=np.zeros((0, 4)),
            state_flippers=np.zeros((0, 4)),
            status_state=(),
            status_target_index=np.zeros(0, dtype=np.int64),
            status_reason=(),
        )
        return cls(**z)

    def end_time(self) -> float | None:
        """The latest receive time over every stream (s), None for an empty log."""
        ends = [float(np.nanmax(t)) for t in self._times() if t.size and np.isfinite(t).any()]
        return max(ends) if ends else None

    def start_time(self) -> float | None:
        """The earliest receive time over every stream (s), None for an empty log."""
        starts = [float(np.nanmin(t)) for t in self._times() if t.size and np.isfinite(t).any()]
        return min(starts) if starts else None

    def _times(self) -> list[FloatArray]:
        return [self.pose_t, self.command_t, self.state_t, self.status_t]

    def to_npz(self, path: str | os.PathLike[str]) -> None:
        """Write the log to a compressed ``.npz`` (no pickles), atomically.

        Keys: every field's name (strings as unicode arrays), plus ``schema`` and
        ``status_reason_set`` ((S,) bool: False where the reason is None).
        """
        arrays: dict[str, Any] = {"schema": np.array(LOG_SCHEMA)}
        for f in fields(self):
            arrays[f.name] = getattr(self, f.name)
        arrays["status_state"] = np.array(self.status_state, dtype=np.str_).reshape(-1)
        arrays["status_reason"] = np.array(
            ["" if r is None else r for r in self.status_reason], dtype=np.str_
        ).reshape(-1)
        arrays["status_reason_set"] = np.array([r is not None for r in self.status_reason], bool)
        target = Path(path)
        tmp = target.parent / f".{target.name}.{secrets.token_hex(6)}.tmp"
        try:
            with tmp.open("wb") as fh:
                np.savez_compressed(fh, **arrays)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, target)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    @classmethod
    def from_npz(cls, path: str | os.PathLike[str]) -> RunLog:
        """Read a log written by :meth:`to_npz`; ValueError for another file."""
        with np.load(Path(path), allow_pickle=False) as z:
            schema = str(z["schema"]) if "schema" in z.files else None
            if schema != LOG_SCHEMA:
                raise ValueError(f"{path}: not a run log (schema {schema!r}, want {LOG_SCHEMA!r})")
            data = {f.name: z[f.name] for f in fields(cls)}
            reason_set = z["status_reason_set"]
        data["status_state"] = tuple(str(s) for s in data["status_state"])
        data["status_reason"] = tuple(
            str(r) if ok else None for r, ok in zip(data["status_reason"], reason_set, strict=True)
        )
        return cls(**data)


# --------------------------------------------------------------------------------------------
# pure metrics


def _polyline(polyline: ArrayLike) -> FloatArray:
    """(P, 2) points without consecutive duplicates; ValueError when empty or not finite."""
    line = np.asarray(polyline, dtype=np.float64).reshape(-1, 2)
    if line.shape[0] == 0:
        raise ValueError("the polyline has no point")
    if not np.isfinite(line).all():
        raise ValueError("the polyline has non-finite points")
    keep = np.ones(line.shape[0], dtype=bool)
    keep[1:] = np.any(np.diff(line, axis=0) != 0.0, axis=1)
    return line[keep]


def lateral_errors(
    points: ArrayLike, polyline: ArrayLike, *, extend_ends: bool = False
) -> FloatArray:
    """Signed distance (N,) of points (N, 2) to a polyline (M, 2): positive left of it.

    The distance is to the nearest segment (the first of equal ones); its sign is the side of
    that segment's direction the point lies on (0 on the line counts as left). With
    ``extend_ends`` the first segment extends backwards and the last forwards as lines, so
    points behind the start or past the end measure their perpendicular offset only.
    Consecutive duplicate vertices are dropped; a polyline of one point gives the (unsigned)
    distance to it. Non-finite points give NaN.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    line = _polyline(polyline)
    if line.shape[0] == 1:
        return np.asarray(np.linalg.norm(p - line[0], axis=1), dtype=np.float64)
    a, d = line[:-1], np.diff(line, axis=0)  # (G, 2) segment starts and directions
    length2 = np.einsum("gi,gi->g", d, d)
    lo = np.zeros(a.shape[0])
    hi = np.ones(a.shape[0])
    if extend_ends:
        lo[0], hi[-1] = -np.inf, np.inf
    out = np.empty(p.shape[0], dtype=np.float64)
    for i0 in range(0, p.shape[0], _CHUNK):
        pc = p[i0 : i0 + _CHUNK]
        rel = pc[:, None, :] - a[None, :, :]  # (n, G, 2)
        t = np.clip(np.einsum("ngi,gi->ng", rel, d) / length2, lo, hi)
        off = rel - t[..., None] * d  # point minus its foot on each segment
        dist = np.hypot(off[..., 0], off[..., 1])  # (n, G)
        k = np.argmin(np.where(np.isnan(dist), np.inf, dist), axis=1)
        rows = np.arange(pc.shape[0])
        cross = d[k, 0] * rel[rows, k, 1] - d[k, 1] * rel[rows, k, 0]
        best = dist[rows, k]
        out[i0 : i0 + pc.shape[0]] = np.where(cross < 0.0, -best, best)
    return out


def arc_length(points: ArrayLike, start: ArrayLike, heading: float) -> FloatArray:
    """s (N,) of points (N, 2) along the heading from the start: (p - start) . (cos, sin)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    d = np.array([math.cos(heading), math.sin(heading)])
    return np.asarray((p - np.asarray(start, dtype=np.float64).reshape(2)) @ d, dtype=np.float64)


def period_stats(t: ArrayLike) -> dict[str, float | int | None]:
    """Rate and period statistics of event times ``t`` (n,) in s.

    Keys: ``count`` (finite times), ``rate_hz`` ((n - 1) / (t_last - t_first)), and the periods
    between consecutive (sorted) times in ms: ``period_mean_ms``, ``period_p50_ms``,
    ``period_p99_ms`` (numpy's linear percentiles), ``period_max_ms``, ``period_std_ms``
    (population). Values that need two times (or a non-zero span) are None.
    """
    ts = np.sort(np.asarray(t, dtype=np.float64).reshape(-1))
    ts = ts[np.isfinite(ts)]
    out: dict[str, float | int | None] = {
        "count": int(ts.size),
        "rate_hz": None,
        "period_mean_ms": None,
        "period_p50_ms": None,
        "period_p99_ms": None,
        "period_max_ms": None,
        "period_std_ms": None,
    }
    if ts.size < 2:
        return out
    span = float(ts[-1] - ts[0])
    dt = 1e3 * np.diff(ts)
    out["rate_hz"] = (ts.size - 1) / span if span > 0.0 else None
    out["period_mean_ms"] = float(np.mean(dt))
    out["period_p50_ms"] = float(np.percentile(dt, 50.0))
    out["period_p99_ms"] = float(np.percentile(dt, 99.0))
    out["period_max_ms"] = float(np.max(dt))
    out["period_std_ms"] = float(np.std(dt))
    return out


def target_indices(
    t: ArrayLike, status_t: ArrayLike, status_target_index: ArrayLike, n_configurations: int
) -> NDArray[np.intp]:
    """Target configuration index (N,) at times ``t`` (N,): the ``status_target_index`` of the
    latest status (S,) received at or before each time (step-hold), 0 before the first status
    (and without any), clipped to [0, n_configurations - 1]."""
    tq = np.asarray(t, dtype=np.float64).reshape(-1)
    st = np.asarray(status_t, dtype=np.float64).reshape(-1)
    idx = np.asarray(status_target_index, dtype=np.int64).reshape(-1)
    if n_configurations < 1:
        raise ValueError("a plan has at least one configuration")
    if st.size == 0:
        return np.zeros(tq.size, dtype=np.intp)
    order = np.argsort(st, kind="stable")
    k = np.searchsorted(st[order], tq, side="right") - 1
    held = np.where(k >= 0, idx[order][np.maximum(k, 0)], 0)
    return np.clip(held, 0, n_configurations - 1).astype(np.intp)


def sample_and_hold(t: ArrayLike, source_t: ArrayLike, values: ArrayLike) -> FloatArray:
    """``values`` (K, ...) of the latest source time (K,) at or before each ``t`` (N,):
    (N, ...), NaN before the first source time."""
    tq = np.asarray(t, dtype=np.float64).reshape(-1)
    st = np.asarray(source_t, dtype=np.float64).reshape(-1)
    v = np.asarray(values, dtype=np.float64)
    out = np.full((tq.size, *v.shape[1:]), np.nan)
    if st.size == 0:
        return out
    order = np.argsort(st, kind="stable")
    k = np.searchsorted(st[order], tq, side="right") - 1
    ok = k >= 0
    out[ok] = v[order][k[ok]]
    return out


# --------------------------------------------------------------------------------------------
# analysis


@dataclass(frozen=True, eq=False)
class RunAnalysis:
    """A log seen against its plan (M configurations, n used poses of N received)."""

    plan_q: FloatArray  # (M, NQ) the plan's configurations
    plan_s: FloatArray  # (M,) their s (m)
    start: FloatArray  # (2,) the plan's start
    heading: float  # rad
    reference: FloatArray  # (P, 2) the O polyline lateral errors are measured from
    poses_received: int  # N
    pose_t: FloatArray  # (n,) times of the used (valid) poses
    origin: FloatArray  # (n, 3) tracked O = S_middle,2
    yaw: FloatArray  # (n,) rad
    pitch: FloatArray  # (n,)
    roll: FloatArray  # (n,)
    s: FloatArray  # (n,) tracked O's s along the heading
    lateral: FloatArray  # (n,) signed lateral deviation (m), left positive
    target: NDArray[np.intp]  # (n,) target configuration index at each pose
    yaw_error: FloatArray  # (n,) measured - target, wrapped (rad)
    pitch_error: FloatArray  # (n,)
    roll_error: FloatArray  # (n,)
    flipper_lag: FloatArray  # (J, 4) measured - last command (rad), NaN before any command

    @property
    def n_configurations(self) -> int:
        return int(self.plan_q.shape[0])


def _usable_poses(log: RunLog) -> BoolArray:
    q = log.pose_quaternion
    finite = np.isfinite(log.pose_position).all(axis=1) & np.isfinite(q).all(axis=1)
    finite &= np.isfinite(log.pose_t)
    norm = np.linalg.norm(np.where(np.isfinite(q), q, 0.0), axis=1)
    return log.pose_valid & finite & (np.abs(norm - 1.0) <= QUATERNION_TOLERANCE)


def _reference(plan_q: FloatArray, heading: float, step: float) -> FloatArray:
    line = _polyline(plan_q[:, OX : OY + 1])
    if line.shape[0] == 1:  # one configuration: the heading through it
        d = np.array([math.cos(heading), math.sin(heading)])
        line = np.stack([line[0], line[0] + max(step, 1e-3) * d])
    return line


def analyse_run(plan_doc: Mapping[str, Any], log: RunLog, robot: RobotModel) -> RunAnalysis:
    """The arrays behind the summary and the figures (no files). The plan document must be a
    valid plan (``shared.plan_io.validate_plan``)."""
    configurations = plan_doc["configurations"]
    plan_q = dicts_to_configurations(configurations)
    plan_s = np.array([float(c["s"]) for c in configurations], dtype=np.float64)
    start = np.asarray(plan_doc["start"], dtype=np.float64).reshape(2)
    heading = float(plan_doc["heading"])
    reference = _reference(plan_q, heading, float(plan_doc.get("step", 0.015)))

    use = _usable_poses(log)
    order = np.argsort(log.pose_t[use], kind="stable")
    t = log.pose_t[use][order]
    if t.size:
        origin, yaw, pitch, roll = base_from_rigid_body(
            log.pose_position[use][order], log.pose_quaternion[use][order], robot
        )
    else:
        origin, yaw, pitch, roll = np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0)
    target = target_indices(t, log.status_t, log.status_target_index, plan_q.shape[0])
    tq = plan_q[target] if t.size else np.zeros((0, NQ))
    lag = log.state_flippers - sample_and_hold(log.state_t, log.command_t, log.command_flippers)
    return RunAnalysis(
        plan_q=plan_q,
        plan_s=plan_s,
        start=start,
        heading=heading,
        reference=reference,
        poses_received=int(log.pose_t.size),
        pose_t=t,
        origin=origin,
        yaw=yaw,
        pitch=pitch,
        roll=roll,
        s=arc_length(origin[:, :2], start, heading),
        lateral=lateral_errors(origin[:, :2], reference, extend_ends=True),
        target=target,
        yaw_error=wrap_angle(yaw - tq[:, YAW]),
        pitch_error=pitch - tq[:, PITCH],
        roll_error=roll - tq[:, ROLL],
        flipper_lag=lag,
    )


# --------------------------------------------------------------------------------------------
# summary


def _num(v: float | np.floating[Any] | None) -> float | None:
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _extreme(a: FloatArray, pick: Any) -> float | None:
    """``pick`` (np.min or np.max) of the finite values of ``a``; None when there are none."""
    a = a[np.isfinite(a)]
    return float(pick(a)) if a.size else None


def _outside_limits(a: RunAnalysis, robot: RobotModel) -> BoolArray:
    """(n,) whether each used pose's pitch or roll is beyond the robot's limits."""
    lim = robot.limits
    return (
        (a.pitch < lim.pitch_min)
        | (a.pitch > lim.pitch_max)
        | (a.roll < lim.roll_min)
        | (a.roll > lim.roll_max)
    )


def _attitude_error_over_warn(a: RunAnalysis) -> BoolArray:
    """(n,) whether each used pose's pitch or roll error exceeds ``ATTITUDE_ERROR_WARN``."""
    return (np.abs(a.pitch_error) > ATTITUDE_ERROR_WARN) | (
        np.abs(a.roll_error) > ATTITUDE_ERROR_WARN
    )


def _time_where(t: FloatArray, flag: BoolArray) -> float:
    """The time (s) ``flag`` (n,) held over the samples at times ``t`` (n,): each flagged
    sample counts until the next sample (the last one, zero), for at most three median
    periods (a gap in the samples, the tracking lost, is not counted)."""
    if t.size < 2:
        return 0.0
    dt = np.diff(t)
    dt = np.minimum(dt, 3.0 * float(np.median(dt)))
    return float(dt[flag[:-1]].sum())


def attitude_warnings(summary: Mapping[str, Any], robot: RobotModel) -> list[str]:
    """The report's warnings about the tracked attitude (see the module docstring)."""
    out = []
    lim = robot.limits
    if summary.get("attitude_outside_limits_s"):
        out.append(
            f"the tracked pitch or roll was beyond the robot's limits for "
            f"{summary['attitude_outside_limits_s']:.2f} s (pitch "
            f"{math.degrees(summary['min_pitch']):.1f} to {math.degrees(summary['max_pitch']):.1f}"
            f" deg against {math.degrees(lim.pitch_min):.0f} to {math.degrees(lim.pitch_max):.0f};"
            f" roll {math.degrees(summary['min_roll']):.1f} to "
            f"{math.degrees(summary['max_roll']):.1f} deg against "
            f"{math.degrees(lim.roll_min):.0f} to {math.degrees(lim.roll_max):.0f}):"
            " see orientation.png"
        )
    if summary.get("attitude_error_over_warn_s"):
        out.append(
            f"the tracked pitch or roll was more than {math.degrees(ATTITUDE_ERROR_WARN):.0f} deg"
            f" off the plan's for {summary['attitude_error_over_warn_s']:.2f} s (pitch error up"
            f" to {math.degrees(summary['max_pitch_error']):.1f} deg, roll error up to "
            f"{math.degrees(summary['max_roll_error']):.1f} deg): see orientation.png"
        )
    return out


def _max_abs(a: FloatArray) -> float | None:
    a = np.abs(a[np.isfinite(a)])
    return float(a.max()) if a.size else None


def _rms(a: FloatArray) -> float | None:
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a * a))) if a.size else None


def _stop_reasons(log: RunLog) -> list[str]:
    seen: list[str] = []
    for i in np.argsort(log.status_t, kind="stable"):
        r = log.status_reason[int(i)]
        if r and r not in seen:
            seen.append(r)
    return seen


def _final_state(log: RunLog) -> str | None:
    if not log.status_state:
        return None
    return log.status_state[int(np.argsort(log.status_t, kind="stable")[-1])]


def _drive_duration(log: RunLog) -> float | None:
    """From the first command driving the tracks to the first done/stopped status after it
    (or the log's end)."""
    moving = (np.abs(log.command_track_left) > MOVING_SPEED) | (
        np.abs(log.command_track_right) > MOVING_SPEED
    )
    moving &= np.isfinite(log.command_t)
    if not moving.any():
        return None
    t0 = float(np.min(log.command_t[moving]))
    ends = [
        float(t)
        for t, s in zip(log.status_t, log.status_state, strict=True)
        if s in (STATE_DONE, STATE_STOPPED) and t >= t0
    ]
    t1 = min(ends) if ends else log.end_time()
    return None if t1 is None else max(0.0, t1 - t0)


def _prefixed(prefix: str, stats: Mapping[str, Any]) -> dict[str, Any]:
    return {f"{prefix}_{k}": v for k, v in stats.items()}


def run_summary(
    plan_doc: Mapping[str, Any],
    log: RunLog,
    robot: RobotModel,
    *,
    final_tolerance: float = DEFAULT_FINAL_TOLERANCE,
    corridor: float = DEFAULT_CORRIDOR,
    analysis: RunAnalysis | None = None,
    follower_states: bool = True,
) -> dict[str, Any]:
    """The run's summary (JSON-ready: numbers, None where undefined); see the module docstring
    for ``success``. Lengths in m, angles in rad, periods in ms, rates in Hz.

    ``follower_states`` False: the log's follower reported no done / stopped states (the
    authors' runs): those two checks are None and ``success`` is the others alone."""
    a = analysis if analysis is not None else analyse_run(plan_doc, log, robot)
    states = set(log.status_state)
    last_o = a.plan_q[-1, OX : OZ + 1]
    if a.pose_t.size:
        final = a.origin[-1]
        final_error: float | None = float(np.linalg.norm(final - last_o))
        final_error_xy: float | None = float(np.linalg.norm(final[:2] - last_o[:2]))
        final_s: float | None = float(a.s[-1])
    else:
        final_error = final_error_xy = final_s = None
    max_lateral = _max_abs(a.lateral)
    checks: dict[str, bool | None] = {
        "reached_done": STATE_DONE in states if follower_states else None,
        "never_stopped": STATE_STOPPED not in states if follower_states else None,
        "final_position": final_error is not None and final_error <= final_tolerance,
        "corridor": max_lateral is not None and max_lateral <= corridor,
    }
    start, end = log.start_time(), log.end_time()
    final_target = None
    if log.status_target_index.size:
        final_target = int(log.status_target_index[np.argsort(log.status_t, kind="stable")[-1]])
    summary: dict[str, Any] = {
        "schema": SUMMARY_SCHEMA,
        "success": all(v for v in checks.values() if v is not None),
        "checks": checks,
        "final_state": _final_state(log),
        "stop_reasons": _stop_reasons(log),
        "duration": None if start is None or end is None else end - start,
        "drive_duration": _drive_duration(log),
        "configurations": a.n_configurations,
        "final_target_index": final_target,
        "plan_length": float(a.plan_s[-1] - a.plan_s[0]),
        "final_s": final_s,
        "final_position_error": final_error,
        "final_position_error_xy": final_error_xy,
        "final_lateral_error": float(a.lateral[-1]) if a.lateral.size else None,
        "max_lateral_error": max_lateral,
        "rms_lateral_error": _rms(a.lateral),
        "max_pitch_error": _max_abs(a.pitch_error),
        "max_roll_error": _max_abs(a.roll_error),
        "max_yaw_error": _max_abs(a.yaw_error),
        "rms_pitch_error": _rms(a.pitch_error),
        "rms_roll_error": _rms(a.roll_error),
        "rms_yaw_error": _rms(a.yaw_error),
        "max_flipper_lag": _max_abs(a.flipper_lag.reshape(-1)),
        "min_pitch": _extreme(a.pitch, np.min),
        "max_pitch": _extreme(a.pitch, np.max),
        "min_roll": _extreme(a.roll, np.min),
        "max_roll": _extreme(a.roll, np.max),
        "attitude_outside_limits_s": _time_where(a.pose_t, _outside_limits(a, robot)),
        "attitude_error_over_warn_s": _time_where(a.pose_t, _attitude_error_over_warn(a)),
        "poses": a.poses_received,
        "valid_poses": int(a.pose_t.size),
        **_prefixed("pose", period_stats(log.pose_t)),
        "commands": int(log.command_t.size),
        **_prefixed("command", period_stats(log.command_t)),
        "state_rate_hz": period_stats(log.state_t)["rate_hz"],
        "statuses": len(log.status_state),
        "final_tolerance": float(final_tolerance),
        "corridor": float(corridor),
    }
    summary.pop("pose_count")
    summary.pop("command_count")
    return _jsonable(summary, "summary")


def _jsonable(v: Any, where: str) -> Any:
    """``v`` with numpy scalars and arrays as Python values and non-finite floats as None."""
    if v is None or isinstance(v, bool | str):
        return v
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        return _num(v)
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist(), where)
    if isinstance(v, Mapping):
        out = {}
        for k, x in v.items():
            if not isinstance(k, str):
                raise TypeError(f"{where}: keys must be strings, got {k!r}")
            out[k] = _jsonable(x, f"{where}.{k}")
        return out
    if isinstance(v, list | tuple):
        return [_jsonable(x, f"{where}[{i}]") for i, x in enumerate(v)]
    raise TypeError(f"{where}: not JSON serialisable: {type(v).__name__}")


# --------------------------------------------------------------------------------------------
# figures


def save_figure(fig: Figure, path: Path) -> None:
    """Render ``fig`` to ``path`` as PNG, atomically."""
    tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp.png"
    try:
        FigureCanvasAgg(fig)
        fig.savefig(tmp, dpi=DPI, format="png")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _legend(ax: Axes, **kwargs: Any) -> None:
    """A legend when the axes hold labelled artists."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, **kwargs)


def _no_data(ax: Axes, what: str) -> None:
    ax.text(
        0.5,
        0.5,
        f"no {what}",
        transform=ax.transAxes,
        ha="center",
        va="center",
        fontsize=11,
        color="0.45",
    )


def _transitions(log: RunLog) -> list[tuple[float, str]]:
    """(time, state) where the follower's state changes, in time order."""
    out: list[tuple[float, str]] = []
    last: str | None = None
    for i in np.argsort(log.status_t, kind="stable"):
        s = log.status_state[int(i)]
        if s != last:
            out.append((float(log.status_t[int(i)]), s))
            last = s
    return out


def _state_colour(state: str) -> str:
    return {STATE_DONE: "tab:green", STATE_STOPPED: TARGET_COLOUR}.get(state, "0.55")


def _mark_states(axes: Sequence[Axes], log: RunLog, *, label_on: Axes | None) -> None:
    """Vertical lines at the follower's state changes (red: stopped, green: done)."""
    for t, state in _transitions(log):
        colour = _state_colour(state)
        for ax in axes:
            ax.axvline(t, color=colour, lw=0.9, ls=":", alpha=0.9, zorder=1)
        if label_on is not None:
            label_on.text(
                t,
                0.02,
                f" {state}",
                transform=label_on.get_xaxis_transform(),
                rotation=90,
                va="bottom",
                ha="left",
                fontsize=7,
                color=colour,
                bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.7, "pad": 0.5},
            )


def _headline(summary: Mapping[str, Any], plan_doc: Mapping[str, Any]) -> str:
    ok = "SUCCESS" if summary["success"] else "FAILED"
    failed = [k for k, v in summary["checks"].items() if v is False]
    if failed:
        ok += " (" + ", ".join(failed) + ")"
    moot = [k for k, v in summary["checks"].items() if v is None]
    if moot:
        ok += " (not applicable: " + ", ".join(moot) + ")"
    reasons = summary["stop_reasons"]
    if reasons:
        ok += "; stop reasons: " + ", ".join(reasons)

    def mm(key: str) -> str:
        v = summary.get(key)
        return "-" if v is None else f"{1e3 * v:.1f} mm"

    return (
        f"run on {plan_doc['map']['source']}: {ok}\n"
        f"final state {summary['final_state'] or '-'}, final O error {mm('final_position_error')}, "
        f"max |lateral| {mm('max_lateral_error')}, rms {mm('rms_lateral_error')}"
    )


def _corridor_path(line: FloatArray, half_width: float) -> MplPath:
    """The band within ``half_width`` of a polyline (P >= 2) as one path: a rectangle per
    segment and a disc per vertex, all clockwise, so the nonzero fill shades their union."""
    ring = np.linspace(0.0, -2.0 * math.pi, 49)[:-1]  # clockwise
    disc = half_width * np.stack([np.cos(ring), np.sin(ring)], axis=1)
    polygons: list[FloatArray] = [p + disc for p in line]
    for p0, p1 in zip(line[:-1], line[1:], strict=True):
        d = (p1 - p0) / np.linalg.norm(p1 - p0)
        n = half_width * np.array([-d[1], d[0]])  # left
        polygons.append(np.stack([p0 + n, p1 + n, p1 - n, p0 - n]))  # clockwise
    vertices: list[FloatArray] = []
    codes: list[Any] = []
    for poly in polygons:
        vertices += [poly, poly[:1]]
        codes += [MplPath.MOVETO] + [MplPath.LINETO] * (len(poly) - 1) + [MplPath.CLOSEPOLY]
    return MplPath(np.concatenate(vertices), codes)


def _figure_position(
    a: RunAnalysis, log: RunLog, summary: Mapping[str, Any], plan_doc: Mapping[str, Any]
) -> Figure:
    corridor, tol = float(summary["corridor"]), float(summary["final_tolerance"])
    fig = Figure(figsize=(12.0, 10.0), dpi=DPI, layout="constrained")
    fig.suptitle(_headline(summary, plan_doc), fontsize=11)
    top, lat, prog = fig.subplots(3, 1, height_ratios=[1.3, 1.0, 0.8])

    plan_xy = a.plan_q[:, OX : OY + 1]
    top.add_patch(
        PathPatch(
            _corridor_path(a.reference, corridor),
            facecolor=TARGET_COLOUR,
            alpha=0.1,
            lw=0,
            label=f"corridor ±{1e3 * corridor:.0f} mm",
        )
    )
    top.plot(
        plan_xy[:, 0],
        plan_xy[:, 1],
        color=TARGET_COLOUR,
        lw=1.5,
        marker="o",
        ms=3,
        label="plan: O of each configuration",
    )
    ring = np.linspace(0.0, 2.0 * math.pi, 73)
    top.plot(
        plan_xy[-1, 0] + tol * np.cos(ring),
        plan_xy[-1, 1] + tol * np.sin(ring),
        color=TARGET_COLOUR,
        lw=0.8,
        ls=":",
        label=f"final tolerance {1e3 * tol:.0f} mm",
    )
    if a.pose_t.size:
        o = a.origin
        top.plot(
            o[:, 0],
            o[:, 1],
            ls="none",
            marker=".",
            ms=2.5,
            color=MEASURED_COLOUR,
            label=f"tracked O = S_middle,2 ({a.pose_t.size} poses)",
        )
        top.plot(
            *o[0, :2], marker="o", ms=7, color="lime", mec="black", ls="none", label="first tracked"
        )
        top.plot(
            *o[-1, :2],
            marker="s",
            ms=7,
            color=MEASURED_COLOUR,
            mec="black",
            ls="none",
            label="last tracked",
        )
        stops = [t for t, s in _transitions(log) if s == STATE_STOPPED]
        if stops:
            k = min(int(np.searchsorted(a.pose_t, stops[0])), a.pose_t.size - 1)
            top.plot(
                *o[k, :2],
                marker="X",
                ms=12,
                color=TARGET_COLOUR,
                mec="white",
                ls="none",
                label="stopped",
            )
    else:
        _no_data(top, "valid pose")
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.set_title("top view: plan O path (red) and tracked O (blue)", fontsize=10)
    top.grid(True, alpha=0.3)
    top.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)

    lat.axhline(0.0, color=TARGET_COLOUR, lw=1.5, label="plan")
    for v in (corridor, -corridor):
        lat.axhline(1e3 * v, color=TARGET_COLOUR, lw=0.8, ls="--")
    lat.vlines(a.plan_s, 0.0, 0.04, transform=lat.get_xaxis_transform(), color="0.5", lw=0.8)
    if a.pose_t.size:
        lat.plot(
            a.s,
            1e3 * a.lateral,
            ls="-",
            lw=0.8,
            marker=".",
            ms=2.5,
            color=MEASURED_COLOUR,
            label="tracked O",
        )
    else:
        _no_data(lat, "valid pose")
    lat.set_xlabel("s along the heading (m); ticks: the plan's configurations")
    lat.set_ylabel("lateral (mm, left > 0)")
    lat.set_title(
        f"position bias: lateral deviation from the plan's O path (corridor ±"
        f"{1e3 * corridor:.0f} mm dashed)",
        fontsize=10,
    )
    lat.grid(True, alpha=0.3)
    lat.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)

    target_s = a.plan_s[a.target] if a.pose_t.size else np.zeros(0)
    if a.pose_t.size:
        prog.plot(a.pose_t, a.s, color=MEASURED_COLOUR, lw=1.2, label="tracked s")
        prog.plot(
            a.pose_t,
            target_s,
            color=TARGET_COLOUR,
            lw=1.0,
            drawstyle="steps-post",
            label="target configuration's s",
        )
    else:
        _no_data(prog, "valid pose")
    prog.axhline(a.plan_s[-1], color=TARGET_COLOUR, lw=0.8, ls="--", label="plan end")
    _mark_states([prog], log, label_on=prog)
    prog.set_xlabel("t (s since the run's start)")
    prog.set_ylabel("s (m)")
    prog.set_title("progress along the heading", fontsize=10)
    prog.grid(True, alpha=0.3)
    prog.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)
    return fig


def _figure_orientation(
    a: RunAnalysis, log: RunLog, summary: Mapping[str, Any], plan_doc: Mapping[str, Any]
) -> Figure:
    fig = Figure(figsize=(13.0, 9.0), dpi=DPI, layout="constrained")
    fig.suptitle(
        _headline(summary, plan_doc) + "\norientation: measured vs the target configuration "
        "(step-hold on the follower's target index)",
        fontsize=11,
    )
    axes = fig.subplots(3, 2, sharex=True)
    tq = a.plan_q[a.target] if a.pose_t.size else np.zeros((0, NQ))
    rows = (
        ("pitch", a.pitch, tq[:, PITCH], a.pitch_error, "> 0 nose down"),
        ("roll", a.roll, tq[:, ROLL], a.roll_error, "> 0 left up"),
        # measured yaw drawn next to the target (the wrapped error added to it): no 2 pi jumps
        ("yaw", tq[:, YAW] + a.yaw_error, tq[:, YAW], a.yaw_error, "ccw from +x"),
    )
    for (name, measured, target, error, note), (ax_v, ax_e) in zip(rows, axes, strict=True):
        if a.pose_t.size:
            ax_v.plot(
                a.pose_t, np.degrees(measured), color=MEASURED_COLOUR, lw=1.2, label="measured"
            )
            ax_v.plot(
                a.pose_t,
                np.degrees(target),
                color=TARGET_COLOUR,
                lw=1.2,
                drawstyle="steps-post",
                label="target",
            )
            ax_e.plot(
                a.pose_t, np.degrees(error), color=ERROR_COLOUR, lw=1.0, label="measured - target"
            )
            ax_e.axhline(0.0, color="0.3", lw=0.8)
        else:
            _no_data(ax_v, "valid pose")
            _no_data(ax_e, "valid pose")
        mx, rms = _max_abs(error), _rms(error)
        stats = "" if mx is None or rms is None else f": max {math.degrees(mx):.2f}, "
        stats += "" if mx is None or rms is None else f"rms {math.degrees(rms):.2f} deg"
        ax_v.set_title(f"{name} ({note})", fontsize=9)
        ax_e.set_title(f"{name} error{stats}", fontsize=9)
        ax_v.set_ylabel("deg")
        ax_e.set_ylabel("deg")
        for ax in (ax_v, ax_e):
            ax.grid(True, alpha=0.3)
            _legend(ax, loc="upper right")
    _mark_states(list(axes.ravel()), log, label_on=None)
    for ax in axes[0]:
        _mark_states([], log, label_on=ax)
    for ax in axes[-1]:
        ax.set_xlabel("t (s since the run's start)")
    return fig


def _status_times(log: RunLog, a: RunAnalysis) -> tuple[FloatArray, NDArray[np.intp]]:
    """Times and target indices of the plan's target as a step series over the log."""
    ts = np.sort(log.status_t[np.isfinite(log.status_t)])
    start, end = log.start_time(), log.end_time()
    lo = start if start is not None else 0.0
    hi = end if end is not None else lo
    grid = np.concatenate([[lo], ts, [hi]])
    return grid, target_indices(grid, log.status_t, log.status_target_index, a.n_configurations)


def _figure_flippers(
    a: RunAnalysis,
    log: RunLog,
    summary: Mapping[str, Any],
    plan_doc: Mapping[str, Any],
    robot: RobotModel,
) -> Figure:
    fig = Figure(figsize=(13.0, 8.0), dpi=DPI, layout="constrained")
    fig.suptitle(_headline(summary, plan_doc) + "\nflipper angles (tip up > 0)", fontsize=11)
    axes = fig.subplots(2, 2, sharex=True, sharey=True)
    grid_t, grid_k = _status_times(log, a)
    has_status = log.status_t.size > 0
    titles = ("front left", "front right", "rear left", "rear right")
    seen: list[FloatArray] = []
    for j, ax in enumerate(axes.ravel()):
        col = FLIPPERS[j]
        if log.command_t.size:
            ax.plot(
                log.command_t,
                np.degrees(log.command_flippers[:, j]),
                color=COMMAND_COLOUR,
                lw=1.4,
                drawstyle="steps-post",
                label="commanded",
            )
        if log.state_t.size:
            ax.plot(
                log.state_t,
                np.degrees(log.state_flippers[:, j]),
                color=MEASURED_COLOUR,
                lw=1.0,
                label="measured",
            )
        if has_status:
            ax.plot(
                grid_t,
                np.degrees(a.plan_q[grid_k, col]),
                color=TARGET_COLOUR,
                lw=1.0,
                ls="--",
                drawstyle="steps-post",
                label="plan target",
            )
        if not (log.command_t.size or log.state_t.size):
            _no_data(ax, "servo command or state")
        for v in (robot.limits.flipper_min, robot.limits.flipper_max):
            ax.axhline(math.degrees(v), color="0.4", lw=0.8, ls="--", alpha=0.7)
        seen.append(np.degrees(log.command_flippers[:, j]))
        seen.append(np.degrees(log.state_flippers[:, j]))
        seen.append(np.degrees(a.plan_q[:, col]))
        lag = _max_abs(a.flipper_lag[:, j])
        extra = "" if lag is None else f"; max |measured - commanded| {math.degrees(lag):.1f} deg"
        ax.set_title(f"{FLIPPER_NAMES[j]} ({titles[j]}){extra}", fontsize=9)
        ax.set_ylabel("deg")
        ax.grid(True, alpha=0.3)
        _legend(ax, loc="upper right")
    _mark_states(list(axes.ravel()), log, label_on=None)
    for ax in axes[0]:
        _mark_states([], log, label_on=ax)
    data = np.concatenate(seen)
    data = data[np.isfinite(data)]
    if data.size:  # the data, not the whole range between the limits (shared y axis)
        axes[0, 0].set_ylim(float(data.min()) - 5.0, float(data.max()) + 5.0)
    for ax in axes[-1]:
        ax.set_xlabel("t (s since the run's start); limits dashed grey")
    return fig


def _rate_line(summary: Mapping[str, Any], stream: str) -> str:
    """'100.0 Hz, period p50 / p99 / max 10.0 / 12.8 / 13.5 ms, std 1.1 ms' or ''."""
    rate = summary.get(f"{stream}_rate_hz")
    if rate is None:
        return ""
    p = [summary.get(f"{stream}_period_{k}_ms") for k in ("p50", "p99", "max", "std")]
    periods = " / ".join("-" if v is None else f"{v:.1f}" for v in p[:3])
    std = "-" if p[3] is None else f"{p[3]:.1f}"
    return f"{rate:.1f} Hz, period p50 / p99 / max {periods} ms, std {std} ms"


def _padded_ylim(ax: Axes, series: Sequence[FloatArray], pad: float) -> None:
    """y limits around the finite data and 0, ``pad`` of the range to spare."""
    data = np.concatenate([np.asarray(x, dtype=np.float64).reshape(-1) for x in series] + [[0.0]])
    data = data[np.isfinite(data)]
    lo, hi = float(data.min()), float(data.max())
    margin = pad * (hi - lo) if hi > lo else 0.01
    ax.set_ylim(lo - margin, hi + margin)


def _figure_tracks(
    log: RunLog, summary: Mapping[str, Any], plan_doc: Mapping[str, Any], robot: RobotModel
) -> Figure:
    fig = Figure(figsize=(13.0, 9.0), dpi=DPI, layout="constrained")
    rates = _rate_line(summary, "command")
    fig.suptitle(
        _headline(summary, plan_doc)
        + "\ntrack surface speeds"
        + (f"; servo commands {rates}" if rates else ""),
        fontsize=11,
    )
    axes = fig.subplots(3, 1, sharex=True, height_ratios=[1.0, 1.0, 0.8])
    vmax = robot.limits.track_speed_max
    cmd_diff = log.command_track_right - log.command_track_left
    meas_diff = log.state_track_right - log.state_track_left
    panels = (
        ("left track", log.command_track_left, log.state_track_left),
        ("right track", log.command_track_right, log.state_track_right),
        ("right - left (steering: > 0 turns left)", cmd_diff, meas_diff),
    )
    for ax, (title, cmd, meas) in zip(axes, panels, strict=True):
        if log.command_t.size:
            ax.plot(
                log.command_t,
                cmd,
                color=COMMAND_COLOUR,
                lw=1.4,
                drawstyle="steps-post",
                label="commanded",
            )
        if log.state_t.size:
            ax.plot(log.state_t, meas, color=MEASURED_COLOUR, lw=1.0, label="measured")
        if not (log.command_t.size or log.state_t.size):
            _no_data(ax, "servo command or state")
        ax.axhline(0.0, color="0.3", lw=0.6)
        _padded_ylim(ax, [cmd, meas], 0.1)
        ax.set_title(title, fontsize=9)
        ax.set_ylabel("m/s")
        ax.grid(True, alpha=0.3)
        _legend(ax, loc="upper right")
    for ax in axes[:2]:
        for v in (vmax, -vmax):  # visible when the data come near the limit
            ax.axhline(v, color="0.4", lw=0.8, ls="--", alpha=0.7)
        ax.set_title(ax.get_title() + f" (limit ±{vmax:g} m/s dashed, when in view)", fontsize=9)
    _mark_states(list(axes), log, label_on=axes[0])
    axes[-1].set_xlabel("t (s since the run's start)")
    return fig


# --------------------------------------------------------------------------------------------
# the plan figure


def _plan_map(
    plan_doc: Mapping[str, Any], emap: ElevationMap | None, warnings: list[str]
) -> ElevationMap | None:
    """The inflated map for the plan figure: ``emap`` or the plan's map rebuilt from its
    source (checked against the plan's sha256), inflated by the plan's radius."""
    from shared.inflation import inflate_map
    from shared.maps import load_map

    m = plan_doc["map"]
    if emap is None:
        try:
            start = tuple(float(v) for v in plan_doc["start"])
            goal = tuple(float(v) for v in plan_doc["goal"])
            emap = load_map(str(m["source"]), (start[0], start[1]), (goal[0], goal[1]))
        except (OSError, ValueError) as exc:
            warnings.append(f"plan.png: the plan's map {m['source']!r} cannot be loaded: {exc}")
            return None
        if emap.sha256() != m["sha256"]:
            warnings.append(
                f"plan.png: the map rebuilt from {m['source']!r} is not the plan's (sha256 "
                "differs); figure not drawn"
            )
            return None
    elif emap.sha256() != m["sha256"]:
        warnings.append("plan.png: the given map is not the plan's (sha256 differs); drawn on it")
    try:
        return inflate_map(emap, float(plan_doc["radius"]))
    except ValueError as exc:
        warnings.append(f"plan.png: cannot inflate the map: {exc}")
        return None


def _plan_title(plan_doc: Mapping[str, Any]) -> str:
    (sx, sy), (gx, gy) = plan_doc["start"], plan_doc["goal"]
    return (
        f"plan {plan_doc['map']['source']}: start ({sx:g}, {sy:g}) -> goal ({gx:g}, {gy:g}), "
        f"step {float(plan_doc['step']):g} m"
    )


def _write_plan_figure(
    path: Path,
    plan_doc: Mapping[str, Any],
    robot: RobotModel,
    emap: ElevationMap | None,
    warnings: list[str],
) -> bool:
    from shared.figures import build_figure

    inflated = _plan_map(plan_doc, emap, warnings)
    if inflated is None:
        return False
    tol = float(plan_doc.get("planner", {}).get("tol", 0.002))
    fig = build_figure(
        inflated,
        robot,
        list(plan_doc["configurations"]),
        title=_plan_title(plan_doc),
        tol=tol,
        heading=float(plan_doc["heading"]),
    )
    save_figure(fig, path)
    return True


# --------------------------------------------------------------------------------------------
# the report


def write_run_report(
    plan_doc: dict[str, Any],
    log: RunLog,
    robot: RobotModel,
    out_dir: str | os.PathLike[str],
    *,
    extra: dict[str, Any] | None = None,
    final_tolerance: float = DEFAULT_FINAL_TOLERANCE,
    corridor: float = DEFAULT_CORRIDOR,
    emap: ElevationMap | None = None,
    save_log: bool = False,
    follower_states: bool = True,
) -> dict[str, Any]:
    """Write the run report into ``out_dir`` (created if missing) and return its summary.

    Files: ``plan.json`` (the plan), ``plan.png`` (the plan figure, on ``emap`` or the plan's
    map rebuilt from its source; skipped with a warning when neither is available),
    ``position.png``, ``orientation.png``, ``flippers.png``, ``tracks.png``, ``summary.json``
    and, with ``save_log``, ``run_log.npz``. Each file is written atomically.

    The summary is :func:`run_summary` plus ``figures`` (the PNG files written), ``warnings``
    and the entries of ``extra`` (JSON-ready values; NaN becomes null). A key of ``extra``
    that the summary computes itself is a ValueError, raised before anything is written, as is
    an invalid plan (``shared.plan_io.PlanFileError``).
    """
    validate_plan(plan_doc)
    extra_clean = _jsonable(dict(extra or {}), "extra")
    analysis = analyse_run(plan_doc, log, robot)
    summary = run_summary(
        plan_doc,
        log,
        robot,
        final_tolerance=final_tolerance,
        corridor=corridor,
        analysis=analysis,
        follower_states=follower_states,
    )
    clash = sorted((set(summary) | {"figures", "warnings"}) & set(extra_clean))
    if clash:
        raise ValueError(f"extra: keys {clash} are computed by the report")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    write_json_atomic(out / "plan.json", plan_doc)
    warnings: list[str] = attitude_warnings(summary, robot)
    figures: list[str] = []
    if _write_plan_figure(out / "plan.png", plan_doc, robot, emap, warnings):
        figures.append("plan.png")
    for name, fig in (
        ("position.png", _figure_position(analysis, log, summary, plan_doc)),
        ("orientation.png", _figure_orientation(analysis, log, summary, plan_doc)),
        ("flippers.png", _figure_flippers(analysis, log, summary, plan_doc, robot)),
        ("tracks.png", _figure_tracks(log, summary, plan_doc, robot)),
    ):
        save_figure(fig, out / name)
        figures.append(name)
    if save_log:
        log.to_npz(out / "run_log.npz")
    for w in warnings:  # the callers show them (flipper demo, flipper report)
        _logger.info("%s", w)
    summary = {**summary, "figures": figures, "warnings": warnings, **extra_clean}
    write_json_atomic(out / "summary.json", summary)
    return summary
