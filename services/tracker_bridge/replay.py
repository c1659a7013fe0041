"""The pure part of the tracker bridge's ``replay`` source: recorded runs, frames, timing.

A recorded run is a bag (ROS 1, read with ``rosbags``; the authors' ``star-center-runs``) whose
pose topic holds the OptiTrack pose of the robot base's rigid body in the motion-capture frame
(z up). Nothing here sleeps, publishes or reads a clock: the service owns the clock and the
transport, and calls these functions.

- :func:`load_run` reads a bag into a :class:`RecordedRun` (arrays, one row a frame).
- :class:`Transform`: mocap frame -> world, plus the rigid-body-frame correction. Made by
  :func:`align_to_start` (``replay_align = "start"``), :func:`transform_from_7`
  (``mocap_to_world``) or :func:`identity_transform` (``replay_align = "none"``);
  :func:`world_transform` picks one from the configuration's fields. :func:`apply` maps poses.
- :func:`frame_validity`, :func:`pose_validity`, :func:`orientation_jumps` and
  :func:`dropouts` flag frames.
- :class:`ReplaySchedule` says when to publish which frame, at the recorded rate, looping.

Facts about the authors' bags (all 23 ``star-center-runs`` checked; decisions taken here):

- **Rigid-body axes.** The recorded rigid body's x axis points *backward*: at rest it is the
  mocap +x while the robot drives toward mocap -x; its z axis points up. The body frame B
  (x forward, z up) is the rigid-body frame turned by pi about its own z axis, quaternion
  (0, 0, 1, 0) = :data:`STAR_CENTER_BODY_CORRECTION`, applied on the right (a body-frame
  correction, ``q_B = q_recorded * correction``). It is the only proper rotation that turns x
  round and keeps z up, and it is checked against the terrain: after it, climbing a step reads
  negative pitch (nose up) first, the runs on ``iramp`` maps (terrain rising to the robot's
  left) end at roll about +15 deg and those on ``ramp`` maps at about -15 deg, matching the
  maps' slopes. The rigid body's origin is kept as recorded (at the base centre, the robot
  file's ``rigid_body_offset``): the correction turns its axes, not its origin.
- **Orientation flips.** Every bag holds frames (4 to 143 per bag, while climbing) whose
  orientation is turned by 180 deg about the body's x or y axis from its neighbours, while the
  position stays smooth (< 7 mm per frame): the mocap solver's marker ambiguity. O computed
  from a frame flipped about y_B jumps by about L_b (about x_B: O stays, roll reads ~180 deg).
  Spans of flipped frames last up to 0.4 s. :func:`orientation_jumps` flags them (the same
  frames for any threshold from 60 to 150 deg); whether to drop them is the caller's decision
  (they are valid quaternions, so :func:`frame_validity` keeps them).
- **Where the runs end.** Aligned with :func:`align_to_start` and without the flipped frames,
  O moves toward +x all the way (never back by more than 2.4 mm between frames), laterally
  within 0.08 m, heading within 23 deg, and ends 0.678 to 0.692 m ahead in the 21 completed
  runs (the run ends at 0.687 m); ``ramp_30`` and ``step_35`` stop at about 0.40 m.
- **z.** :func:`align_to_start` rotates about z and translates in x, y only: world z = mocap
  z, so the mocap ground plane is the world's z = 0 (the maps' floor). On the floor the
  recorded rigid body is at z ~ 0.043 m (the skeleton model says r = 0.035 m: about 8 mm
  higher); on top of the 0.095 m step, z rises by ~0.094 m.
- **Rate and time.** Header stamps are 2019 Unix time, ~120 Hz (1110 frames in 9.24 s for
  ``step_20``), gaps mostly 10 or 20 ms, one bag (``iramp_15``) with a 99 ms gap; the bag's
  log (receive) time is 0.07 to 0.33 ms after the stamp. Seconds of 2019 Unix time as float64
  resolve 0.24 us, which bounds every delay and interval computed here.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.pose import matrix_from_quaternion
from shared.robot import RobotModel

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "DEFAULT_TOPIC",
    "IDENTITY_QUATERNION",
    "POSE_TYPE",
    "STAR_CENTER_BODY_CORRECTION",
    "RecordedRun",
    "ReplayError",
    "ReplaySchedule",
    "ScheduledFrame",
    "Transform",
    "align_to_start",
    "apply",
    "dropouts",
    "frame_validity",
    "identity_transform",
    "load_run",
    "orientation_jumps",
    "pose_validity",
    "quaternion_multiply",
    "transform_from_7",
    "world_transform",
]

DEFAULT_TOPIC = "/vrpn_client_node/test1/pose"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
IDENTITY_QUATERNION: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
# pi about the rigid body's z axis: the authors' rigid body has x backward (see module doc)
STAR_CENTER_BODY_CORRECTION: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 0.0)
# relative tolerance on a quaternion's norm, as shared.pose.matrix_from_quaternion
UNIT_TOLERANCE = 1e-3


class ReplayError(ValueError):
    """A recorded run or replay setting that cannot be used; the message says why."""


# ---------------------------------------------------------------------------------------------
# quaternion helpers (Hamilton, stored x, y, z, w)


def quaternion_multiply(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Hamilton products ``a * b`` of quaternions (..., 4), (x, y, z, w), broadcast.

    Not normalised: products of unit quaternions are unit, and bad input stays bad (a zero or
    non-finite factor gives a zero or non-finite product), so validity survives the product.
    """
    qa = np.asarray(a, dtype=np.float64)
    qb = np.asarray(b, dtype=np.float64)
    ax, ay, az, aw = np.moveaxis(qa, -1, 0)
    bx, by, bz, bw = np.moveaxis(qb, -1, 0)
    with np.errstate(invalid="ignore", over="ignore"):  # inf * 0 in a bad frame: NaN, wanted
        return np.stack(
            [
                aw * bx + ax * bw + ay * bz - az * by,
                aw * by - ax * bz + ay * bw + az * bx,
                aw * bz + ax * by - ay * bx + az * bw,
                aw * bw - ax * bx - ay * by - az * bz,
            ],
            axis=-1,
        )


def _conjugate(q: FloatArray) -> FloatArray:
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def _unit_quaternion(values: ArrayLike, what: str) -> FloatArray:
    """A (4,) unit quaternion from ``values``; :class:`ReplayError` when it is not one."""
    q = np.asarray(values, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ReplayError(f"{what} must be 4 finite numbers (x, y, z, w), got {values!r}")
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > UNIT_TOLERANCE:
        raise ReplayError(f"{what} must be a unit quaternion (x, y, z, w), its norm is {n:.6f}")
    return q / n


def _readonly(a: FloatArray) -> FloatArray:
    a = np.array(a, dtype=np.float64)
    a.flags.writeable = False
    return a


# ---------------------------------------------------------------------------------------------
# recorded runs


@dataclass(frozen=True, eq=False)
class RecordedRun:
    """One recorded run's pose frames, in bag order (receive order), N >= 1 frames.

    - ``source_stamp`` (N,): the message header stamps, s (Unix time of the tracker).
    - ``receive_time`` (N,): the bag's log time of each message, s (Unix time of the recorder).
    - ``position`` (N, 3): rigid-body origin in the mocap frame, m.
    - ``quaternion`` (N, 4): rigid-body orientation in the mocap frame, (x, y, z, w), as
      recorded (not normalised, not corrected: see :func:`apply`).

    Arrays are read-only copies. ``topic``, ``frame_id`` (of the first message) and ``path``
    say where the frames came from.
    """

    source_stamp: FloatArray
    receive_time: FloatArray
    position: FloatArray
    quaternion: FloatArray
    topic: str = DEFAULT_TOPIC
    frame_id: str = ""
    path: Path | None = None

    def __post_init__(self) -> None:
        stamp = _readonly(np.asarray(self.source_stamp, dtype=np.float64))
        n = stamp.shape[0] if stamp.ndim == 1 else -1
        if n < 1:
            raise ReplayError(f"source_stamp must be (N,) with N >= 1, got {stamp.shape}")
        arrays = {
            "receive_time": ((n,), self.receive_time),
            "position": ((n, 3), self.position),
            "quaternion": ((n, 4), self.quaternion),
        }
        object.__setattr__(self, "source_stamp", stamp)
        for name, (shape, value) in arrays.items():
            a = _readonly(np.asarray(value, dtype=np.float64))
            if a.shape != shape:
                raise ReplayError(f"{name} must have shape {shape}, got {a.shape}")
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return int(self.source_stamp.shape[0])

    @property
    def duration(self) -> float:
        """s from the first to the last source stamp."""
        return float(self.source_stamp[-1] - self.source_stamp[0])

    @property
    def mean_rate(self) -> float:
        """Frames per second over the run ((N - 1) / duration); 0 for a single frame."""
        d = self.duration
        return (len(self) - 1) / d if d > 0 else 0.0


def load_run(path: str | os.PathLike[str], topic: str = DEFAULT_TOPIC) -> RecordedRun:
    """Read the ``geometry_msgs/PoseStamped`` frames of ``topic`` from the bag at ``path``.

    Raises :class:`ReplayError` for a missing file, a file that is not a readable bag, a bag
    without ``topic`` (the message lists the bag's topics), a topic of another message type,
    and a topic without messages.
    """
    from rosbags.highlevel import AnyReader  # heavy import, only where bags are read

    p = Path(path)
    if not p.exists():
        raise ReplayError(f"{p}: no such file")
    stamps: list[float] = []
    received: list[float] = []
    rows: list[tuple[float, ...]] = []
    frame_id = ""
    try:
        with AnyReader([p]) as reader:
            conns = [c for c in reader.connections if c.topic == topic]
            if not conns:
                topics = sorted({c.topic for c in reader.connections})
                raise ReplayError(f"{p}: no topic {topic!r}; the bag has {', '.join(topics)}")
            types = sorted({c.msgtype for c in conns})
            if types != [POSE_TYPE]:
                raise ReplayError(f"{p}: topic {topic!r} is {', '.join(types)}, not {POSE_TYPE}")
            for conn, log_ns, raw in reader.messages(connections=conns):
                msg: Any = reader.deserialize(raw, conn.msgtype)
                if not stamps:
                    frame_id = str(msg.header.frame_id)
                st = msg.header.stamp
                stamps.append(int(st.sec) + int(st.nanosec) * 1e-9)
                received.append(log_ns * 1e-9)
                pos, ori = msg.pose.position, msg.pose.orientation
                rows.append((pos.x, pos.y, pos.z, ori.x, ori.y, ori.z, ori.w))
    except ReplayError:
        raise
    except Exception as exc:  # rosbags raises several types for damaged or foreign files
        raise ReplayError(f"{p}: not a readable bag ({type(exc).__name__}: {exc})") from exc
    if not rows:
        raise ReplayError(f"{p}: topic {topic!r} has no messages")
    data = np.asarray(rows, dtype=np.float64)
    return RecordedRun(
        source_stamp=np.asarray(stamps, dtype=np.float64),
        receive_time=np.asarray(received, dtype=np.float64),
        position=data[:, :3],
        quaternion=data[:, 3:],
        topic=topic,
        frame_id=frame_id,
        path=p,
    )


# ---------------------------------------------------------------------------------------------
# frame transforms


@dataclass(frozen=True, eq=False)
class Transform:
    """A mocap-to-world rigid transform and the rigid-body-frame correction.

    A recorded pose (p, q) of the rigid body in the mocap frame becomes, in the world,
    ``p_w = R p + translation`` and ``q_w = rotation * q * body`` (Hamilton products, R the
    matrix of ``rotation``): ``rotation`` (4,) and ``translation`` (3,) change the frame the
    pose is expressed in, ``body`` (4,) turns the rigid body's own axes into B's (the origin is
    unchanged). Quaternions are unit, (x, y, z, w); inputs are normalised and checked.
    """

    rotation: FloatArray
    translation: FloatArray
    body: FloatArray = field(default_factory=lambda: np.array(IDENTITY_QUATERNION))

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotation", _readonly(_unit_quaternion(self.rotation, "rotation")))
        object.__setattr__(self, "body", _readonly(_unit_quaternion(self.body, "body correction")))
        t = np.asarray(self.translation, dtype=np.float64)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ReplayError(f"translation must be 3 finite numbers, got {self.translation!r}")
        object.__setattr__(self, "translation", _readonly(t))

    @property
    def matrix(self) -> FloatArray:
        """(3, 3) rotation matrix of ``rotation`` (mocap axes in world coordinates)."""
        return matrix_from_quaternion(self.rotation)

    def inverse(self) -> Transform:
        """The transform that maps :func:`apply`'s output back to its input."""
        rt = self.matrix.T
        return Transform(
            rotation=_conjugate(self.rotation),
            translation=-(rt @ self.translation),
            body=_conjugate(self.body),
        )

    def as_7(self) -> tuple[float, ...]:
        """``[x, y, z, qx, qy, qz, qw]`` of the frame change (``body`` not included)."""
        return tuple(float(v) for v in np.concatenate([self.translation, self.rotation]))


def identity_transform(
    body_correction: ArrayLike = STAR_CENTER_BODY_CORRECTION,
) -> Transform:
    """The mocap frame taken as the world (``replay_align = "none"``), with the body correction."""
    return Transform(np.array(IDENTITY_QUATERNION), np.zeros(3), np.asarray(body_correction))


def transform_from_7(
    values: Sequence[float] | ArrayLike,
    *,
    body_correction: ArrayLike = STAR_CENTER_BODY_CORRECTION,
) -> Transform:
    """The explicit ``mocap_to_world`` option: ``[x, y, z, qx, qy, qz, qw]`` (m, unit quaternion).

    The world pose of the mocap frame: a point at the mocap origin is at (x, y, z) in the world,
    and the mocap axes are turned by the quaternion. Raises :class:`ReplayError` for anything
    but 7 finite numbers with a unit quaternion (norm within 1e-3).
    """
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (7,) or not np.all(np.isfinite(v)):
        raise ReplayError(
            f"mocap_to_world must be 7 finite numbers [x, y, z, qx, qy, qz, qw], got {values!r}"
        )
    return Transform(
        rotation=_unit_quaternion(v[3:], "mocap_to_world quaternion"),
        translation=v[:3],
        body=np.asarray(body_correction, dtype=np.float64),
    )


def apply(
    transform: Transform, position: ArrayLike, quaternion: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """World poses of recorded rigid-body poses: positions (..., 3), quaternions (..., 4).

    Leading shapes broadcast. Invalid quaternions are not repaired: zero stays zero and NaN
    stays NaN, so :func:`pose_validity` of the output equals that of the input (to rounding).
    The output quaternions are not sign-normalised (q and -q are the same rotation).
    """
    p = np.asarray(position, dtype=np.float64)
    q = np.asarray(quaternion, dtype=np.float64)
    if p.shape[-1:] != (3,) or q.shape[-1:] != (4,):
        raise ReplayError(f"positions are (..., 3), quaternions (..., 4); got {p.shape}, {q.shape}")
    p_w = p @ transform.matrix.T + transform.translation
    q_w = quaternion_multiply(quaternion_multiply(transform.rotation, q), transform.body)
    return p_w, q_w


def align_to_start(
    run: RecordedRun,
    robot: RobotModel,
    *,
    body_correction: ArrayLike = STAR_CENTER_BODY_CORRECTION,
    max_tilt: float = math.radians(45.0),
) -> Transform:
    """The ``replay_align = "start"`` transform: the run starts at the origin, facing +x.

    With the run's first valid frame (:func:`frame_validity`) and B = the rigid-body frame
    turned by ``body_correction``, O = S_middle,2 = p - R_B ``robot.rigid_body_offset``. The
    transform is a rotation about z by minus the heading of x_B (atan2 of its x, y components)
    and a translation in x, y only, so that O is at world (0, 0, z_O) with heading 0. z is kept
    as recorded (no z translation, no tilt levelling): the mocap's ground plane is the world's
    z = 0 and a recorded pitch or roll at the start is kept.

    Raises :class:`ReplayError` when no frame is valid, or when the first valid frame's z_B is
    more than ``max_tilt`` from up (the heading would be ill-defined, or the frame flipped).
    """
    valid = frame_validity(run)
    if not np.any(valid):
        raise ReplayError("the run has no valid frame to align to")
    i0 = int(np.argmax(valid))
    body = _unit_quaternion(body_correction, "body correction")
    q_b = quaternion_multiply(run.quaternion[i0], body)
    r_b = matrix_from_quaternion(q_b)
    tilt = math.acos(max(-1.0, min(1.0, float(r_b[2, 2]))))
    if tilt > max_tilt:
        raise ReplayError(
            f"frame {i0}: the robot's z axis is {math.degrees(tilt):.1f} deg from up "
            f"(at most {math.degrees(max_tilt):.1f}); cannot align to it"
        )
    origin = run.position[i0] - r_b @ np.asarray(robot.rigid_body_offset, dtype=np.float64)
    yaw = math.atan2(float(r_b[1, 0]), float(r_b[0, 0]))
    c, s = math.cos(-yaw), math.sin(-yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    translation = -(rz @ origin)
    translation[2] = 0.0
    rotation = np.array([0.0, 0.0, math.sin(-yaw / 2.0), math.cos(-yaw / 2.0)])
    return Transform(rotation=rotation, translation=translation, body=body)


def world_transform(
    run: RecordedRun,
    robot: RobotModel,
    *,
    align: Literal["start", "none"] = "start",
    mocap_to_world: Sequence[float] | None = None,
    body_correction: ArrayLike = STAR_CENTER_BODY_CORRECTION,
) -> Transform:
    """The transform the configuration asks for (``TrackerBridgeConfig`` fields).

    An explicit ``mocap_to_world`` wins; otherwise ``align`` ``"start"`` is
    :func:`align_to_start` and ``"none"`` is :func:`identity_transform`.
    """
    if mocap_to_world is not None:
        return transform_from_7(mocap_to_world, body_correction=body_correction)
    if align == "start":
        return align_to_start(run, robot, body_correction=body_correction)
    if align == "none":
        return identity_transform(body_correction)
    raise ReplayError(f"replay_align must be 'start' or 'none', got {align!r}")


# ---------------------------------------------------------------------------------------------
# validity and dropouts


def pose_validity(
    position: ArrayLike, quaternion: ArrayLike, *, tolerance: float = UNIT_TOLERANCE
) -> BoolArray:
    """Valid poses (...,): finite position (..., 3) and finite quaternion (..., 4) whose norm is
    within ``tolerance`` (relative) of 1. A zero quaternion is invalid."""
    p = np.asarray(position, dtype=np.float64)
    q = np.asarray(quaternion, dtype=np.float64)
    finite = np.all(np.isfinite(p), axis=-1) & np.all(np.isfinite(q), axis=-1)
    with np.errstate(invalid="ignore", over="ignore"):
        norm = np.linalg.norm(q, axis=-1)
        unit = np.abs(norm - 1.0) <= tolerance
    return np.asarray(finite & unit, dtype=np.bool_)


def frame_validity(run: RecordedRun, *, tolerance: float = UNIT_TOLERANCE) -> BoolArray:
    """(N,) True where the run's frame is usable (see :func:`pose_validity`)."""
    return pose_validity(run.position, run.quaternion, tolerance=tolerance)


def orientation_jumps(
    quaternion: ArrayLike,
    *,
    max_angle: float = math.pi / 2,
    tolerance: float = UNIT_TOLERANCE,
) -> BoolArray:
    """(N,) True where a frame's orientation is more than ``max_angle`` from the last kept one.

    ``quaternion`` (N, 4). The reference is the first valid quaternion; a flagged frame does
    not move it, a kept one does, so a run of flipped frames is flagged as a whole. At ~120 Hz
    the robot turns a few degrees between frames, so the default (90 deg) only catches the
    mocap's 180 deg flips. Invalid quaternions (see :func:`pose_validity`) are not flagged here
    and do not move the reference.
    """
    q = np.asarray(quaternion, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ReplayError(f"quaternions must be (N, 4), got {q.shape}")
    valid = pose_validity(np.zeros((q.shape[0], 3)), q, tolerance=tolerance)
    out = np.zeros(q.shape[0], dtype=np.bool_)
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return out
    unit = q[idx] / np.linalg.norm(q[idx], axis=1, keepdims=True)
    threshold = math.cos(0.5 * max_angle)  # angle > max_angle  <=>  |q_ref . q| < cos(max/2)
    ref = unit[0]
    for k in range(1, idx.size):
        if abs(float(ref @ unit[k])) < threshold:
            out[idx[k]] = True
        else:
            ref = unit[k]
    return out


def dropouts(source_stamp: ArrayLike, timeout: float) -> IntArray:
    """Indices i (K,) of frames whose gap to the previous frame, stamp[i] - stamp[i-1], exceeds
    ``timeout`` (s): the frame after each dropout. ``source_stamp`` (N,); a backward step or a
    non-finite stamp is not a gap."""
    s = np.asarray(source_stamp, dtype=np.float64)
    if s.ndim != 1:
        raise ReplayError(f"stamps must be (N,), got {s.shape}")
    if not (math.isfinite(timeout) and timeout > 0):
        raise ReplayError(
            f"the dropout timeout must be a positive number of seconds, got {timeout}"
        )
    with np.errstate(invalid="ignore"):
        gap = np.diff(s) > timeout
    return np.asarray(np.flatnonzero(gap) + 1, dtype=np.int64)


# ---------------------------------------------------------------------------------------------
# timing


class ScheduledFrame(NamedTuple):
    """Publish the run's frame ``frame`` (an index) at ``t0 + delay``; ``loop`` counts completed
    passes (0 first)."""

    delay: float
    frame: int
    loop: int


class ReplaySchedule:
    """When to publish which frame: frame i of pass k at ``t0 + k * period + offset[i]``.

    ``source_stamp`` (N,), N >= 1, finite. ``offset[i] = (stamp[i] - stamp[0]) / speed``, made
    non-decreasing (a stamp earlier than its predecessor is published right after it, not
    before). With ``loop``, pass k + 1 starts one frame interval after pass k's last frame:
    ``period = (stamp[-1] - stamp[0] + loop_gap) / speed``, ``loop_gap`` by default the median
    positive interval between stamps. Pure: iterating computes delays, it never sleeps; the
    caller sleeps until ``t0 + frame.delay`` on its own clock, and can offset what it publishes
    (stamps, say) by ``loop * period``.

    Example::

        schedule = ReplaySchedule(run.source_stamp, loop=config.replay_loop)
        t0 = clock.now()
        for delay, i, _loop in schedule:
            clock.sleep_until(t0 + delay)
            publish(world_position[i], world_quaternion[i])
    """

    def __init__(
        self,
        source_stamp: ArrayLike,
        *,
        loop: bool = False,
        speed: float = 1.0,
        loop_gap: float | None = None,
    ) -> None:
        s = np.asarray(source_stamp, dtype=np.float64)
        if s.ndim != 1 or s.size < 1 or not np.all(np.isfinite(s)):
            raise ReplayError(f"a schedule needs (N,) finite stamps, N >= 1, got shape {s.shape}")
        if not (math.isfinite(speed) and speed > 0):
            raise ReplayError(f"speed must be a positive factor, got {speed}")
        offsets = np.maximum.accumulate(s - s[0])
        if loop_gap is None:
            steps = np.diff(offsets)
            steps = steps[steps > 0]
            if loop and steps.size == 0:
                raise ReplayError("looping a run without two distinct stamps needs loop_gap")
            loop_gap = float(np.median(steps)) if steps.size else 0.0
        elif not (math.isfinite(loop_gap) and loop_gap >= 0):
            raise ReplayError(f"loop_gap must be >= 0 s, got {loop_gap}")
        if loop and offsets[-1] + loop_gap <= 0:
            raise ReplayError("looping a run of one instant needs loop_gap > 0")
        self.loop = bool(loop)
        self.speed = float(speed)
        self.offsets: FloatArray = _readonly(offsets / speed)
        self.period = float((offsets[-1] + loop_gap) / speed)

    @property
    def frames_per_loop(self) -> int:
        """N, the frames of one pass."""
        return int(self.offsets.shape[0])

    @property
    def duration(self) -> float:
        """s from the first to the last frame of one pass."""
        return float(self.offsets[-1])

    def delay(self, index: int, loop: int = 0) -> float:
        """s after t0 to publish frame ``index`` of pass ``loop``."""
        return loop * self.period + float(self.offsets[index])

    def frames_from(self, elapsed: float) -> Iterator[ScheduledFrame]:
        """The frames due at or after ``elapsed`` s since t0, in order (endless with ``loop``).

        For a caller that fell behind and wants to skip what is already late.
        """
        if math.isnan(elapsed):
            raise ReplayError("elapsed time is NaN")
        n = self.frames_per_loop
        k = 0
        if self.loop and elapsed > 0:
            k = math.floor(elapsed / self.period)
        i = int(np.searchsorted(self.offsets, elapsed - k * self.period, side="left"))
        if i >= n:
            if not self.loop:
                return
            k, i = k + 1, 0
        loops: Iterator[int] = itertools.count(k) if self.loop else iter((0,))
        for lp in loops:
            base = lp * self.period
            for j in range(i, n):
                yield ScheduledFrame(base + float(self.offsets[j]), j, lp)
            i = 0

    def __iter__(self) -> Iterator[ScheduledFrame]:
        """Every frame from the first (endless with ``loop``)."""
        return self.frames_from(-math.inf)
