"""Follow one given plan with the whole stack of services, on the simulated world's clock.

:func:`run_plan_on_stack` is ``flipper experiment --engine stack``: it starts the all-in-one
simulation (router, sim, mapper, planner, tracker bridge, servo driver, follower) as
processes on a free local port with ``[time] source = "sim"`` (METHOD section 8: every
timer of every service on the world's ``sim/clock``, the world paced at ``speed`` at most and
in ``lockstep``: it steps on only once the command answering its last mocap frame came), hands
the follower the plan through ``follower/execute``, records the run's streams and watches it
until the follower says ``done`` or ``stopped``, the robot stalls (following, but S_middle,2
no ``stall_distance`` further along the path for ``stall_time`` s of simulated time: the
run is then stopped through ``follower/stop``), or ``max_time`` s of simulated time pass.

The run log's times are the world's: each sample's receive time mapped through the
``sim/clock`` ticks received beside it (wall -> simulated), so the figures and the errors
read as in the lockstep engine (``services.sim.lockstep``), whatever the pace.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shared.demo import RunRecorder, ServiceLog, free_port, local_env
from shared.operator_cli import StatusWatcher
from shared.service import subscribe_in_order

log = logging.getLogger("flipper.stack_run")

OUTCOME_DONE = "done"
OUTCOME_STOPPED = "stopped"
OUTCOME_STALLED = "stalled"
OUTCOME_TIMEOUT = "timeout"
STATUS_POLL = 0.05  # s of wall time the watch waits for a new follower status
TAIL = 0.5  # s of simulated time recorded after the run ends (the last states)


@dataclass(frozen=True)
class StackRun:
    """One run on the stack: ``outcome`` (``OUTCOME_*``), the follower's stop ``reason``, the
    run log (``shared.run_report.RunLog``, simulated seconds since the run's start), the
    simulated and wall seconds the run took, and the services that died meanwhile."""

    outcome: str
    reason: str | None
    log: Any
    sim_time: float
    wall_time: float
    services_died: tuple[str, ...]

    @property
    def real_time_factor(self) -> float:
        return self.sim_time / self.wall_time if self.wall_time > 0 else float("inf")


class _Ticks:
    """The ``sim/clock`` ticks as (wall receive time, simulated time) pairs."""

    def __init__(self, session: Any, key: str) -> None:
        from shared.codec import MessageError, decode
        from shared.messages import SimClockTick

        self._lock = threading.Lock()
        self.pairs: list[tuple[float, float]] = []

        def cb(sample: Any) -> None:
            t = time.monotonic()
            try:
                tick = decode(sample.payload.to_bytes(), SimClockTick)
            except MessageError:
                return
            with self._lock:
                self.pairs.append((t, tick.time))

        # in arrival order, as the run recorder's: the ticks' receive times on the streams'
        # timeline (the wall-to-sim map below interpolates them)
        self._sub = subscribe_in_order(session, key, cb)

    def now(self) -> float:
        """The latest simulated time received (NaN before the first tick)."""
        with self._lock:
            return self.pairs[-1][1] if self.pairs else float("nan")

    def to_sim(self, wall: np.ndarray) -> np.ndarray:
        """Wall receive times (monotonic s) as simulated times (s), by the ticks."""
        with self._lock:
            pairs = np.array(self.pairs, dtype=np.float64).reshape(-1, 2)
        if len(pairs) < 2:
            raise RuntimeError("fewer than two sim/clock ticks: the world did not run")
        return np.interp(wall, pairs[:, 0], pairs[:, 1])

    def close(self) -> None:
        self._sub.undeclare()


def run_plan_on_stack(
    doc: dict[str, Any],
    *,
    map_spec: str,
    map_goal: float,
    sim: dict[str, Any],
    follower: dict[str, Any],
    speed: float,
    logs: Path,
    max_time: float = 120.0,
    stall_time: float = 10.0,
    stall_distance: float = 0.01,
) -> StackRun:
    """Follow plan ``doc`` on the whole stack over ``map_spec`` (the mapper's map made for a
    run from (0, 0) to (``map_goal``, 0), as the plan's was: the follower checks that its
    sha256 is the plan's), with ``sim`` and ``follower`` section settings, the world at
    ``speed``. The services' logs go to ``logs``. RuntimeError when the stack does not come
    up or refuses the plan."""
    from shared.client import client_session, execute, stop
    from shared.keys import Keys
    from shared.launcher import Launcher, load_spec
    from shared.messages import ErrorReply, ExecuteRequest

    port = free_port()
    env = local_env(
        port,
        time={"source": "sim", "speed": speed, "lockstep": True},
        mapper={"map": map_spec, "start": [0.0, 0.0], "goal": [map_goal, 0.0]},
        sim={"map": map_spec, **sim},
        follower=follower,
    )
    spec, cfg_path = load_spec(None)
    spec = spec.model_copy(update={"services": [s for s in spec.services if s.name != "recorder"]})
    logs.mkdir(parents=True, exist_ok=True)
    t_up = time.monotonic()
    with Launcher(spec, cfg_path, env=env, log_dir=logs, out=ServiceLog()) as launcher:
        cfg = launcher.cfg
        keys = Keys(cfg.zenoh.prefix)
        log.debug("stack up in %.1f s on port %d", time.monotonic() - t_up, port)
        with client_session(cfg) as session:
            ticks = _Ticks(session, keys.sim_clock)
            recorder = RunRecorder(session, keys)
            status = StatusWatcher(session, keys)
            try:
                ex = execute(session, keys, ExecuteRequest(plan=doc), timeout=60.0)
                if isinstance(ex, ErrorReply):
                    raise RuntimeError(f"the follower refused the plan: {ex.error}: {ex.message}")
                recorder.restart()
                t_wall0 = time.monotonic()
                t_sim0 = ticks.now()
                configurations = doc["configurations"]
                length = float(configurations[-1]["s"]) - float(configurations[0]["s"])
                outcome, reason = _watch(
                    session,
                    keys,
                    ex.run_id,
                    status,
                    ticks,
                    t_sim0,
                    max_time,
                    (stall_time, stall_distance / max(length, stall_distance)),
                    stop,
                )
                t_end = ticks.now()
                while ticks.now() < t_end + TAIL and launcher.dead() == []:
                    time.sleep(STATUS_POLL)
                wall = time.monotonic() - t_wall0
                run_log = recorder.run_log(time_map=ticks.to_sim)
            finally:
                status.close()
                recorder.close()
                ticks.close()
            dead = tuple(f"{n} (exit {c})" for n, c in launcher.dead())
    return StackRun(outcome, reason, run_log, t_end - t_sim0, wall, dead)


def _watch(
    session: Any,
    keys: Any,
    run_id: str,
    status: StatusWatcher,
    ticks: _Ticks,
    t_sim0: float,
    max_time: float,
    stall: tuple[float, float],
    stop: Any,
) -> tuple[str, str | None]:
    """Watch run ``run_id`` on ``follower/status`` to its end (``(outcome, reason)``); stops
    it on a stall (``stall``: no gain in progress of the fraction ``stall[1]`` for
    ``stall[0]`` s of simulated time) or at ``max_time`` s."""
    stall_time, stall_progress = stall
    best_s, best_t = -np.inf, t_sim0
    while True:
        s = status.next(STATUS_POLL)
        now = ticks.now()
        if s is not None and s.run_id == run_id:
            if s.state in ("done", "stopped"):
                return (OUTCOME_DONE, None) if s.state == "done" else (OUTCOME_STOPPED, s.reason)
            if s.state == "following" and s.progress > best_s + stall_progress:
                best_s, best_t = s.progress, now
        if now - t_sim0 > max_time:
            stop(session, keys, reason="experiment: max_time")
            return OUTCOME_TIMEOUT, f"not done after {max_time:g} s of simulated time"
        if best_s > -np.inf and now - best_t > stall_time:
            stop(session, keys, reason="experiment: stalled")
            return OUTCOME_STALLED, (
                f"no progress along the path for {stall_time:g} s of simulated time"
            )


def as_run_result(run: StackRun, robot: Any) -> Any:
    """The run as the lockstep engine's ``LockstepResult``: peaks of pitch and roll and the
    final configuration from the tracked poses (the stack has no view of the world's true
    state; its flippers from the last measured servo state), a rollover when a peak passes
    ``ROLLOVER_TILT``, flipper torques NaN (the servo state carries no torque)."""
    from services.follower.control import pose_sample
    from services.sim.lockstep import OUTCOME_ROLLOVER, ROLLOVER_TILT, LockstepResult
    from shared.kinematics import FLIPPERS, NQ, OX, OZ, PITCH, ROLL, YAW

    lg = run.log
    samples = [
        pose_sample(t, p, q, bool(v), robot)
        for t, p, q, v in zip(
            lg.pose_t, lg.pose_position, lg.pose_quaternion, lg.pose_valid, strict=True
        )
    ]
    valid = [s for s in samples if s.valid]
    if not valid:
        raise RuntimeError("no valid tracked pose in the run")
    peak_pitch = max(abs(s.pitch) for s in valid)
    peak_roll = max(abs(s.roll) for s in valid)
    last = valid[-1]
    q = np.full(NQ, np.nan)
    q[OX : OZ + 1] = last.origin
    q[YAW], q[PITCH], q[ROLL] = last.yaw, last.pitch, last.roll
    if len(lg.state_flippers):
        q[list(FLIPPERS)] = lg.state_flippers[-1]
    rolled = max(peak_pitch, peak_roll) > ROLLOVER_TILT
    return LockstepResult(
        outcome=OUTCOME_ROLLOVER if rolled else run.outcome,
        reason=run.reason,
        log=lg,
        sim_time=run.sim_time,
        wall_time=run.wall_time,
        peak_pitch=peak_pitch,
        peak_roll=peak_roll,
        peak_torques=np.full(4, np.nan),
        final_q=q,
    )
