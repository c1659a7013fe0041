"""``flipper-follower``: the closed loop that follows a plan (METHOD section 6).

The loop is driven by the pose stream: one control step (``services.follower.control``, a
pure function) per new ``tracker/pose``, and one ``servo/command`` per step; when no pose
arrives for ``pose_timeout`` (50 ms) the same thread wakes, stops the run and commands the
tracks to zero. This module only moves data: decode, call the control law, encode, publish.

- ``follower/execute`` (query): a plan, or a plan request the follower sends to the planner
  itself. Checked before it is accepted: the plan is valid, its map is the live map
  (``sha256`` of ``map/elevation``), its robot is this robot, no run is in progress (``busy``),
  the robot's measured pose is fresh and within 3 cm and 5 deg of configuration 0
  (``precondition``). Then the run starts in ``preparing`` (flippers to configuration 0).
- ``follower/stop`` (put): stop now; stays stopped until the next execute.
- ``follower/status``: on every change and at ``status_rate`` Hz while running (1 Hz idle).
- Invalid poses (``valid: false``) are ignored, as the contract says: their values are not
  used, and if tracking stays lost the 50 ms timer stops the robot.
"""

from __future__ import annotations

import argparse
import collections
import logging
import math
import secrets
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from services.follower.control import (
    ACTIVE_PHASES,
    STOPPED,
    Command,
    FollowerState,
    FollowPlan,
    PoseSample,
    ServoSample,
    check_start,
    check_timeouts,
    control_step,
    follow_plan_from_doc,
    hold_command,
    initial_state,
    pose_sample,
    progress,
    stop,
)
from services.follower.path_watch import Blocked, check_settings, first_blocked
from shared.codec import MessageError, decode, encode
from shared.contact import warm_up
from shared.deployment import DeploymentConfig
from shared.elevation import MapError
from shared.kinematics import OX, OY
from shared.map_wire import map_from_message
from shared.messages import (
    ErrorReply,
    ExecuteReply,
    ExecuteRequest,
    FollowerStatus,
    InflatedMapMessage,
    MapMessage,
    PlanReply,
    PlanRequest,
    Pose,
    RunPlan,
    ServoCommand,
    ServoState,
    StopRequest,
)
from shared.plan_io import PlanFileError, validate_plan
from shared.planner_config import PlannerConfig
from shared.robot import RobotFileError, RobotModel, load_robot, robot_from_dict
from shared.scheduling import to_background
from shared.service import (
    LatestValue,
    QueryServer,
    SampleQueue,
    ServiceContext,
    log_limited,
    main_of,
)

log = logging.getLogger("flipper.follower")

IDLE_STATUS_PERIOD = 1.0
MAP_WATCH_POLL = 0.2  # s: how soon the map watch looks at a run that has just started
REPLAN_POLL = 0.01  # s between looks at a blocked run, waiting for the loop to stop it


class _ExecuteError(Exception):
    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass
class Run:
    run_id: str
    plan: FollowPlan
    state: FollowerState
    doc: dict[str, Any] = field(default_factory=dict)  # the plan document
    # the clearance settings the map watch checks the rest of the path with: the plan's own
    check: PlannerConfig = field(default_factory=PlannerConfig)


@dataclass(frozen=True)
class PathBlock:
    """A changed map rules out a configuration still ahead of run ``run_id``."""

    run_id: str
    blocked: Blocked
    seq: int


class LinkWatch:
    """Whether the services a run depends on across the radio link (``[follower]
    stop_on_link_loss``, e.g. the base station's planner) are up, by their liveliness tokens.
    The callback only records PUT / DELETE; the loop reads :meth:`missing`."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names = names
        self._up: dict[str, bool] = {n: False for n in names}

    def callback(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if name in self._up:
            self._up[name] = sample.kind != zenoh.SampleKind.DELETE

    def missing(self) -> list[str]:
        return [n for n in self.names if not self._up[n]]


class Follower:
    """The follower's state shared between the loop thread and the execute worker."""

    def __init__(self, ctx: ServiceContext, robot: RobotModel) -> None:
        self.ctx = ctx
        self.cfg = ctx.cfg.follower
        self.robot = robot
        self.lock = threading.Lock()
        self.run: Run | None = None
        self.pending: Run | None = None
        self.block: PathBlock | None = None  # set by the map watch, read by the loop
        self.links = LinkWatch(tuple(self.cfg.stop_on_link_loss))
        self.clock = ctx.clock  # [time] source: every timer of the follower runs on it
        self.maps = LatestValue()
        self.poses = LatestValue(self.clock)
        self.servo = LatestValue(self.clock)
        self.stops = SampleQueue(16, self.clock)
        self._servo_cache: tuple[int, ServoSample | None] = (0, None)
        self.last_pose: PoseSample | None = None
        self.step_times: collections.deque[float] = collections.deque(maxlen=200)
        # (receive time, arrival count) of recent poses: the input's arrival rate counts every
        # pose that reached the subscriber, also those a newer one replaced before a step
        self.pose_arrivals: collections.deque[tuple[float, int]] = collections.deque(maxlen=200)

    # --- inputs ---------------------------------------------------------------------------
    def servo_sample(self) -> ServoSample | None:
        item = self.servo.latest()
        if item is None:
            return None
        count, cached = self._servo_cache
        if count == item.count:
            return cached
        try:
            m = decode(item.payload, ServoState)
        except MessageError as exc:
            log_limited(log, "servo", logging.WARNING, "servo/state ignored: %s", exc)
            return cached
        sample = ServoSample(t=item.t, flippers=np.array(m.flippers()), error=m.first_error())
        self._servo_cache = (item.count, sample)
        return sample

    def latest_pose(self) -> PoseSample | None:
        item = self.poses.latest()
        if item is None:
            return None
        try:
            m = decode(item.payload, Pose)
        except MessageError as exc:  # the loop says so too; here it is why none is usable
            log_limited(log, "latest-pose", logging.WARNING, "latest tracker/pose: %s", exc)
            return None
        return pose_sample(item.t, m.position, m.orientation, m.valid, self.robot)

    # --- execute ------------------------------------------------------------------------
    def _live_map_sha(self) -> str:
        for reply in self.ctx.session.get(
            self.ctx.keys.map_elevation, timeout=self.cfg.map_query_timeout
        ):
            if reply.ok is not None:
                try:
                    return decode(reply.ok.payload.to_bytes(), MapMessage).sha256
                except MessageError as exc:
                    raise _ExecuteError(
                        "precondition", f"the live map is unreadable: {exc}"
                    ) from None
        raise _ExecuteError("precondition", "no live map to check the plan against (mapper down?)")

    def _plan_from_planner(self, req: ExecuteRequest) -> dict[str, Any]:
        assert req.request is not None
        timeout = self.cfg.plan_timeout
        for reply in self.ctx.session.get(
            self.ctx.keys.plan, payload=encode(req.request), timeout=timeout
        ):
            if reply.ok is not None:
                try:
                    return decode(reply.ok.payload.to_bytes(), PlanReply).plan_document()
                except MessageError as exc:
                    raise _ExecuteError(
                        "planner", f"the planner's reply is not a plan: {exc}"
                    ) from None
            assert reply.err is not None
            try:
                err = decode(reply.err.payload.to_bytes(), ErrorReply)
            except MessageError as exc:
                raise _ExecuteError("planner", f"unreadable planner error: {exc}") from None
            code = "no_path" if err.error == "no_path" else "planner"
            raise _ExecuteError(code, f"planner: {err.error}: {err.message}")
        raise _ExecuteError("planner", f"no answer from the planner within {timeout:g} s")

    def execute(self, query: zenoh.Query) -> None:
        try:
            reply = self._execute(query)
        except _ExecuteError as exc:
            # rate limited per code: a flood of bad queries cannot flood the log (each one
            # still gets its error reply)
            log_limited(
                log,
                f"execute-{exc.code}",
                logging.WARNING,
                "execute refused: %s: %s",
                exc.code,
                exc.message,
            )
            query.reply_err(encode(ErrorReply(error=exc.code, message=exc.message)))
            return
        query.reply(self.ctx.keys.follower_execute, encode(reply))

    def _execute(self, query: zenoh.Query) -> ExecuteReply:
        if query.payload is None:
            raise _ExecuteError("bad_request", "the execute query has no payload")
        try:
            req = decode(query.payload.to_bytes(), ExecuteRequest)
        except MessageError as exc:
            raise _ExecuteError("bad_request", str(exc)) from None
        if self.busy():
            raise _ExecuteError("busy", "a run is in progress (stop it first)")
        doc = req.plan if req.plan is not None else self._plan_from_planner(req)
        return self.accept(doc)

    def accept(self, doc: dict[str, Any]) -> ExecuteReply:
        """Check a plan document against the live robot, map and pose; start it as the next
        run (the operator's execute and the replan after a blocked path both come here)."""
        try:
            doc = validate_plan(doc)
            plan = follow_plan_from_doc(doc)
        except (PlanFileError, ValueError, KeyError) as exc:
            raise _ExecuteError("bad_request", f"not a valid plan: {exc}") from None
        try:
            plan_robot = robot_from_dict(dict(doc["robot"]), "plan robot")
        except RobotFileError as exc:
            raise _ExecuteError("bad_request", str(exc)) from None
        if not plan_robot.matches(self.robot):
            raise _ExecuteError("precondition", "the plan was made for another robot")
        live_sha = self._live_map_sha()
        if doc["map"]["sha256"] != live_sha:
            raise _ExecuteError(
                "precondition",
                f"the plan's map ({doc['map']['sha256'][:12]}) is not the live map "
                f"({live_sha[:12]})",
            )
        pose = self.latest_pose()
        if pose is None or not pose.valid:
            raise _ExecuteError("precondition", "no valid tracked pose")
        age = self.clock.now() - pose.t
        if age > self.cfg.start_pose_max_age:
            raise _ExecuteError("precondition", f"the latest pose is {age:.2f} s old")
        why = check_start(plan, pose, self.robot, self.cfg)
        if why is not None:
            raise _ExecuteError("precondition", why)
        if self.servo_sample() is None:
            raise _ExecuteError("precondition", "no servo state (servo driver down?)")
        gone = self.links.missing()
        if gone:
            raise _ExecuteError(
                "precondition", f"not reachable (stop_on_link_loss): {', '.join(gone)}"
            )
        check, why_default = check_settings(doc)
        run = Run(secrets.token_hex(6), plan, initial_state(self.clock.now()), dict(doc), check)
        if why_default is not None:
            log.warning(
                "run %s: %s; the map watch checks its path with the default settings",
                run.run_id,
                why_default,
            )
        # the plan goes out before the run's first status, so a recorder files it first
        self.ctx.session.put(
            self.ctx.keys.follower_plan,
            encode(RunPlan(run_id=run.run_id, plan=run.doc)),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        with self.lock:
            if self.busy_locked():
                raise _ExecuteError("busy", "a run is in progress (stop it first)")
            self.pending = run
        log.info("run %s accepted: %d configurations", run.run_id, plan.size)
        return ExecuteReply(configurations=plan.size, run_id=run.run_id)

    # --- a changed map during a run ----------------------------------------------------------
    def watch_maps(self) -> None:
        """The map-watch thread: each new ``map/inflated`` during a run is checked against the
        rest of the run's path (``path_watch.first_blocked``); a blocked path is handed to the
        loop (which stops the run at once) and, with ``replan_on_block``, a new plan from the
        configuration just passed is asked for and started like an operator's execute."""
        to_background()  # a path check may take long: never at the control loop's priority
        seen = 0
        checked: tuple[str, int] | None = None  # (run id, map count) of the last check
        while not self.ctx.stop.is_set():
            woke = self.maps.wait_newer(seen, MAP_WATCH_POLL)
            if woke is not None:
                seen = woke.count
            run = self.run
            if run is None or run.state.phase not in ACTIVE_PHASES:
                continue
            # the latest map against this run, once: also a map that came while the run was
            # accepted but not yet started (it would otherwise be passed over for good)
            item = self.maps.latest()
            if item is None or checked == (run.run_id, item.count):
                continue
            checked = (run.run_id, item.count)
            try:
                msg = decode(item.payload, InflatedMapMessage)
                if msg.sha256 == run.doc.get("map", {}).get("sha256"):
                    continue  # the map the plan was made on (the usual case at a run's start)
                inflated = map_from_message(msg)
            except (MessageError, MapError) as exc:
                log_limited(log, "map", logging.WARNING, "map/inflated ignored: %s", exc)
                continue
            t0 = time.perf_counter()
            b = first_blocked(
                run.plan.configurations, run.state.target_index, inflated, self.robot, run.check
            )
            took = time.perf_counter() - t0
            if b is None:
                log.info(
                    "map seq %d: the rest of run %s is still clear (%.0f ms)",
                    msg.seq,
                    run.run_id,
                    took * 1e3,
                )
                continue
            log.warning(
                "map seq %d: configuration %d of run %s fails %s (%.3f m) (%.0f ms)",
                msg.seq,
                b.index,
                run.run_id,
                b.check,
                b.clearance,
                took * 1e3,
            )
            self.block = PathBlock(run.run_id, b, msg.seq)
            if self.cfg.replan_on_block:
                self._replan(run)

    def _replan(self, run: Run) -> None:
        """Ask for a new plan from the configuration the stopped run passed last; start it."""
        deadline = self.clock.now() + self.cfg.replan_stop_wait  # the follower's clock
        while run.state.phase in ACTIVE_PHASES and self.clock.now() < deadline:
            # the loop stops the run at its next step
            if self.ctx.stop.wait(self.clock.wall_timeout(REPLAN_POLL)):
                return
        if run.state.phase in ACTIVE_PHASES:
            log.error("run %s: not stopped after its path was blocked; not replanning", run.run_id)
            return
        i = max(run.state.target_index - 1, 0)
        q0 = run.plan.configurations[i]
        start = (float(q0[OX]), float(q0[OY]))
        doc = run.doc
        req = PlanRequest(
            start=start,
            goal=(float(doc["goal"][0]), float(doc["goal"][1])),
            step=float(doc["step"]),
            start_configuration=[float(v) for v in q0],
        )
        try:
            reply = self.accept(self._plan_from_planner(ExecuteRequest(request=req)))
        except _ExecuteError as exc:
            log.warning(
                "run %s: no new plan after the blocked path: %s: %s",
                run.run_id,
                exc.code,
                exc.message,
            )
            return
        log.warning(
            "run %s: path blocked; replanned from configuration %d as run %s",
            run.run_id,
            i,
            reply.run_id,
        )

    def busy_locked(self) -> bool:
        if self.pending is not None:
            return True
        return self.run is not None and self.run.state.phase in ACTIVE_PHASES

    def busy(self) -> bool:
        with self.lock:
            return self.busy_locked()


def _command_message(
    cmd: Command, measured: ServoSample | None, pose_stamp: float | None = None
) -> ServoCommand | None:
    f = cmd.flippers
    if f is None:
        if measured is None:
            return None
        f = measured.flippers
    return ServoCommand(
        track_left=float(cmd.tracks[0]),
        track_right=float(cmd.tracks[1]),
        alpha_l=float(f[0]),
        alpha_r=float(f[1]),
        beta_l=float(f[2]),
        beta_r=float(f[3]),
        pose_source_stamp=pose_stamp,
    )


def _rate(times: collections.deque[float], now: float) -> float:
    """Events per second over the recent ``times`` (0 when the last is over 0.5 s before
    ``now``; one clock for all)."""
    if len(times) < 2:
        return 0.0
    span = times[-1] - times[0]
    if span <= 0 or now - times[-1] > 0.5:
        return 0.0
    return (len(times) - 1) / span


def _arrival_rate(arrivals: collections.deque[tuple[float, int]], now: float) -> float:
    """Arrivals per second over the recent (time, count) pairs (0 when stale at ``now``)."""
    if len(arrivals) < 2:
        return 0.0
    (t0, c0), (t1, c1) = arrivals[0], arrivals[-1]
    if t1 <= t0 or now - t1 > 0.5:
        return 0.0
    return (c1 - c0) / (t1 - t0)


def _status(f: Follower, run: Run | None) -> FollowerStatus:
    pose = f.last_pose
    now = f.clock.now()
    common: dict[str, Any] = {
        "loop_rate": _rate(f.step_times, now),
        "pose_rate": _arrival_rate(f.pose_arrivals, now),
    }
    if pose is not None and pose.valid:
        common.update(
            position=tuple(float(v) for v in pose.origin),
            yaw=float(pose.yaw),
            pitch=float(pose.pitch),
            roll=float(pose.roll),
        )
    if run is None:
        return FollowerStatus(state="idle", target_index=0, progress=0.0, **common)
    st = run.state
    flippers = st.command_flippers if st.command_flippers is not None else np.zeros(4)
    return FollowerStatus(
        state=st.phase,
        target_index=st.target_index,
        progress=min(max(progress(run.plan, st), 0.0), 1.0),
        reason=st.stop_reason,
        run_id=run.run_id,
        configurations=run.plan.size,
        track_left=float(st.tracks[0]),
        track_right=float(st.tracks[1]),
        flippers=(float(flippers[0]), float(flippers[1]), float(flippers[2]), float(flippers[3])),
        **common,
    )


def _body(ctx: ServiceContext) -> None:
    cfg = ctx.cfg.follower
    robot = load_robot(cfg.robot)
    f = Follower(ctx, robot)
    clock = f.clock
    k = ctx.keys
    subs = [
        ctx.session.declare_subscriber(k.tracker_pose, f.poses.callback),
        ctx.session.declare_subscriber(k.servo_state, f.servo.callback),
        ctx.session.declare_subscriber(k.follower_stop, f.stops.callback),
        ctx.session.declare_subscriber(k.map_inflated, f.maps.callback),
    ]
    links = [
        ctx.session.liveliness().declare_subscriber(k.alive(n), f.links.callback, history=True)
        for n in f.links.names
    ]
    watch = threading.Thread(target=f.watch_maps, name="map-watch", daemon=True)
    watch.start()
    pub_cmd = ctx.session.declare_publisher(k.servo_command, express=True)
    pub_status = ctx.session.declare_publisher(
        k.follower_status, congestion_control=zenoh.CongestionControl.BLOCK
    )
    server = QueryServer(
        ctx.session,
        k.follower_execute,
        f.execute,
        workers=1,
        log=ctx.log,
        internal_reply=lambda m: encode(ErrorReply(error="internal", message=m)),
        busy_reply=lambda: encode(ErrorReply(error="busy", message="execute queue full")),
        max_pending=2,
    )
    seen = 0
    last_pose_t: float | None = None
    last_status = 0.0
    last_phase: str | None = None

    def send(cmd: Command, pose_stamp: float | None = None) -> None:
        msg = _command_message(cmd, f.servo_sample(), pose_stamp)
        if msg is not None:
            pub_cmd.put(encode(msg))

    def publish_status(run: Run | None) -> None:
        nonlocal last_status, last_phase
        pub_status.put(encode(_status(f, run)))
        last_status = clock.now()
        last_phase = run.state.phase if run is not None else "idle"

    def halt(run: Run, reason: str) -> None:
        """Stop a run now: tracks to zero, flippers held, and the status says why."""
        run.state = stop(run.state, reason)
        send(hold_command(run.state))  # the stop command first, before anything slower
        publish_status(run)
        ctx.log.warning("run %s stopped: %s", run.run_id, run.state.stop_reason)

    try:
        # the path watch's clearance kernels, compiled or loaded now rather than mid-run
        ctx.log.info("path-check kernels ready in %.2f s", warm_up())
        publish_status(None)
        ctx.ready()
        while not ctx.stop.is_set():
            run = f.run
            active = run is not None and run.state.phase in ACTIVE_PHASES
            wait = 0.1
            if active and last_pose_t is not None:
                wait = max(0.0, cfg.pose_timeout - (clock.now() - last_pose_t)) + 1e-4
            elif active:
                wait = cfg.pose_timeout
            item = f.poses.wait_newer(seen, wait)
            now = clock.now()
            # a new run replaces a finished one
            with f.lock:
                if f.pending is not None:
                    f.run, f.pending = f.pending, None
                    run = f.run
                    last_pose_t = None
                    publish_status(run)
            # operator stop
            while (stop_item := f.stops.get(0.0)) is not None:
                try:
                    req = decode(stop_item.payload, StopRequest)
                    why = req.reason
                except MessageError as exc:
                    log_limited(ctx.log, "stop", logging.WARNING, "follower/stop: %s", exc)
                    why = "operator (unreadable stop request)"
                if run is not None and run.state.phase in ACTIVE_PHASES:
                    halt(run, f"cancelled: stop requested ({why})")
            if run is not None and run.state.phase in ACTIVE_PHASES:
                # the link to a service the run depends on is gone (its liveliness token)
                gone = f.links.missing()
                if gone:
                    halt(run, f"link_lost: {', '.join(gone)} gone (liveliness; stop_on_link_loss)")
                # a changed map rules out the path ahead (the map watch found it)
                block = f.block
                if block is not None and block.run_id == run.run_id:
                    b = block.blocked
                    halt(
                        run,
                        f"path_blocked: configuration {b.index} (s = {run.plan.s[b.index]:.3f} m)"
                        f" fails {b.check} on the changed map (seq {block.seq})",
                    )
            # a pose that is not a valid message, or says tracking is lost, drives nothing;
            # the timeouts and the status below go on as with no pose at all
            m: Pose | None = None
            if item is not None:
                seen = item.count
                try:
                    m = decode(item.payload, Pose)
                except MessageError as exc:
                    log_limited(ctx.log, "pose", logging.WARNING, "tracker/pose ignored: %s", exc)
                else:
                    f.pose_arrivals.append((item.t, item.count))
                    if not m.valid:
                        log_limited(ctx.log, "invalid", logging.WARNING, "invalid pose ignored")
                        m = None
            if item is not None and m is not None:
                pose = pose_sample(item.t, m.position, m.orientation, m.valid, robot)
                f.last_pose = pose
                last_pose_t = item.t
                if run is not None and run.state.phase != "idle":
                    servo = f.servo_sample()
                    if servo is None:
                        servo = ServoSample(t=-math.inf, flippers=np.full(4, np.nan))
                    was = run.state.phase
                    out = control_step(
                        run.plan,
                        run.state,
                        pose,
                        servo,
                        cfg,
                        robot,
                        lateral_gain=cfg.lateral_gain,
                        lateral_yaw_max=cfg.lateral_yaw_max,
                    )
                    run.state = out.state
                    # done and stopped runs keep commanding: tracks 0, flippers held
                    send(out.command, m.source_stamp)
                    f.step_times.append(item.t)
                    if out.event is not None and run.state.phase != was:
                        if run.state.phase == STOPPED:
                            ctx.log.warning("run %s stopped: %s", run.run_id, run.state.stop_reason)
                        else:
                            ctx.log.info("run %s: %s", run.run_id, run.state.phase)
                        publish_status(run)
            elif run is not None and run.state.phase in ACTIVE_PHASES:
                servo = f.servo_sample()
                timeout_reason = check_timeouts(
                    run.state, now, last_pose_t, servo.t if servo is not None else None, cfg
                )
                if timeout_reason is not None:
                    halt(run, timeout_reason)
            period = (
                1.0 / cfg.status_rate
                if run is not None and run.state.phase in ACTIVE_PHASES
                else IDLE_STATUS_PERIOD
            )
            phase = run.state.phase if run is not None else "idle"
            if now - last_status >= period or phase != last_phase:
                publish_status(run)
    finally:
        run = f.run
        if run is not None and run.state.phase in ACTIVE_PHASES:
            run.state = stop(run.state, "cancelled: the follower is shutting down")
            send(hold_command(run.state))
            publish_status(run)
        server.close()
        for s in links:
            s.undeclare()
        for s in subs:
            s.undeclare()


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", help="robot TOML file (default: the built-in robot)")
    p.add_argument("--forward-speed", type=float, help="m/s")


def _over(args: argparse.Namespace) -> dict[str, Any]:
    return {"follower.robot": args.robot, "follower.forward_speed": args.forward_speed}


def _check(cfg: DeploymentConfig) -> None:
    load_robot(cfg.follower.robot)


main = main_of(
    "follower",
    "Follows a plan in closed loop on the tracked pose (METHOD section 6).",
    _body,
    _args,
    _over,
    _check,
)

if __name__ == "__main__":
    raise SystemExit(main(None))
