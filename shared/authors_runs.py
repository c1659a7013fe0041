"""The authors' real runs (``../shared/data/star-center-runs/*.bag``) as our run reports.

``flipper report step_20.bag --out DIR`` writes the same report as ``flipper demo`` and
``flipper report RUN.mcap`` (``shared.run_report.write_run_report``), so the paper's real
runs and ours are read the same way (and ``flipper report A.bag B.mcap --out DIR`` plots
them side by side, ``shared.report_compare``). What each stream of the report is made of
(the topics: ``../shared/data/README.md``):

- **plan**: the authors' own plan of the bag's map (``star-center-plans/<stem>.mat``, read
  into METHOD's conventions by :func:`authors_configurations`: pixels to world, yaw and
  pitch negated, roll and flippers as they are), assessed by our checker on the inflated map
  for the plan document's ``clearance``, ``stability_margin`` and ``support`` (their planner
  did not check clearance: some configurations penetrate the map, which these fields show);
- **pose**: ``/vrpn_client_node/test1/pose`` aligned to start at the origin facing +x
  (``services.tracker_bridge.replay.align_to_start``, with the rigid body's axes corrected).
  The mocap's 180 deg orientation flips (``orientation_jumps``) are marked invalid, as the
  report marks any pose the tracker called invalid;
- **commanded flippers**: the last four numbers of ``/record_inner_param`` (the authors'
  follower's commanded angles, their conventions = METHOD's for flippers; they equal the
  ``/Wheel`` codes decoded as 56 deg - code pi);
- **commanded tracks**: not in SI in the bags (``/Wheel``'s v and omega are in the authors'
  own units), so NaN: the tracks figure shows the measured speeds only;
- **measured flippers**: each flipper servo's Present Position, turned into an angle by the
  servo's map from the commanded angle to its Goal Position (:data:`FLIPPER_SERVOS`: 4096
  ticks per turn, a direction and a zero offset). The map is the authors' robot's, the same
  in all 23 bags: fitted bag by bag (:func:`fit_position_map`) it gives the same direction
  and the same zero within a tick in every bag where left and right commands differ
  (``tests/test_authors_runs.py`` checks it). Each front topic follows the front commands
  (the README's note that front and back were swapped when recording does not show in the
  goal positions). Each bag's RMS residual of the goals against the map is in the summary;
  beyond :data:`MAX_MAP_RMS_TICKS` the bag is refused, as not the authors' robot;
- **measured tracks**: each track servo's Present Velocity (0.229 rpm per unit) at the robot
  file's track radius, direct drive, its forward sense the sign of its median velocity (every
  authors' run drives forward);
- **status**: the authors' follower has no states: a status per ``/record_inner_param``
  message with state ``following`` and the index of the plan configuration whose S_l2 and
  S_r2 pixels it targets (the nearest; the distance is in the summary). The report's
  ``reached_done`` and ``never_stopped`` checks do not apply (None): ``success`` is the
  final-position and corridor checks alone.

Times are seconds since the bag's first used message (receive times).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from shared.kinematics import NQ, OX, OY, OZ, PITCH, ROLL, YAW
from shared.robot import RobotModel

FloatArray = NDArray[np.float64]

INNER_TOPIC = "/record_inner_param"
INNER_TYPE = "flipper/msg/Float64StampedMultiArray"
SERVO_TYPE = "dynamixel_workbench_controllers/msg/XM2"
TRACK_TOPICS = ("/dynamixel/left", "/dynamixel/right")
TICKS_PER_RAD = 4096 / (2 * math.pi)
RPM_PER_UNIT = 0.229
INNER_FIELDS = 17  # S_l2, S_r2 interleaved (6), yaw, pitch, roll, 4 target, 4 commanded
STATE_FOLLOWING = "following"
MAX_MAP_RMS_TICKS = 90.0  # ~8 deg: goals further than this from the map are not this robot's
# topic -> (flipper column alpha_l, alpha_r, beta_l, beta_r; direction; zero offset in ticks)
FLIPPER_SERVOS: dict[str, tuple[int, float, float]] = {
    "/dynamixel/left_front": (0, -1.0, 1759.0),
    "/dynamixel/right_front": (1, 1.0, 2758.0),
    "/dynamixel/left_back": (2, 1.0, 1158.0),
    "/dynamixel/right_back": (3, -1.0, 1733.0),
}


class AuthorsRunError(ValueError):
    """A bag or plan file of the authors' that cannot be turned into a report."""


# ---------------------------------------------------------------------------------------------
# the plan


def _read_path(path: Path) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The authors' planned path ``path`` (a ``.mat`` with ``path`` (N, 9)): S_l2 and S_r2
    (N, 3) as pixel row, col and z, and the seven angles (N, 7) in their conventions."""
    from scipy.io import loadmat

    try:
        raw = loadmat(path)["path"]
    except (OSError, ValueError, KeyError, NotImplementedError) as exc:
        raise AuthorsRunError(f"{path}: not an authors' plan file ({exc})") from None
    if raw.ndim != 2 or raw.shape[1] != 9 or raw.shape[0] == 0:
        raise AuthorsRunError(f"{path}: 'path' must be (N, 9), got {raw.shape}")
    try:
        l2 = np.array([np.asarray(r, np.float64).reshape(3) for r in raw[:, 0]])
        r2 = np.array([np.asarray(r, np.float64).reshape(3) for r in raw[:, 1]])
        ang = np.array([[float(np.asarray(v).reshape(())) for v in row[2:]] for row in raw])
    except (TypeError, ValueError) as exc:
        raise AuthorsRunError(f"{path}: unexpected entries in 'path' ({exc})") from None
    return l2, r2, ang


def authors_configurations(path: Path, stem: str) -> FloatArray:
    """The authors' planned path ``path`` of map ``stem`` as configurations (N, NQ) in
    METHOD's conventions, O = the midpoint of S_l2 and S_r2."""
    from shared.maps import authors_pixel_to_world

    l2, r2, ang = _read_path(path)
    q = np.zeros((l2.shape[0], NQ))
    for pts in (l2, r2):
        x, y = authors_pixel_to_world(stem, pts[:, 0], pts[:, 1])
        q[:, OX] += 0.5 * x
        q[:, OY] += 0.5 * y
        q[:, OZ] += 0.5 * pts[:, 2]
    q[:, YAW] = -ang[:, 0]
    q[:, PITCH] = -ang[:, 1]
    q[:, ROLL] = ang[:, 2]
    q[:, ROLL + 1 :] = ang[:, 3:7]
    if not np.isfinite(q).all():
        raise AuthorsRunError(f"{path}: non-finite values in 'path'")
    return q


def authors_plan_document(stem: str, robot: RobotModel, data_dir: Path) -> dict[str, Any]:
    """The plan document (``flipper.plan/1``) of the authors' plan of map ``stem``."""
    from shared.checks import Checker
    from shared.contact import Grid
    from shared.inflation import inflate_map
    from shared.maps import authors_run_end, load_authors_png
    from shared.plan_io import FRAME, SCHEMA, map_entry
    from shared.plan_io import configurations_to_dicts as to_dicts
    from shared.planner import PlanResult
    from shared.planner_config import PlannerConfig

    png = data_dir / "star-center-maps" / f"{stem}.png"
    mat = data_dir / "star-center-plans" / f"{stem}.mat"
    for f in (png, mat):
        if not f.is_file():
            raise AuthorsRunError(f"{f}: no such file (the authors' data, shared/data/README.md)")
    emap = load_authors_png(png)
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    q = authors_configurations(mat, stem)
    cfg = PlannerConfig()
    grid = Grid(np.asarray(inflated.heights), inflated.resolution, inflated.origin)
    assessment = Checker(grid, robot, cfg).assess(q)
    s = q[:, OX].copy()  # heading 0 from the origin
    result = PlanResult(q, s, assessment, 0.0)
    return {
        "schema": SCHEMA,
        "frame": FRAME,
        "map": map_entry(emap),
        "radius": float(robot.geometry.wheel_radius),
        "start": [0.0, 0.0],
        "goal": [float(authors_run_end(stem)), 0.0],
        "step": 0.015,
        "heading": 0.0,
        "robot": robot.model_dump(mode="json"),
        "planner": {
            "name": "the authors' planner (STAR-Center/flipperplanning3DTerrain)",
            "source": str(mat),
            "planning_time_recorded": False,
            "assessed_with": cfg.model_dump(mode="json"),
        },
        "planning_time": 0.0,  # not recorded in their data (planner.planning_time_recorded)
        "configurations": to_dicts(result, robot),
    }


# ---------------------------------------------------------------------------------------------
# the bag's streams


@dataclass(frozen=True)
class ServoSeries:
    """One servo topic: receive times (K,), Goal and Present Position (ticks) and Present
    Velocity (0.229 rpm units), all (K,) signed."""

    t: FloatArray
    goal: FloatArray
    present: FloatArray
    velocity: FloatArray


@dataclass(frozen=True)
class BagStreams:
    """What the report needs from one of the authors' bags (times: receive, s, absolute)."""

    path: Path
    inner_t: FloatArray  # (S,)
    inner: FloatArray  # (S, 17)
    servos: dict[str, ServoSeries]


def _signed32(v: int) -> float:
    v = int(v) & 0xFFFFFFFF
    return float(v - (1 << 32) if v >= 1 << 31 else v)


def read_bag_streams(path: Path) -> BagStreams:
    """The inner-parameter and servo topics of the bag ``path``; AuthorsRunError for a file
    that is not such a bag (the message names what is missing)."""
    from rosbags.highlevel import AnyReader

    if not path.is_file():
        raise AuthorsRunError(f"{path}: no such file")
    servo_topics = (*FLIPPER_SERVOS, *TRACK_TOPICS)
    want = {INNER_TOPIC: INNER_TYPE, **{t: SERVO_TYPE for t in servo_topics}}
    inner_t: list[float] = []
    inner: list[FloatArray] = []
    servo: dict[str, list[tuple[float, float, float, float]]] = {t: [] for t in want}
    try:
        with AnyReader([path]) as reader:
            have = {c.topic: c.msgtype for c in reader.connections}
            missing = [t for t in want if have.get(t) != want[t]]
            if missing:
                raise AuthorsRunError(
                    f"{path}: not one of the authors' runs: no {', '.join(missing)} "
                    f"of the expected types"
                )
            conns = [c for c in reader.connections if c.topic in want]
            for conn, log_ns, raw in reader.messages(connections=conns):
                msg: Any = reader.deserialize(raw, conn.msgtype)
                t = log_ns * 1e-9
                if conn.topic == INNER_TOPIC:
                    data = np.asarray(msg.array.data, dtype=np.float64)
                    if data.shape != (INNER_FIELDS,):
                        raise AuthorsRunError(
                            f"{path}: {INNER_TOPIC} has {data.size} numbers, want {INNER_FIELDS}"
                        )
                    inner_t.append(t)
                    inner.append(data)
                else:
                    servo[conn.topic].append(
                        (
                            t,
                            _signed32(msg.Goal_Position),
                            _signed32(msg.Present_Position),
                            _signed32(msg.Present_Velocity),
                        )
                    )
    except AuthorsRunError:
        raise
    except Exception as exc:  # rosbags raises several types for damaged or foreign files
        raise AuthorsRunError(f"{path}: not a readable bag ({type(exc).__name__}: {exc})") from exc
    empty = [t for t in want if t != INNER_TOPIC and not servo[t]]
    if not inner or empty:
        raise AuthorsRunError(f"{path}: no messages on {', '.join(empty or [INNER_TOPIC])}")
    series = {}
    for topic, rows in servo.items():
        if topic == INNER_TOPIC:
            continue
        a = np.asarray(rows, dtype=np.float64)
        series[topic] = ServoSeries(a[:, 0], a[:, 1], a[:, 2], a[:, 3])
    return BagStreams(path, np.asarray(inner_t), np.asarray(inner), series)


# ---------------------------------------------------------------------------------------------
# pure conversions


def hold(
    t: FloatArray, source_t: FloatArray, values: FloatArray
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """The latest ``values`` (K, ...) at or before each time ``t`` (N,), and where one exists
    (N,); ``source_t`` (K,) ascending."""
    idx = np.searchsorted(source_t, t, side="right") - 1
    ok = idx >= 0
    return values[np.maximum(idx, 0)], ok


def fit_position_map(goal_ticks: FloatArray, commanded: FloatArray) -> tuple[float, float, float]:
    """The servo's map ``ticks = zero + direction * TICKS_PER_RAD * angle`` from Goal Position
    ticks (K,) and the commanded angles (K,) held at those times: (direction +1 / -1, zero
    (ticks), RMS residual (ticks)). The direction is the one with the smaller residual, the
    zero the median offset (robust to the command's lag behind the goal)."""
    g = np.asarray(goal_ticks, np.float64)
    c = np.asarray(commanded, np.float64)
    if g.shape != c.shape or g.ndim != 1 or g.size == 0:
        raise ValueError(
            f"goal ticks and angles must be equal (K,) arrays, got {g.shape}, {c.shape}"
        )
    best: tuple[float, float, float] | None = None
    for direction in (1.0, -1.0):
        off = g - direction * TICKS_PER_RAD * c
        zero = float(np.median(off))
        rms = float(np.sqrt(np.mean((off - zero) ** 2)))
        if best is None or rms < best[2]:
            best = (direction, zero, rms)
    assert best is not None
    return best


def nearest_configuration(
    inner: FloatArray, plan_pixels: FloatArray
) -> tuple[NDArray[np.intp], FloatArray]:
    """For inner parameters (S, 17), the plan configuration (of M, whose S_l2 and S_r2 pixel
    rows and columns are ``plan_pixels`` (M, 4): row_l, row_r, col_l, col_r) each targets:
    indices (S,) and the pixel distance (S,) to it."""
    target = inner[:, 0:4]
    d = np.linalg.norm(target[:, None, :] - plan_pixels[None, :, :], axis=2)
    idx = np.argmin(d, axis=1)
    return idx, d[np.arange(d.shape[0]), idx]


def plan_pixels(path: Path) -> FloatArray:
    """(M, 4) pixel row_l, row_r, col_l, col_r of the authors' plan file ``path``."""
    l2, r2, _ = _read_path(path)
    return np.column_stack([l2[:, 0], r2[:, 0], l2[:, 1], r2[:, 1]])


def map_residuals(streams: BagStreams) -> dict[str, float]:
    """RMS (ticks) of each flipper servo's Goal Position against :data:`FLIPPER_SERVOS`'s map
    of the commanded angle held at its times; AuthorsRunError beyond MAX_MAP_RMS_TICKS."""
    cmd = streams.inner[:, 13:17]
    out: dict[str, float] = {}
    for topic, (col, direction, zero) in FLIPPER_SERVOS.items():
        s = streams.servos[topic]
        held, ok = hold(s.t, streams.inner_t, cmd[:, col])
        if ok.sum() < 10:
            raise AuthorsRunError(f"{streams.path}: {topic}: too few samples during the run")
        r = s.goal[ok] - (zero + direction * TICKS_PER_RAD * held[ok])
        rms = float(np.sqrt(np.mean(r * r)))
        if rms > MAX_MAP_RMS_TICKS:
            raise AuthorsRunError(
                f"{streams.path}: {topic}'s goal positions are {rms:.0f} ticks RMS from the "
                f"authors' servo map: not their robot, or its servos were changed"
            )
        out[topic] = rms
    return out


def bag_run_log(
    streams: BagStreams,
    pose_t: FloatArray,
    position: FloatArray,
    quaternion: FloatArray,
    valid: NDArray[np.bool_],
    plan_px: FloatArray,
    robot: RobotModel,
) -> tuple[Any, dict[str, Any]]:
    """The RunLog of the bag (poses already in the world, receive times absolute) and what
    was fitted or matched on the way (JSON-ready)."""
    from shared.kinematics import FLIPPER_NAMES
    from shared.run_report import RunLog

    residuals = map_residuals(streams)
    starts = [pose_t[0], streams.inner_t[0], *(s.t[0] for s in streams.servos.values())]
    t0 = float(min(starts))
    # measured flippers on a common clock: each servo's angle held at the left-front's times
    ref = streams.servos[next(iter(FLIPPER_SERVOS))].t
    measured = np.full((ref.size, 4), np.nan)
    for topic, (col, direction, zero) in FLIPPER_SERVOS.items():
        s = streams.servos[topic]
        angle = (s.present - zero) / (direction * TICKS_PER_RAD)
        held, ok = hold(ref, s.t, angle)
        measured[:, col] = np.where(ok, held, np.nan)
    radius = robot.geometry.wheel_radius
    speeds = []
    directions = {}
    for topic in TRACK_TOPICS:
        s = streams.servos[topic]
        moving = s.velocity[s.velocity != 0]
        direction = 1.0 if moving.size == 0 or np.median(moving) >= 0 else -1.0
        directions[topic] = direction
        v = direction * s.velocity * RPM_PER_UNIT * 2 * math.pi / 60.0 * radius
        held, ok = hold(ref, s.t, v)
        speeds.append(np.where(ok, held, np.nan))
    target, dist = nearest_configuration(streams.inner, plan_px)
    n_inner = streams.inner_t.size
    log = RunLog(
        pose_t=pose_t - t0,
        pose_position=position,
        pose_quaternion=quaternion,
        pose_valid=valid,
        command_t=streams.inner_t - t0,
        command_track_left=np.full(n_inner, np.nan),
        command_track_right=np.full(n_inner, np.nan),
        command_flippers=streams.inner[:, 13:17],
        state_t=ref - t0,
        state_track_left=speeds[0],
        state_track_right=speeds[1],
        state_flippers=measured,
        status_t=streams.inner_t - t0,
        status_state=(STATE_FOLLOWING,) * n_inner,
        status_target_index=target,
        status_progress=np.full(n_inner, np.nan),
        status_reason=(None,) * n_inner,
    )
    info = {
        "flipper_servos": {t: FLIPPER_NAMES[c] for t, (c, _, _) in FLIPPER_SERVOS.items()},
        "flipper_map_rms_ticks": residuals,
        "track_directions": directions,
        "target_match_max_pixels": float(dist.max()),
        "bag_start_time": t0,
    }
    return log, info


# ---------------------------------------------------------------------------------------------
# the report


@dataclass(frozen=True)
class ReportInputs:
    """What ``write_run_report`` takes, read from one run file (a bag or a recording)."""

    plan: dict[str, Any]
    log: Any  # shared.run_report.RunLog
    robot: RobotModel
    extra: dict[str, Any]
    follower_states: bool = True


def bag_report_inputs(path: Path, data_dir: Path | None = None) -> ReportInputs:
    """The report's inputs of the authors' bag ``path`` (named like its map, e.g.
    ``step_20.bag``). AuthorsRunError for a bag that is not one of theirs or whose plan or
    map is missing."""
    from services.tracker_bridge.replay import (
        ReplayError,
        align_to_start,
        apply,
        frame_validity,
        load_run,
        orientation_jumps,
    )
    from shared.elevation import MapError
    from shared.maps import shared_data_dir
    from shared.robot import load_robot

    data = data_dir if data_dir is not None else shared_data_dir()
    stem = path.stem
    png = data / "star-center-maps" / f"{stem}.png"
    if not png.is_file():
        raise AuthorsRunError(
            f"{path}: a bag's name must be one of the authors' maps (step_20.bag, ...), "
            f"whose map and plan are in {data}: there is no {png.name}"
        )
    robot = load_robot(None)
    try:
        run = load_run(path)
        transform = align_to_start(run, robot)
    except ReplayError as exc:
        raise AuthorsRunError(str(exc)) from None
    streams = read_bag_streams(path)
    try:
        plan = authors_plan_document(stem, robot, data)
    except MapError as exc:
        raise AuthorsRunError(
            f"{path}: its name must be one of the authors' maps (step_20.bag ...): {exc}"
        ) from None
    position, quaternion = apply(transform, run.position, run.quaternion)
    flips = orientation_jumps(run.quaternion)
    valid = frame_validity(run) & ~flips
    log, info = bag_run_log(
        streams,
        run.receive_time,
        position,
        quaternion,
        valid,
        plan_pixels(data / "star-center-plans" / f"{stem}.mat"),
        robot,
    )
    extra = {
        "recording": str(path),
        "run_id": f"authors:{stem}",
        "source": "the authors' real run (ROS 1 bag)",
        "orientation_flips_dropped": int(flips.sum()),
        **info,
    }
    return ReportInputs(plan, log, robot, extra, follower_states=False)


def report_from_bag(path: Path, out: Path, data_dir: Path | None = None) -> dict[str, Any]:
    """Write the run report of the authors' bag ``path`` into ``out``; its summary."""
    from shared.run_report import write_run_report

    r = bag_report_inputs(path, data_dir)
    return write_run_report(
        r.plan, r.log, r.robot, out, extra=r.extra, follower_states=r.follower_states
    )


__all__ = [
    "AuthorsRunError",
    "BagStreams",
    "ReportInputs",
    "bag_report_inputs",
    "ServoSeries",
    "FLIPPER_SERVOS",
    "map_residuals",
    "authors_configurations",
    "authors_plan_document",
    "bag_run_log",
    "fit_position_map",
    "hold",
    "nearest_configuration",
    "plan_pixels",
    "read_bag_streams",
    "report_from_bag",
]
