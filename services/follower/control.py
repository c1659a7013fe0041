"""The follower's control law (METHOD section 6) as pure functions: inputs in, outputs out.

No clocks, no I/O: every time is an argument (the receiver's seconds on its clock,
``shared.clock``), every result is returned. The Zenoh loop that feeds these functions lives
elsewhere; it calls

- :func:`follow_plan_from_doc` once per plan, :func:`check_start` before starting,
  :func:`initial_state` when the run starts;
- :func:`control_step` once per new tracked pose (with the newest servo state), publishing
  ``StepOutput.command`` and keeping ``StepOutput.state``;
- :func:`check_timeouts` from its timer, and :func:`stop` with the reason it returns (or with
  :data:`STOP_CANCELLED` when an operator cancels), then :func:`hold_command`.

Phases: ``preparing`` (tracks 0, flippers rate-limited to configuration 0's angles until the
measured ones are within ``flipper_ready_tolerance``), ``following`` (keep the target
configuration's yaw, command its flippers, advance the target when S_middle,2 passes it),
``done`` (the end of the path: tracks 0) and ``stopped`` (tracks 0, flippers held, a reason).

Every stop reason is ``"<code>: <message>"`` with ``<code>`` one of :data:`STOP_CODES`
(:func:`reason_code` gives it back), e.g. ``"pose_jump: 7.2 cm between consecutive poses
(limit 5.0 cm)"``.

Pitch compensation (METHOD 6). Pitching by theta rolls the rear wheel along the ground, moving
S2 by about theta * r along x_B (nose up, theta < 0, moves it back); the skeleton model the
planner used pivots about S2 instead. A plan's configuration is geometry, though: the planner
placed S2 at ``s`` along the heading and found the pitch from the contacts there, and the real
robot touching the terrain that way has its S2 at the same place, however it got there. The
tracked pose gives the real S2, so the progress along the path that can be compared with the
plan's ``s`` is the measured S2, rolled distance included; compensating, "as the paper says",
means driving on until the measured S2 reaches the target (making up the distance the wheel
rolled back), never crediting the roll back as progress. ``pitch_compensation = true`` (the
default) does exactly that. With ``false`` the follower reproduces the skeleton model's
assumption: it subtracts the rolled distance ``(theta - theta_start) * r`` along x_B from the
measured S2, i.e. it counts only what the tracks drove, and so reaches every configuration
after a pitch change off by that distance (an ablation, to measure the effect).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.deployment import FollowerConfig
from shared.kinematics import FLIPPER_NAMES, FLIPPERS, NQ, OX, OY, YAW, rotation
from shared.plan_io import dicts_to_configurations
from shared.pose import PoseError, base_from_rigid_body_scalar, wrap_angle
from shared.robot import RobotModel, robot_from_dict

FloatArray = NDArray[np.float64]

__all__ = [
    "EVENT_ADVANCED",
    "EVENT_DONE",
    "EVENT_FOLLOWING",
    "EVENT_STOPPED",
    "PHASES",
    "STOP_CODES",
    "Command",
    "FollowPlan",
    "FollowerState",
    "PathLine",
    "PoseSample",
    "ServoSample",
    "StepOutput",
    "check_start",
    "check_timeouts",
    "control_step",
    "follow_plan_from_doc",
    "hold_command",
    "initial_state",
    "lateral_offset",
    "pose_sample",
    "progress",
    "progress_point",
    "rate_limit",
    "reason_code",
    "stop",
    "track_speeds",
]

# --------------------------------------------------------------------------------------------
# names shared with status messages and tests

PREPARING = "preparing"
FOLLOWING = "following"
DONE = "done"
STOPPED = "stopped"
PHASES = (PREPARING, FOLLOWING, DONE, STOPPED)
ACTIVE_PHASES = (PREPARING, FOLLOWING)
"""Phases in which the robot is under control: timeouts and stop checks apply."""

STOP_POSE_INVALID = "pose_invalid"
STOP_POSE_JUMP = "pose_jump"
STOP_POSE_FROZEN = "pose_frozen"
STOP_POSE_STALE = "pose_stale"
STOP_SERVO_STALE = "servo_stale"
STOP_SERVO_ERROR = "servo_error"
STOP_FLIPPER_STUCK = "flipper_stuck"
STOP_CORRIDOR = "corridor"
STOP_PREPARE_TIMEOUT = "prepare_timeout"
STOP_START_POSITION = "start_position"
STOP_START_YAW = "start_yaw"
STOP_ROBOT_MISMATCH = "robot_mismatch"
STOP_CANCELLED = "cancelled"
STOP_CODES = (
    STOP_POSE_INVALID,
    STOP_POSE_JUMP,
    STOP_POSE_FROZEN,
    STOP_POSE_STALE,
    STOP_SERVO_STALE,
    STOP_SERVO_ERROR,
    STOP_FLIPPER_STUCK,
    STOP_CORRIDOR,
    STOP_PREPARE_TIMEOUT,
    STOP_START_POSITION,
    STOP_START_YAW,
    STOP_ROBOT_MISMATCH,
    STOP_CANCELLED,
)
"""Every stop (and refusal to start) code; a reason text starts with one of them and ':'."""

EVENT_FOLLOWING = "following"  # preparing -> following: the tracks start on the next step
EVENT_ADVANCED = "advanced"  # the target index moved on (possibly by several)
EVENT_DONE = "done"  # the end of the path was passed
EVENT_STOPPED = "stopped"  # a stop condition fired: see state.stop_reason


def _reason(code: str, message: str) -> str:
    return f"{code}: {message}"


def reason_code(reason: str) -> str:
    """The stable code of a reason text (the part before the first ':')."""
    return reason.split(":", 1)[0].strip()


def _cm(x: float) -> str:
    return f"{100.0 * x:.1f} cm"


def _deg(x: float) -> str:
    return f"{math.degrees(x):.1f} deg"


def _readonly(a: ArrayLike, shape: tuple[int, ...], name: str) -> FloatArray:
    out = np.array(a, dtype=np.float64)
    if out.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {out.shape}")
    out.setflags(write=False)
    return out


# --------------------------------------------------------------------------------------------
# inputs


@dataclass(frozen=True)
class FollowPlan:
    """A plan as the follower uses it.

    ``configurations`` (M, NQ) configuration vectors (``shared.kinematics``), ``heading`` (rad)
    the plan's heading, ``s`` (M,) each configuration's S_middle,2 along the heading from
    ``start`` (m, non-decreasing), ``start`` (2,) the plan's start (x, y) in the world (m),
    ``robot`` the robot the plan was made for (None: not known, not checked).
    """

    configurations: FloatArray
    heading: float
    s: FloatArray
    start: FloatArray
    robot: RobotModel | None = None
    line: PathLine = field(init=False, repr=False, compare=False)
    #: (M, 4) flipper angles alpha_l, alpha_r, beta_l, beta_r (rad), read-only
    flippers: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        q = np.array(self.configurations, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != NQ or q.shape[0] < 1:
            raise ValueError(f"configurations: expected shape (M >= 1, {NQ}), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("configurations: not all finite")
        q.setflags(write=False)
        m = q.shape[0]
        s = _readonly(self.s, (m,), "s")
        if not np.all(np.isfinite(s)) or np.any(np.diff(s) < 0.0):
            raise ValueError("s: must be finite and non-decreasing along the path")
        start = _readonly(self.start, (2,), "start")
        if not (np.all(np.isfinite(start)) and math.isfinite(self.heading)):
            raise ValueError("start and heading must be finite")
        object.__setattr__(self, "configurations", q)
        object.__setattr__(self, "s", s)
        object.__setattr__(self, "start", start)
        object.__setattr__(self, "heading", float(self.heading))
        object.__setattr__(self, "line", PathLine.of(q[:, OX : OY + 1], self.heading))
        flippers = q[:, list(FLIPPERS)]
        flippers.setflags(write=False)
        object.__setattr__(self, "flippers", flippers)

    @property
    def size(self) -> int:
        """M, the number of configurations."""
        return int(self.configurations.shape[0])

    @property
    def direction(self) -> FloatArray:
        """(2,) unit vector of the heading in the world's x, y."""
        return np.array([math.cos(self.heading), math.sin(self.heading)])

    @property
    def path_xy(self) -> FloatArray:
        """(M, 2) the configurations' O = S_middle,2 in the world's x, y (m)."""
        return self.configurations[:, OX : OY + 1]


def follow_plan_from_doc(doc: Mapping[str, Any]) -> FollowPlan:
    """The :class:`FollowPlan` of a validated ``flipper.plan/1`` document.

    Raises ``PlanFileError`` (from ``shared.plan_io``) for bad configurations and ValueError
    for anything else the follower cannot use (e.g. decreasing ``s``).
    """
    q = dicts_to_configurations(doc["configurations"])
    # A plan's s (O along the heading) can step back a few mm where a configuration's pitch
    # or roll moves O behind the previous one's; the follower advances on the running
    # maximum, so such a configuration is the target until its predecessor's s is passed.
    s = np.maximum.accumulate(np.array([float(c["s"]) for c in doc["configurations"]]))
    robot = robot_from_dict(dict(doc["robot"]), "robot") if "robot" in doc else None
    return FollowPlan(
        configurations=q,
        heading=float(doc["heading"]),
        s=np.asarray(s, dtype=np.float64),
        start=np.asarray(doc["start"], dtype=np.float64),
        robot=robot,
    )


@dataclass(frozen=True)
class PoseSample:
    """One tracked pose converted to the robot frame.

    ``t`` receiver's time (s, its clock); ``origin`` (3,) O = S_middle,2 in the world (m);
    ``yaw``, ``pitch``, ``roll`` (rad, METHOD section 1); ``valid`` False when the tracker lost
    the body (then ``origin`` and the angles are NaN).
    """

    t: float
    origin: FloatArray
    yaw: float
    pitch: float
    roll: float
    valid: bool = True

    def same_as(self, other: PoseSample) -> bool:
        """True when both are valid and exactly equal in position and angles (a frozen stream)."""
        return (
            self.valid
            and other.valid
            and bool(np.array_equal(self.origin, other.origin))
            and (self.yaw, self.pitch, self.roll) == (other.yaw, other.pitch, other.roll)
        )


def _invalid_pose(t: float) -> PoseSample:
    nan = float("nan")
    return PoseSample(t=float(t), origin=np.full(3, nan), yaw=nan, pitch=nan, roll=nan, valid=False)


def pose_sample(
    t: float, position: ArrayLike, quaternion: ArrayLike, valid: bool, robot: RobotModel
) -> PoseSample:
    """The :class:`PoseSample` of a tracked rigid-body pose.

    ``position`` (3,) m and ``quaternion`` (4,) (x, y, z, w) of the rigid body in the world, as
    the tracker bridge publishes it; ``valid`` its validity flag. A pose that is flagged invalid,
    is not finite or has a non-unit quaternion gives an invalid sample (never an exception).
    """
    if not valid:
        return _invalid_pose(t)
    try:
        o, yaw, pitch, roll = base_from_rigid_body_scalar(
            _floats(position), _floats(quaternion), robot.rigid_body_offset
        )
    except (PoseError, ValueError, TypeError):
        return _invalid_pose(t)
    return PoseSample(t=float(t), origin=np.array(o), yaw=yaw, pitch=pitch, roll=roll, valid=True)


def _floats(v: ArrayLike) -> list[float]:
    """A flat list of the floats of ``v`` (a sequence of numbers, or an array of any shape)."""
    if isinstance(v, np.ndarray):
        return [float(x) for x in v.ravel()]
    if isinstance(v, (list, tuple)):
        return [float(x) for x in v]
    return [float(x) for x in np.asarray(v, dtype=np.float64).ravel()]


@dataclass(frozen=True)
class ServoSample:
    """One servo state: ``t`` receiver's time (s, its clock), ``flippers`` (4,) measured
    alpha_l, alpha_r, beta_l, beta_r (rad, METHOD section 1), ``error`` the driver's error text
    (None when all is well)."""

    t: float
    flippers: FloatArray
    error: str | None = None


# --------------------------------------------------------------------------------------------
# state and outputs


def _zeros(n: int) -> FloatArray:
    return np.zeros(n, dtype=np.float64)


@dataclass(frozen=True)
class FollowerState:
    """Everything the control law remembers between steps; replaced, never mutated.

    - ``phase``: one of :data:`PHASES`; ``started``: when the run began (s, receiver's clock;
      the prepare timeout and the staleness of a first pose count from it);
    - ``target_index``: the configuration being driven to (0 while preparing);
    - ``last_pose``, ``last_t``: the previous pose and the previous step's time (s);
    - ``frozen_time``: how long (s) the pose has been identical while the tracks were moving;
    - ``lag_time`` (4,): per flipper, how long (s) it has lagged its command by more than
      ``stuck_angle``;
    - ``command_flippers`` (4,): the last (rate-limited) flipper command (rad), None before the
      first one; after a stop, the angles being held;
    - ``tracks`` (2,): the last track command [left, right] (m/s);
    - ``pitch_ref``: the pitch when following began (rad), for ``pitch_compensation = false``;
    - ``along``, ``lateral``: the last estimate of S_middle,2 along the heading from the start
      and its signed distance left of the path (m), NaN before following;
    - ``stop_reason``: the reason text once stopped.
    """

    phase: str = PREPARING
    started: float = 0.0
    target_index: int = 0
    last_pose: PoseSample | None = None
    last_t: float | None = None
    frozen_time: float = 0.0
    lag_time: FloatArray = field(default_factory=lambda: _zeros(4))
    command_flippers: FloatArray | None = None
    tracks: FloatArray = field(default_factory=lambda: _zeros(2))
    pitch_ref: float | None = None
    along: float = float("nan")
    lateral: float = float("nan")
    stop_reason: str | None = None


def initial_state(t: float) -> FollowerState:
    """The state of a run that starts (preparing) at time ``t`` (s, receiver's clock)."""
    return FollowerState(phase=PREPARING, started=float(t))


@dataclass(frozen=True)
class Command:
    """What to send to the servo driver: ``tracks`` (2,) [left, right] track surface speeds
    (m/s), ``flippers`` (4,) alpha_l, alpha_r, beta_l, beta_r (rad) or None (send no flipper
    command: none was ever made)."""

    tracks: FloatArray
    flippers: FloatArray | None


@dataclass(frozen=True)
class StepOutput:
    """The result of one :func:`control_step`.

    ``event`` is one of the ``EVENT_*`` names or None; ``along`` (m), ``lateral`` (m, > 0 left of
    the path) and ``yaw_error`` (rad) are this step's estimates while following (NaN otherwise),
    for status messages.
    """

    command: Command
    state: FollowerState
    event: str | None = None
    along: float = float("nan")
    lateral: float = float("nan")
    yaw_error: float = float("nan")


def hold_command(state: FollowerState) -> Command:
    """Tracks 0 and the flippers at ``state.command_flippers`` (the held angles when stopped)."""
    f = None if state.command_flippers is None else state.command_flippers.copy()
    return Command(tracks=_zeros(2), flippers=f)


def stop(state: FollowerState, reason: str, measured: ArrayLike | None = None) -> FollowerState:
    """``state`` stopped for ``reason`` (``"<code>: <message>"``): tracks 0, flippers held.

    The flippers hold the last commanded angles (the servos keep the support they were giving),
    or ``measured`` (4,) when given and finite (used for ``flipper_stuck``: stop pushing against
    whatever blocks the flipper). A state already stopped or done is returned unchanged (the
    first reason stays).
    """
    if state.phase not in ACTIVE_PHASES:
        return state
    hold = state.command_flippers
    if measured is not None:
        m = np.asarray(measured, dtype=np.float64).reshape(4)
        if np.all(np.isfinite(m)):
            hold = m.copy()
    return replace(
        state, phase=STOPPED, stop_reason=reason, tracks=_zeros(2), command_flippers=hold
    )


def progress(plan: FollowPlan, state: FollowerState) -> float:
    """Progress along the plan in [0, 1]: 1 when done, else the last ``along`` over the path's
    length (0 before following; it can step back a little when the measured S2 does)."""
    if state.phase == DONE:
        return 1.0
    total = float(plan.s[-1] - plan.s[0])
    if not math.isfinite(state.along) or total <= 0.0:
        return 0.0
    return float(np.clip((state.along - plan.s[0]) / total, 0.0, 1.0))


# --------------------------------------------------------------------------------------------
# small pure pieces


def rate_limit(previous: ArrayLike, target: ArrayLike, max_delta: float) -> FloatArray:
    """``previous`` moved toward ``target`` by at most ``max_delta`` per entry (same shape)."""
    p = np.asarray(previous, dtype=np.float64)
    # np.minimum(np.maximum(...)) is np.clip without its wrapper's cost (a control-loop call)
    d = np.minimum(np.maximum(np.asarray(target, dtype=np.float64) - p, -max_delta), max_delta)
    return p + d


def track_speeds(
    forward_speed: float, yaw_error: float, yaw_gain: float, robot: RobotModel
) -> FloatArray:
    """(2,) [left, right] track speeds (m/s) keeping the yaw: v -+ dv.

    dv = yaw_gain * yaw_error * w / 2 (w the track separation), so the turn rate
    (v_r - v_l) / w is ``yaw_gain * yaw_error``: a positive error (target yaw to the left)
    makes the right track faster. When a track would exceed ``track_speed_max`` both are
    scaled down by the same factor (the turn's curvature is kept).
    """
    dv = yaw_gain * yaw_error * 0.5 * robot.geometry.track_separation
    v = np.array([forward_speed - dv, forward_speed + dv], dtype=np.float64)
    vmax = robot.limits.track_speed_max
    peak = float(np.max(np.abs(v)))
    if peak > vmax:
        v *= vmax / peak
    return v


def progress_point(
    pose: PoseSample, robot: RobotModel, pitch_ref: float, compensate: bool
) -> FloatArray:
    """(3,) the point whose projection on the heading is the progress along the path (m).

    ``compensate`` True (METHOD 6's pitch compensation, see the module's docstring): the
    measured S_middle,2 itself, so the follower drives on until the real S2 reaches each
    configuration, making up the distance the rear wheel rolled when the pitch changed.
    False: the skeleton model's S2, the measured one less the rolled distance
    ``(pitch - pitch_ref) * r`` along x_B (what the tracks alone moved it).
    """
    if compensate:
        return pose.origin.copy()
    x_b = rotation(np.asarray(pose.yaw), np.asarray(pose.pitch), np.asarray(pose.roll))[:, 0]
    rolled = (pose.pitch - pitch_ref) * robot.geometry.wheel_radius
    return np.asarray(pose.origin - rolled * x_b, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class PathLine:
    """The polyline of a path's O positions, made ready for :meth:`offset` once per plan.

    ``a`` (K, 2) the segments' starts, ``seg`` (K, 2) their vectors, ``seg2`` (K,) their
    squared lengths, ``lo``/``hi`` (K,) the clip of each segment's parameter (the first
    segment extended backwards, the last forwards); K = 0 when the path is one point (or all
    coincident): then the line through ``a0`` (2,) along ``direction`` (2,).
    """

    a: FloatArray
    seg: FloatArray
    seg2: FloatArray
    lo: FloatArray
    hi: FloatArray
    a0: FloatArray
    direction: FloatArray

    @staticmethod
    def of(path_xy: ArrayLike, heading: float) -> PathLine:
        """The line of ``path_xy`` (M >= 1, 2); consecutive repeated points are dropped."""
        path = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
        if path.shape[0] > 1:
            keep = np.concatenate([[True], np.any(np.diff(path, axis=0) != 0.0, axis=1)])
            path = path[keep]
        direction = np.array([math.cos(heading), math.sin(heading)])
        a, seg = path[:-1], np.diff(path, axis=0)
        lo = np.zeros(a.shape[0])
        hi = np.ones(a.shape[0])
        if a.shape[0]:
            lo[0], hi[-1] = -np.inf, np.inf
        arrays = (a.copy(), seg, np.einsum("ij,ij->i", seg, seg), lo, hi, path[0].copy())
        for arr in (*arrays, direction):
            arr.setflags(write=False)
        return PathLine(*arrays, direction)

    def offset(self, point: ArrayLike) -> float:
        """Signed distance (m) of ``point`` (2,) from the line, > 0 to the left of travel."""
        p = np.asarray(point, dtype=np.float64).reshape(2)
        if self.a.shape[0] == 0:
            d = self.direction
            r = p - self.a0
            return float(d[0] * r[1] - d[1] * r[0])
        rel = p - self.a
        seg = self.seg
        # np.minimum(np.maximum(...)) is np.clip without its wrapper's cost (a control-loop call)
        t = np.minimum(np.maximum(np.einsum("ij,ij->i", rel, seg) / self.seg2, self.lo), self.hi)
        diff = rel - t[:, None] * seg
        dist = np.hypot(diff[:, 0], diff[:, 1])
        k = int(np.argmin(dist))
        cross = seg[k, 0] * rel[k, 1] - seg[k, 1] * rel[k, 0]
        return float(math.copysign(dist[k], cross)) if cross != 0.0 else 0.0


def lateral_offset(path_xy: ArrayLike, point: ArrayLike, heading: float) -> float:
    """Signed distance (m) of ``point`` (2,) from the polyline ``path_xy`` (M, 2), > 0 to the
    left of the direction of travel.

    The first segment is extended backwards and the last forwards (a lateral distance also just
    before the start and past the end); a path of one point (or all coincident) is the line
    through it along ``heading``. (:class:`PathLine` keeps the polyline ready for many points.)
    """
    return PathLine.of(path_xy, heading).offset(point)


def check_start(
    plan: FollowPlan, pose: PoseSample, robot: RobotModel | None, cfg: FollowerConfig
) -> str | None:
    """The follower's pre-move checks (METHOD 6); the reason text, or None when all pass.

    - ``robot_mismatch``: ``robot`` (the live robot) given and the plan's robot known, and their
      geometry or limits differ (the map match is checked elsewhere);
    - ``pose_invalid``: no valid pose;
    - ``start_position``: the measured O more than ``start_position_tolerance`` (horizontal
      distance, m) from configuration 0's;
    - ``start_yaw``: the measured yaw more than ``start_yaw_tolerance`` (rad) from
      configuration 0's.
    A value exactly at a tolerance passes.
    """
    if robot is not None and plan.robot is not None and not plan.robot.matches(robot):
        return _reason(
            STOP_ROBOT_MISMATCH,
            f"the plan was made for robot {plan.robot.name!r}, whose geometry or limits differ "
            f"from the live robot {robot.name!r}",
        )
    if not pose.valid:
        return _reason(STOP_POSE_INVALID, "no valid tracked pose to check the start against")
    q0 = plan.configurations[0]
    dist = float(np.hypot(*(pose.origin[:2] - q0[OX : OY + 1])))
    if dist > cfg.start_position_tolerance:
        return _reason(
            STOP_START_POSITION,
            f"the robot is {_cm(dist)} from the plan's start "
            f"(limit {_cm(cfg.start_position_tolerance)})",
        )
    dyaw = float(wrap_angle(pose.yaw - q0[YAW]))
    if abs(dyaw) > cfg.start_yaw_tolerance:
        return _reason(
            STOP_START_YAW,
            f"the robot's yaw is {_deg(dyaw)} off the plan's start "
            f"(limit {_deg(cfg.start_yaw_tolerance)})",
        )
    return None


def check_timeouts(
    state: FollowerState,
    now: float,
    last_pose_t: float | None,
    last_servo_t: float | None,
    cfg: FollowerConfig,
) -> str | None:
    """What the loop's timer checks: the reason to stop, or None.

    ``pose_stale`` when no pose arrived for more than ``pose_timeout`` s, ``servo_stale`` when
    no servo state for more than ``servo_state_timeout`` s (times in s, receiver's clock; None =
    none yet, counted from ``state.started``). Only while preparing or following.
    """
    if state.phase not in ACTIVE_PHASES:
        return None
    pose_age = now - (state.started if last_pose_t is None else last_pose_t)
    if pose_age > cfg.pose_timeout:
        return _reason(
            STOP_POSE_STALE,
            f"no pose for {1000 * pose_age:.0f} ms (limit {1000 * cfg.pose_timeout:.0f} ms)",
        )
    servo_age = now - (state.started if last_servo_t is None else last_servo_t)
    if servo_age > cfg.servo_state_timeout:
        return _reason(
            STOP_SERVO_STALE,
            f"no servo state for {1000 * servo_age:.0f} ms "
            f"(limit {1000 * cfg.servo_state_timeout:.0f} ms)",
        )
    return None


# --------------------------------------------------------------------------------------------
# the step


def _stopped(
    state: FollowerState, reason: str, measured: ArrayLike | None = None, **info: float
) -> StepOutput:
    new = stop(state, reason, measured)
    return StepOutput(command=hold_command(new), state=new, event=EVENT_STOPPED, **info)


def _common_checks(
    state: FollowerState, pose: PoseSample, servo: ServoSample, cfg: FollowerConfig, dt: float
) -> tuple[str | None, bool, float, FloatArray]:
    """The stop checks of every active phase: (reason or None, whether the measured flippers
    should be held, frozen time, lag times)."""
    lag_time = state.lag_time
    if not pose.valid:
        return (
            _reason(STOP_POSE_INVALID, "the tracker reports the pose invalid"),
            False,
            0.0,
            lag_time,
        )
    frozen = 0.0
    last = state.last_pose
    if last is not None and last.valid:
        jump = float(np.linalg.norm(pose.origin - last.origin))
        if jump > cfg.pose_jump:
            return (
                _reason(
                    STOP_POSE_JUMP,
                    f"{_cm(jump)} between consecutive poses (limit {_cm(cfg.pose_jump)})",
                ),
                False,
                0.0,
                lag_time,
            )
        moving = bool(np.any(state.tracks != 0.0))
        if moving and pose.same_as(last):
            frozen = state.frozen_time + dt
            if frozen >= cfg.pose_frozen:
                return (
                    _reason(
                        STOP_POSE_FROZEN,
                        f"the pose has not changed for {1000 * frozen:.0f} ms while the tracks "
                        f"move (limit {1000 * cfg.pose_frozen:.0f} ms)",
                    ),
                    False,
                    frozen,
                    lag_time,
                )
    if servo.error is not None:
        return _reason(STOP_SERVO_ERROR, servo.error), False, frozen, lag_time
    measured = np.asarray(servo.flippers, dtype=np.float64)
    if measured.shape != (4,) or not np.all(np.isfinite(measured)):
        return (
            _reason(STOP_SERVO_ERROR, f"measured flipper angles not 4 finite numbers: {measured}"),
            False,
            frozen,
            lag_time,
        )
    age = pose.t - servo.t
    if age > cfg.servo_state_timeout:
        return (
            _reason(
                STOP_SERVO_STALE,
                f"the newest servo state is {1000 * age:.0f} ms old "
                f"(limit {1000 * cfg.servo_state_timeout:.0f} ms)",
            ),
            False,
            frozen,
            lag_time,
        )
    if state.command_flippers is not None:
        lag = np.abs(measured - state.command_flippers)
        lag_time = np.where(lag > cfg.stuck_angle, state.lag_time + dt, 0.0)
        worst = int(np.argmax(lag_time))
        if lag_time[worst] >= cfg.stuck_time:
            return (
                _reason(
                    STOP_FLIPPER_STUCK,
                    f"{FLIPPER_NAMES[worst]} lags its command by {_deg(float(lag[worst]))} "
                    f"for {lag_time[worst]:.2f} s (limit {_deg(cfg.stuck_angle)} for "
                    f"{cfg.stuck_time:.2f} s)",
                ),
                True,
                frozen,
                lag_time,
            )
    return None, False, frozen, lag_time


def control_step(
    plan: FollowPlan,
    state: FollowerState,
    pose: PoseSample,
    servo: ServoSample,
    cfg: FollowerConfig,
    robot: RobotModel,
    *,
    lateral_gain: float = 0.0,
    lateral_yaw_max: float = math.radians(10.0),
) -> StepOutput:
    """One control step for a new tracked ``pose``, with the newest ``servo`` state.

    ``robot`` is the live robot (its rigid-body offset, radius, track separation and limits).
    The flipper command moves at most ``cfg.flipper_rate * dt`` per step, dt = the time since
    the previous step's pose (0 on the first step, whose command starts at the measured angles).

    Preparing: tracks 0, flippers toward configuration 0's; once the command has reached them
    and every measured flipper is within ``flipper_ready_tolerance``, :func:`check_start` runs
    (the flippers may have rolled the robot) and the phase becomes following (event
    ``following``; this step's tracks are still 0). ``prepare_timeout`` after ``state.started``
    without that: stopped.

    Following: the progress point (:func:`progress_point`) projected on the heading from the
    plan's start is ``along``; the target index advances while ``along >= s[target]`` (several
    at once if need be); passing the last configuration's ``s`` ends the run (done, tracks 0,
    flippers still rate-limited to the last configuration). Otherwise the tracks keep the
    target's yaw (:func:`track_speeds`) and the flippers go toward the target's angles.

    ``lateral_gain`` (rad of yaw per m, default 0 = off, the paper's follower) adds a lateral
    correction: the yaw to keep is the target's minus ``lateral_gain * lateral``, clipped to
    +-``lateral_yaw_max`` (rad), which steers back toward the path's polyline of O positions.

    Stops (tracks 0, flippers held, see :func:`stop`): ``pose_invalid``, ``pose_jump`` (more
    than ``pose_jump`` m between consecutive poses), ``pose_frozen`` (identical for
    ``pose_frozen`` s while the tracks were commanded to move), ``servo_error``,
    ``servo_stale`` (servo state older than ``servo_state_timeout`` at the pose's time),
    ``flipper_stuck`` (lag beyond ``stuck_angle`` for ``stuck_time`` s), ``corridor`` (more than
    ``corridor`` m from the path, following only), ``prepare_timeout`` and the start checks.
    Done and stopped states only hold (no checks).
    """
    dt = 0.0 if state.last_t is None else max(pose.t - state.last_t, 0.0)

    if state.phase == STOPPED:
        return StepOutput(command=hold_command(state), state=state)
    if state.phase == DONE:
        cmd = state.command_flippers
        if cmd is not None:
            cmd = rate_limit(cmd, plan.flippers[-1], cfg.flipper_rate * dt)
        new = replace(state, command_flippers=cmd, last_t=pose.t, last_pose=pose)
        return StepOutput(command=hold_command(new), state=new)

    reason, hold_measured, frozen, lag_time = _common_checks(state, pose, servo, cfg, dt)
    measured = np.asarray(servo.flippers, dtype=np.float64)
    # what every outcome of this step keeps (one dataclass replace per step: it is not cheap)
    step: dict[str, Any] = {
        "last_pose": pose,
        "last_t": pose.t,
        "frozen_time": frozen,
        "lag_time": lag_time,
    }
    previous = state.command_flippers
    if previous is None and measured.shape == (4,) and np.all(np.isfinite(measured)):
        previous = measured.copy()
        step["command_flippers"] = previous
    if reason is not None:
        return _stopped(replace(state, **step), reason, measured if hold_measured else None)
    if previous is None:
        previous = measured
    max_delta = cfg.flipper_rate * dt

    if state.phase == PREPARING:
        target = plan.flippers[0]
        cmd = rate_limit(previous, target, max_delta)
        ready = bool(
            np.array_equal(cmd, target)
            and np.all(np.abs(measured - target) <= cfg.flipper_ready_tolerance)
        )
        step.update(command_flippers=cmd, tracks=_zeros(2))
        if ready:
            refusal = check_start(plan, pose, robot, cfg)
            if refusal is not None:
                return _stopped(replace(state, **step), refusal)
            step.update(phase=FOLLOWING, target_index=0, pitch_ref=pose.pitch)
            new = replace(state, **step)
            return StepOutput(command=hold_command(new), state=new, event=EVENT_FOLLOWING)
        base = replace(state, **step)
        if pose.t - state.started > cfg.prepare_timeout:
            worst = int(np.argmax(np.abs(measured - target)))
            return _stopped(
                base,
                _reason(
                    STOP_PREPARE_TIMEOUT,
                    f"the flippers did not reach configuration 0 within "
                    f"{cfg.prepare_timeout:g} s ({FLIPPER_NAMES[worst]} is "
                    f"{_deg(float(abs(measured[worst] - target[worst])))} off, tolerance "
                    f"{_deg(cfg.flipper_ready_tolerance)})",
                ),
            )
        return StepOutput(command=hold_command(base), state=base)

    # following
    pitch_ref = pose.pitch if state.pitch_ref is None else state.pitch_ref
    point = progress_point(pose, robot, pitch_ref, cfg.pitch_compensation)
    along = float((point[:2] - plan.start) @ plan.direction)
    lateral = plan.line.offset(pose.origin[:2])
    step.update(pitch_ref=pitch_ref, along=along, lateral=lateral)
    if abs(lateral) > cfg.corridor:
        return _stopped(
            replace(state, **step),
            _reason(
                STOP_CORRIDOR,
                f"{_cm(abs(lateral))} to the {'left' if lateral > 0 else 'right'} of the path "
                f"(limit {_cm(cfg.corridor)})",
            ),
            along=along,
            lateral=lateral,
        )
    index = state.target_index
    done = False
    while along >= plan.s[index]:
        if index == plan.size - 1:
            done = True
            break
        index += 1
    if done:
        cmd = rate_limit(previous, plan.flippers[-1], max_delta)
        step.update(phase=DONE, target_index=index, command_flippers=cmd, tracks=_zeros(2))
        new = replace(state, **step)
        return StepOutput(
            command=hold_command(new), state=new, event=EVENT_DONE, along=along, lateral=lateral
        )
    target_q = plan.configurations[index]
    correction = min(max(lateral_gain * lateral, -lateral_yaw_max), lateral_yaw_max)
    yaw_error = float(wrap_angle(target_q[YAW] - correction - pose.yaw))
    tracks = track_speeds(cfg.forward_speed, yaw_error, cfg.yaw_gain, robot)
    cmd = rate_limit(previous, plan.flippers[index], max_delta)
    step.update(target_index=index, command_flippers=cmd, tracks=tracks)
    new = replace(state, **step)
    return StepOutput(
        command=Command(tracks=tracks.copy(), flippers=cmd.copy()),
        state=new,
        event=EVENT_ADVANCED if index != state.target_index else None,
        along=along,
        lateral=lateral,
        yaw_error=yaw_error,
    )
