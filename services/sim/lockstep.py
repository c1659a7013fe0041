"""The closed loop in one process on the world's clock: the follower's control law, the servo
driver's limits and watchdog, and a simulated world, stepped in lockstep.

What runs is the services' own code, not a copy: ``services.follower.control.control_step``
(the follower's whole law: phases, target switching, every stop check), the servo driver's
``DriverCore`` (its clamps, rate limit and watchdog) and the world (``MujocoWorld`` or the
quasi-static one), with the motion capture's noise and latency (``services.sim.main.Mocap``).
Only the transport is left out: every message arrives the tick it is sent. Time is the
world's (``t = k / rate``), so a run is deterministic for a seed and runs as fast as the world
steps (``flipper experiment``'s ensembles), the simulated clock of METHOD section 8 taken to
its limit.

Each tick (``1 / rate`` s): the mocap frame due now (after the latency) becomes the follower's
pose; the servo sample is the world's joint state now; the follower's command goes into the
driver core, whose targets drive the world for one tick. The run is recorded as a
``shared.run_report.RunLog`` (so the same report is written), plus what only a physics world
can tell: peak flipper torques, peak pitch and roll, rollover.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from services.follower.control import (
    DONE,
    FOLLOWING,
    STOPPED,
    ServoSample,
    control_step,
    follow_plan_from_doc,
    initial_state,
    pose_sample,
    progress,
)
from services.servo_driver.core import DriverCore
from services.servo_driver.limits import limits_of
from services.sim.world import World, WorldError
from shared.deployment import FollowerConfig
from shared.kinematics import PITCH, ROLL
from shared.robot import RobotModel

FloatArray = NDArray[np.float64]

OUTCOME_DONE = "done"
OUTCOME_STOPPED = "stopped"
OUTCOME_TIMEOUT = "timeout"
OUTCOME_ROLLOVER = "rollover"
OUTCOME_WORLD = "world_error"
OUTCOME_STALLED = "stalled"
ROLLOVER_TILT = math.radians(100.0)  # |pitch| or |roll| beyond this: on its back or side


@dataclass
class _Series:
    rows: list[Any] = field(default_factory=list)

    def add(self, *row: Any) -> None:
        self.rows.append(row)

    def column(self, i: int, dtype: Any = np.float64) -> Any:
        return np.array([r[i] for r in self.rows], dtype=dtype)


@dataclass(frozen=True)
class LockstepResult:
    """One run: its outcome (``OUTCOME_*``), the follower's stop reason (if any), the log,
    sim and wall time (s), peaks over the run (pitch, roll in rad; flipper torques (4,) N m,
    NaN for a world without torques) and the final true configuration (NQ,)."""

    outcome: str
    reason: str | None
    log: Any  # shared.run_report.RunLog
    sim_time: float
    wall_time: float
    peak_pitch: float
    peak_roll: float
    peak_torques: FloatArray
    final_q: FloatArray

    @property
    def real_time_factor(self) -> float:
        return self.sim_time / self.wall_time if self.wall_time > 0 else math.inf


def run_lockstep(
    plan_doc: dict[str, Any],
    world: World,
    robot: RobotModel,
    cfg: FollowerConfig,
    *,
    rate: float = 100.0,
    servo_watchdog: float = 0.1,
    mocap: Any = None,
    max_time: float = 120.0,
    tail: float = 0.5,
    stall_time: float = 10.0,
    stall_distance: float = 0.01,
) -> LockstepResult:
    """Follow ``plan_doc`` in ``world`` until done or stopped (plus ``tail`` s), a rollover,
    the world's error, a stall (following, but S_middle,2 not ``stall_distance`` m further
    along than ever before for ``stall_time`` s: stuck, the tracks still turning), or
    ``max_time`` s of world time. ``mocap``: a ``services.sim.main.Mocap`` (noise, latency)
    or None (exact, no latency)."""
    from shared.run_report import RunLog

    if not (rate > 0 and math.isfinite(rate)):
        raise ValueError(f"rate must be positive, got {rate}")
    dt = 1.0 / rate
    plan = follow_plan_from_doc(plan_doc)
    state = initial_state(0.0)
    core = DriverCore(limits_of(robot), servo_watchdog, world.flippers)
    poses, commands, states, statuses = _Series(), _Series(), _Series(), _Series()
    has_torques = hasattr(world, "flipper_torques")  # a physics world's; not in the protocol
    peak_t = np.zeros(4) if has_torques else np.full(4, np.nan)
    peak_pitch = peak_roll = 0.0
    outcome: str | None = None
    end_at: float | None = None
    last_pose = None
    best_along, best_t = -math.inf, 0.0
    wall0 = time.perf_counter()
    k = 0
    t = 0.0
    while True:
        t = k * dt
        position, quat = world.mocap()
        if mocap is not None:
            mocap.observe(t, t, position, quat, True)
            due = mocap.due(t)
            if due:
                p = due[-1]
                last_pose = (np.array(p.position), np.array(p.orientation), p.valid)
        else:
            last_pose = (position, quat, True)
        js = world.joint_state()
        servo = ServoSample(t, js.flippers)
        if last_pose is not None:
            pose = pose_sample(t, last_pose[0], last_pose[1], bool(last_pose[2]), robot)
            out = control_step(plan, state, pose, servo, cfg, robot)
            state = out.state
            poses.add(t, *last_pose[0], *last_pose[1], bool(last_pose[2]))
            cmd = out.command
            flippers = cmd.flippers if cmd.flippers is not None else js.flippers
            core.on_command(t, float(cmd.tracks[0]), float(cmd.tracks[1]), flippers)
            commands.add(t, float(cmd.tracks[0]), float(cmd.tracks[1]), *flippers)
            statuses.add(
                t, state.phase, state.target_index, progress(plan, state), state.stop_reason
            )
        states.add(t, float(js.track_speeds[0]), float(js.track_speeds[1]), *js.flippers)
        q = world.q
        peak_pitch = max(peak_pitch, abs(float(q[PITCH])))
        peak_roll = max(peak_roll, abs(float(q[ROLL])))
        if has_torques:
            peak_t = np.maximum(peak_t, np.abs(np.asarray(world.flipper_torques)))  # type: ignore[attr-defined]
        if max(abs(float(q[PITCH])), abs(float(q[ROLL]))) > ROLLOVER_TILT and outcome is None:
            outcome, end_at = OUTCOME_ROLLOVER, t
        if state.phase == FOLLOWING and math.isfinite(state.along):
            if state.along > best_along + stall_distance or best_along == -math.inf:
                best_along, best_t = state.along, t
            elif t - best_t > stall_time and outcome is None:
                outcome, end_at = OUTCOME_STALLED, t
        if state.phase in (DONE, STOPPED) and outcome is None:
            outcome = OUTCOME_DONE if state.phase == DONE else OUTCOME_STOPPED
            end_at = t + tail
        if end_at is not None and t >= end_at:
            break
        if t >= max_time:
            outcome = outcome or OUTCOME_TIMEOUT
            break
        tg = core.targets(t)
        try:
            world.step(dt, tg.track_left, tg.track_right, tg.flippers)
        except WorldError:
            outcome = OUTCOME_WORLD
            break
        k += 1
    wall = time.perf_counter() - wall0

    def floats(s: _Series, cols: range) -> FloatArray:
        if not s.rows:
            return np.zeros((0, len(cols)))
        return np.array([[r[i] for i in cols] for r in s.rows], dtype=np.float64)

    log = RunLog(
        pose_t=poses.column(0) if poses.rows else np.zeros(0),
        pose_position=floats(poses, range(1, 4)),
        pose_quaternion=floats(poses, range(4, 8)),
        pose_valid=poses.column(8, bool) if poses.rows else np.zeros(0, bool),
        command_t=commands.column(0) if commands.rows else np.zeros(0),
        command_track_left=commands.column(1) if commands.rows else np.zeros(0),
        command_track_right=commands.column(2) if commands.rows else np.zeros(0),
        command_flippers=floats(commands, range(3, 7)),
        state_t=states.column(0),
        state_track_left=states.column(1),
        state_track_right=states.column(2),
        state_flippers=floats(states, range(3, 7)),
        status_t=statuses.column(0) if statuses.rows else np.zeros(0),
        status_state=tuple(r[1] for r in statuses.rows),
        status_target_index=statuses.column(2, np.int64) if statuses.rows else np.zeros(0, int),
        status_progress=statuses.column(3) if statuses.rows else np.zeros(0),
        status_reason=tuple(r[4] for r in statuses.rows),
    )
    assert outcome is not None
    return LockstepResult(
        outcome=outcome,
        reason=state.stop_reason,
        log=log,
        sim_time=t,
        wall_time=wall,
        peak_pitch=peak_pitch,
        peak_roll=peak_roll,
        peak_torques=peak_t,
        final_q=world.q,
    )


__all__ = [
    "OUTCOME_DONE",
    "OUTCOME_ROLLOVER",
    "OUTCOME_STALLED",
    "OUTCOME_STOPPED",
    "OUTCOME_TIMEOUT",
    "OUTCOME_WORLD",
    "LockstepResult",
    "run_lockstep",
]
