"""``flipper-sim``: the simulated world (quasi-static), standing in for the robot and the mocap.

Two threads:

- the clock, every ``1 / rate`` s (100 Hz): publishes ``sim/mocap`` (the rigid body's pose,
  with optional noise and latency; ``source_stamp`` is the world's time) and
  ``sim/joints/state`` (what the motors measure), both made from the world's latest state
  ``FRAME_LEAD`` (2 ms) before each tick and sent on it, so both streams keep the clock's
  period whatever a world step or the clock thread's own work costs;
- the world, stepped as often, ``WORLD_PHASE`` of a period after each tick (by the real
  time elapsed, at most ``MAX_STEP`` at once; the physics itself runs in a child process,
  ``services.sim.world_process.ProcessWorld``, so it never holds the interpreter the clock
  thread needs): takes the latest ``sim/joints/command`` from the servo driver's ``sim``
  backend (none, or none for
  ``[sim] motor_watchdog``, 100 ms: zero track speed, flippers held), integrates the track
  speeds into motion over the terrain, moves the flippers at the motors' speed, and solves the
  robot's own quasi-static rest pose for those flipper angles (``services.sim.world``; never
  the planner's configuration). A step that takes long (the robot tipping over an edge)
  delays the world, not the streams, and is logged.

With ``[time] source = "sim"`` (METHOD section 8) one loop does both, in lockstep: the world
steps exactly ``1 / rate`` s, then ``sim/clock`` (its time), the mocap frames and the joint
state are published, at ``[time] speed`` steps of simulated time per wall second; the
services' timers run on that clock (``shared.clock``), so a host stall stalls the world too.

When the robot leaves the map, the world stops moving and the mocap reports ``valid: false``
(tracking lost), which the rest of the system must treat as a fault.
"""

from __future__ import annotations

import argparse
import collections
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from services.sim.motors import BusMotors, MotorLink, ZenohMotors
from services.sim.world import World, WorldError
from services.sim.world_process import ProcessWorld, make_world, sim_map
from shared.clock import ManualClock
from shared.codec import encode
from shared.deployment import DeploymentConfig
from shared.elevation import MapError
from shared.maps import load_map
from shared.messages import Pose, SimClockTick, SimJointsState
from shared.pose import matrix_from_quaternion, quaternion_from_matrix
from shared.robot import RobotModel, load_robot
from shared.scheduling import to_background
from shared.service import LatestValue, ServiceContext, log_limited, main_of

log = logging.getLogger("flipper.sim")

SWITCH_INTERVAL = 0.0001  # s: Python's thread switch interval in the world (default 5 ms)
MAX_STEP = 0.05  # s: the most world time one step integrates (a slower step lags real time)
FRAME_LEAD = 0.002  # s: the clock thread makes a tick's messages this long before sending them
WORLD_PHASE = 0.4  # periods after each tick the world steps (away from the tick's traffic)
STEP_CATCH_UP = 0.3  # periods: a step that ended this little past the next one's time runs it
LATE_WARN_PERIODS = 2  # clock periods late: logged (evidence for a pose gap downstream)
LATE_RESYNC_PERIODS = 5  # clock periods late: the clock re-synchronises (frames skipped)
LOCKSTEP_WINDOW = 0.1  # s of world time: answers this recent mean the loop is closed


def _rotvec_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation matrix of a small rotation vector (3,) (Rodrigues)."""
    th = float(np.linalg.norm(v))
    if th < 1e-15:
        return np.eye(3)
    k = v / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * (kx @ kx)


class Mocap:
    """What the motion-capture system reports: the true pose plus noise, after a latency."""

    def __init__(
        self, noise_position: float, noise_angle: float, latency: float, seed: int
    ) -> None:
        self.rng = np.random.default_rng(seed)
        self.noise_position = noise_position
        self.noise_angle = noise_angle
        self.latency = latency
        self.queue: collections.deque[tuple[float, Pose]] = collections.deque()

    def observe(
        self, now: float, sim_time: float, position: np.ndarray, quat: np.ndarray, valid: bool
    ) -> None:
        p = np.asarray(position, dtype=np.float64).copy()
        q = np.asarray(quat, dtype=np.float64).copy()
        if self.noise_position > 0:
            p = p + self.rng.normal(0.0, self.noise_position, 3)
        if self.noise_angle > 0:
            r = _rotvec_matrix(self.rng.normal(0.0, self.noise_angle, 3)) @ matrix_from_quaternion(
                q
            )
            q = quaternion_from_matrix(r)
        pose = Pose(
            position=(float(p[0]), float(p[1]), float(p[2])),
            orientation=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            source_stamp=sim_time,
            valid=valid,
        )
        self.queue.append((now + self.latency, pose))

    def due(self, now: float) -> list[Pose]:
        out = []
        while self.queue and self.queue[0][0] <= now + 1e-9:
            out.append(self.queue.popleft()[1])
        return out


def _body(ctx: ServiceContext) -> None:
    sc = ctx.cfg.sim
    robot = load_robot(sc.robot)
    if ctx.cfg.time.source == "sim":
        # one loop steps the world and publishes (lockstep): no clock thread to keep free
        emap = sim_map(sc)
        _run(ctx, make_world(sc, emap, robot), robot, emap.source, "in process")
        return
    world = ProcessWorld(sc)  # its physics never holds the clock thread's interpreter
    try:
        _run(ctx, world, robot, world.source, f"in its own process (pid {world.pid})")
    finally:
        world.close()


def _run(ctx: ServiceContext, world: World, robot: RobotModel, source: str, where: str) -> None:
    sc = ctx.cfg.sim
    q = world.q
    ctx.log.info(
        "%s world %s, stepped %s; robot at (%.3f, %.3f, %.3f) pitch %.1f roll %.1f deg; %g Hz",
        sc.physics,
        source,
        where,
        q[0],
        q[1],
        q[2],
        math.degrees(q[4]),
        math.degrees(q[5]),
        sc.rate,
    )
    commands = LatestValue(ctx.clock)
    sub = ctx.session.declare_subscriber(ctx.keys.sim_joints_command, commands.callback)
    pub_mocap = ctx.session.declare_publisher(ctx.keys.sim_mocap, express=True)
    pub_joints = ctx.session.declare_publisher(ctx.keys.sim_joints_state, express=True)
    mocap = Mocap(sc.mocap_noise_position, sc.mocap_noise_angle, sc.mocap_latency, sc.seed)
    if ctx.cfg.time.source == "sim":
        # wire is refused with sim time (DeploymentConfig): the motors are Zenoh's
        pub_clock = ctx.session.declare_publisher(ctx.keys.sim_clock, express=True)
        ctx.log.info("publishing sim/clock; the world paced at speed %g", ctx.cfg.time.speed)
        ctx.ready()
        try:
            _run_on_sim_time(
                ctx,
                world,
                ZenohMotors(commands, sc.motor_watchdog),
                mocap,
                (pub_clock, pub_mocap, pub_joints),
                1.0 / sc.rate,
            )
        finally:
            ctx.stop.set()
            sub.undeclare()
        return
    # the clock thread must get the interpreter soon when the world thread is busy (the
    # physics itself runs in the world's process, ProcessWorld)
    sys.setswitchinterval(SWITCH_INTERVAL)
    state = _Shared(world)
    natnet = _natnet_server(ctx.cfg) if sc.wire else None
    motors: MotorLink = (
        BusMotors(robot, sc.wire_port) if sc.wire else ZenohMotors(commands, sc.motor_watchdog)
    )
    ticks = Pacer(1.0 / sc.rate)  # the clock's schedule; the world steps between its ticks
    clock = threading.Thread(
        target=_publish_on_ticks,
        args=(ctx, state, mocap, pub_mocap, pub_joints, ticks, natnet),
        name="sim-clock",
        daemon=True,
    )
    clock.start()
    ctx.ready()
    try:
        _step_world(ctx, state, world, motors, ticks)
    finally:
        ctx.stop.set()
        clock.join(timeout=2.0)
        if natnet is not None:
            natnet.server.stop()
        motors.close()
        sub.undeclare()


@dataclass
class _NatNet:
    server: Any
    body_id: int


def _natnet_server(cfg: DeploymentConfig) -> _NatNet:
    """The world's motion capture as a NatNet server (Motive's stand-in), as the tracker
    bridge's ``natnet`` source is configured to reach it."""
    from services.tracker_bridge.natnet_emulator import NatNetServer
    from services.tracker_bridge.natnet_protocol import NATNET_3_1, NATNET_4_1

    tc = cfg.tracker_bridge
    server = NatNetServer(
        natnet_version=NATNET_4_1 if cfg.sim.natnet_version == "4.1" else NATNET_3_1,
        up_axis=tc.up_axis,
        host=tc.natnet_server,
        command_port=tc.natnet_command_port,
    )
    server.start()
    log.info(
        "motion capture served as NatNet %s on %s:%d (rigid body %d, %s-up)",
        cfg.sim.natnet_version,
        tc.natnet_server,
        server.command_port,
        tc.rigid_body_id,
        tc.up_axis,
    )
    return _NatNet(server, tc.rigid_body_id)


class _Shared:
    """What the clock thread publishes: the world's latest measured state (lock-protected)."""

    def __init__(self, world: World) -> None:
        self.lock = threading.Lock()
        self.lost = False
        self.sim_time = 0.0
        self._snap(world)

    def _snap(self, world: World) -> None:
        self.position, self.quat = world.mocap()
        js = world.joint_state()
        self.tracks, self.flippers = js.track_speeds, js.flippers

    def update(self, world: World, sim_time: float, lost: bool) -> None:
        with self.lock:
            self._snap(world)
            self.sim_time = sim_time
            self.lost = lost


class Pacer:
    """Ticks every ``period`` s of wall time (tick k due at t0 + k period); a late tick is
    not made up for, and :meth:`rebase` starts the count again from now."""

    def __init__(self, period: float) -> None:
        self.period = period
        self.k = 0  # ticks so far
        self._t0 = time.monotonic()

    def rebase(self) -> None:
        """Tick k is now: the next is one period away."""
        self._t0 = time.monotonic() - self.k * self.period

    def due_by_now(self) -> None:
        """The next tick is due now at the latest (time spent waiting elsewhere counts as
        its period, and is not counted late)."""
        self._t0 = max(self._t0, time.monotonic() - (self.k + 1) * self.period)

    def set_period(self, period: float) -> None:
        """A new period from now on (the count goes on)."""
        if period != self.period:
            self.period = period
            self.rebase()

    def next(self, stop: threading.Event, lead: float = 0.0) -> float | None:
        """Wait for the next tick, or until ``lead`` s before it; how late the tick itself
        is then (s, >= 0: waking within the lead is not late), or None once ``stop`` is
        set."""
        self.k += 1
        wait = self.due() - lead - time.monotonic()
        if wait > 0 and stop.wait(wait):
            return None
        return max(0.0, time.monotonic() - self.due())

    def due(self) -> float:
        """When the current tick (the k-th) is due (s, monotonic)."""
        return self._t0 + self.k * self.period

    def after(self, t: float, phase: float) -> float:
        """The first time later than ``t`` (s, monotonic) that is ``phase`` periods (0..1)
        after a tick of this schedule (whichever tick: read while another thread ticks)."""
        t0, period = self._t0, self.period
        j = math.floor((t - t0) / period - phase) + 1
        due = t0 + (j + phase) * period
        return due if due > t else due + period  # t on a point itself, up to rounding

    def wait_due(self, stop: threading.Event) -> bool:
        """Wait until the current tick is due; False once ``stop`` is set."""
        wait = self.due() - time.monotonic()
        return not (wait > 0 and stop.wait(wait))


def _publish_on_ticks(
    ctx: ServiceContext,
    state: _Shared,
    mocap: Mocap,
    pub_mocap: zenoh.Publisher,
    pub_joints: zenoh.Publisher,
    pacer: Pacer,
    natnet: _NatNet | None = None,
) -> None:
    """On every tick of ``pacer`` (its ``period`` s; the schedule the world's stepping
    shares): the mocap frame and the joint state, whatever a world step
    costs (the world is stepped on another thread; a slow step delays the world, not the
    streams). Each tick's messages are made ``FRAME_LEAD`` s before it (at most half a
    period; the frame captured then) and sent on it, so their period is the clock's, not
    the clock thread's work. ``[sim] mocap_latency`` holds a frame back by whole ticks: it
    is sent on the first tick at least that long after its own."""
    dt = pacer.period
    lead = min(FRAME_LEAD, 0.5 * dt)
    while not ctx.stop.is_set():
        late = pacer.next(ctx.stop, lead=lead)
        if late is None:
            return
        if late > LATE_WARN_PERIODS * dt:
            resync = late > LATE_RESYNC_PERIODS * dt
            log_limited(
                ctx.log,
                "clock",
                logging.WARNING,
                "sim clock %.1f ms late%s",
                1e3 * late,
                "; re-synchronising" if resync else "",
            )
            if resync:
                pacer.rebase()
        with state.lock:
            position, quat, lost = state.position, state.quat, state.lost
            tracks, fl, sim_time = state.tracks, state.flippers, state.sim_time
        # queued and released on the schedule, not the wake-up: a late wake-up delays a
        # frame by no more than it is late
        tick = pacer.due()
        mocap.observe(tick, sim_time, position, quat, valid=not lost)
        frames = mocap.due(tick)
        wire = [encode(pose) for pose in frames]
        joints = encode(_joints_message(tracks, fl))
        if not pacer.wait_due(ctx.stop):
            return
        for pose, data in zip(frames, wire, strict=True):
            pub_mocap.put(data)
            if natnet is not None:
                natnet.server.send_pose(
                    natnet.body_id,
                    pose.position,
                    pose.orientation,
                    pose.valid,
                    timestamp=pose.source_stamp,
                )
        pub_joints.put(joints)


def _joints_message(tracks: np.ndarray, flippers: np.ndarray) -> SimJointsState:
    """``sim/joints/state`` of the motors' measured track speeds (2,) and flippers (4,)."""
    return SimJointsState(
        track_left=float(tracks[0]),
        track_right=float(tracks[1]),
        alpha_l=float(flippers[0]),
        alpha_r=float(flippers[1]),
        beta_l=float(flippers[2]),
        beta_r=float(flippers[3]),
    )


def _run_on_sim_time(
    ctx: ServiceContext,
    world: World,
    motors: ZenohMotors,
    mocap: Mocap,
    pubs: tuple[zenoh.Publisher, zenoh.Publisher, zenoh.Publisher],
    dt: float,
) -> None:
    """``[time] source = "sim"``: one loop steps the world by exactly ``dt``, sets the clock
    (``ctx.clock``, a ManualClock) and publishes ``sim/clock``, the mocap frames due and the
    joint state, paced at ``[time] speed`` (``dt / speed`` wall s a step; in ``lockstep``
    only while the loop is closed, real time otherwise). Time is never skipped: a late step
    (a slow world step, a host stall) delays the world and its clock together, and once it
    is more than ``LATE_RESYNC_PERIODS`` steps behind its pace the pace starts again from
    now instead of racing to catch up."""
    to_background()  # on the world's own clock nothing needs a real-time priority
    clock = ctx.clock
    assert isinstance(clock, ManualClock), "the world sets its own clock"
    pub_clock, pub_mocap, pub_joints = pubs
    tc = ctx.cfg.time
    lost = False
    pacer = Pacer(dt / tc.speed)
    last_frame: float | None = None  # source_stamp of the last mocap frame published
    while not ctx.stop.is_set():
        closed = tc.lockstep and last_frame is not None and _loop_closed(motors, last_frame)
        # in lockstep the world outpaces real time only while the services answer it
        speed = tc.speed if closed or not tc.lockstep else 1.0
        pacer.set_period(dt / speed)
        if closed:
            assert last_frame is not None
            if not motors.wait_answer(last_frame, tc.lockstep_timeout):
                log_limited(
                    ctx.log,
                    "lockstep",
                    logging.WARNING,
                    "lockstep: no command answered the mocap frame of %.3f s within %.0f ms"
                    " (wall); stepping on",
                    last_frame,
                    1e3 * tc.lockstep_timeout,
                )
            pacer.due_by_now()  # the answer's wait counts as the step's period
        late = pacer.next(ctx.stop)
        if late is None:
            return
        if late > LATE_RESYNC_PERIODS * pacer.period:
            # harmless on the world's own clock (nothing is skipped): the pace is a maximum
            log_limited(
                ctx.log,
                "pace",
                logging.DEBUG,
                "the world is %.0f ms (wall) behind its pace at speed %g: pacing from now",
                1e3 * late,
                speed,
            )
            pacer.rebase()
        cmd = motors.command(clock.now())
        flippers = world.flippers if cmd.flippers is None else cmd.flippers
        if not lost:
            try:
                world.step(dt, cmd.track_left, cmd.track_right, flippers)
            except WorldError as exc:
                lost = True
                ctx.log.error("the robot left the world: %s (tracking lost from now on)", exc)
        sim_time = pacer.k * dt
        clock.set(sim_time)
        js = world.joint_state()
        motors.report(js.track_speeds, js.flippers)
        pub_clock.put(encode(SimClockTick(time=sim_time, speed=speed)))
        position, quat = world.mocap()
        mocap.observe(sim_time, sim_time, position, quat, valid=not lost)
        for pose in mocap.due(sim_time):
            pub_mocap.put(encode(pose))
            last_frame = pose.source_stamp
        pub_joints.put(encode(_joints_message(js.track_speeds, js.flippers)))


def _loop_closed(motors: ZenohMotors, last_frame: float) -> bool:
    """Whether the services answer the mocap frames (``[time] lockstep`` waits only then):
    the latest command answered a frame at most ``LOCKSTEP_WINDOW`` s older than the last.
    Before a run (no command answers a pose), and once the answers stop (a service died),
    the world runs on at its pace, and the services' timers see what follows."""
    answered = motors.answered()
    return answered is not None and last_frame - answered <= LOCKSTEP_WINDOW


def _step_world(
    ctx: ServiceContext,
    state: _Shared,
    world: World,
    motors: MotorLink,
    ticks: Pacer,
) -> None:
    """Step the world once a period of the clock's schedule ``ticks``, ``WORLD_PHASE`` of a
    period after each tick, by the real time elapsed (at most MAX_STEP at once); a step that
    ends past the next one's time runs it at once when it is at most ``STEP_CATCH_UP`` of a
    period late, and skips it otherwise. Stepped so, the physics (1-2 ms of a core) runs
    after the tick's frame has gone down the control path and the command answering it has
    come back, and never while the next frame is made. Measured (``bench_system.py``): the
    world's frames' period p99 was 10.4-11.6 ms when the world stepped at whatever phase
    its thread started in (11.5 ms at the tick itself), 10.3-10.6 ms at 0.4. Under
    ``[scheduling] realtime_priority`` only the clock thread keeps it (as a mocap system's
    own hardware would): the physics runs under the normal scheduler."""
    to_background()
    lost = False
    sim_time = 0.0
    last = time.monotonic()
    next_t = ticks.after(last, WORLD_PHASE)
    while not ctx.stop.is_set():
        wait = next_t - time.monotonic()
        if wait > 0 and ctx.stop.wait(wait):
            return
        now = time.monotonic()
        step = min(now - last, MAX_STEP)
        if now - last > MAX_STEP:
            log_limited(
                ctx.log,
                "slow",
                logging.WARNING,
                "world step %.0f ms after the last one: the world lags real time",
                1e3 * (now - last),
            )
        last = now
        cmd = motors.command(now)
        flippers = world.flippers if cmd.flippers is None else cmd.flippers
        if not lost and step > 0:
            try:
                world.step(step, cmd.track_left, cmd.track_right, flippers)
            except WorldError as exc:
                lost = True
                ctx.log.error("the robot left the world: %s (tracking lost from now on)", exc)
        sim_time += step
        js = world.joint_state()
        motors.report(js.track_speeds, js.flippers)
        state.update(world, sim_time, lost)
        next_t = ticks.after(next_t, WORLD_PHASE)
        ended = time.monotonic()
        if ended - next_t > STEP_CATCH_UP * ticks.period:
            next_t = ticks.after(ended, WORLD_PHASE)


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--map", help="the world's terrain: MAP (scenario spec, .npz or .png)")
    p.add_argument(
        "--start", nargs=3, type=float, metavar=("X", "Y", "YAW"), help="O (m) and yaw (rad)"
    )
    p.add_argument("--mocap-noise", type=float, help="m, std dev of the mocap position noise")
    p.add_argument("--mocap-latency", type=float, help="s")
    p.add_argument("--physics", choices=("quasi_static", "mujoco"), help="the world's model")
    p.add_argument("--friction", type=float, help="mujoco: sliding friction")


def _over(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "sim.map": args.map,
        "sim.start": args.start,
        "sim.mocap_noise_position": args.mocap_noise,
        "sim.mocap_latency": args.mocap_latency,
        "sim.physics": args.physics,
        "sim.friction": args.friction,
    }


def _check(cfg: DeploymentConfig) -> None:
    sc = cfg.sim
    load_robot(sc.robot)
    try:
        emap = load_map(sc.map, (sc.start[0], sc.start[1]), (sc.start[0] + 1.5, sc.start[1]))
    except MapError as exc:
        raise ValueError(f"sim.map: {exc}") from None
    if sc.physics == "mujoco":
        from services.sim.mjcf import physics_settings, terrain_from_map

        try:
            import mujoco  # noqa: F401
        except ImportError:
            raise ValueError("sim.physics mujoco needs the mujoco package") from None
        try:
            terrain_from_map(emap, physics_settings(sc).hfield_resolution)
        except ValueError as exc:
            raise ValueError(f"sim.map for mujoco: {exc}") from None


main = main_of(
    "sim",
    "The simulated world: robot body on the terrain, motors, mocap.",
    _body,
    _args,
    _over,
    _check,
)

if __name__ == "__main__":
    raise SystemExit(main(None))
