"""``flipper-sim``: the simulated world (quasi-static), standing in for the robot and the mocap.

Every ``1 / rate`` s (100 Hz) on its own clock it:

- takes the latest ``sim/joints/command`` (track speeds, flipper angles) from the servo
  driver's ``sim`` backend (none yet, or none for ``command_timeout``: the motors get zero
  track speed and hold their flippers, as unpowered tracks would not drive);
- steps the world (``services.sim.world.QuasiStaticWorld``): track speeds into motion over the
  terrain, the flippers toward their commands at the motors' speed, and the robot's own
  quasi-static rest pose for those flipper angles (never the planner's configuration);
- publishes ``sim/joints/state`` (what the motors measure) and ``sim/mocap`` (the rigid body's
  pose, with optional noise and latency; ``source_stamp`` is the world's time).

When the robot leaves the map, the world stops moving and the mocap reports ``valid: false``
(tracking lost), which the rest of the system must treat as a fault.
"""

from __future__ import annotations

import argparse
import collections
import logging
import math
import time
from typing import Any

import numpy as np

from services.sim.world import QuasiStaticWorld, WorldError
from shared.codec import MessageError, decode, encode
from shared.deployment import DeploymentConfig
from shared.elevation import MapError
from shared.inflation import inflate_map
from shared.maps import load_map
from shared.messages import Pose, SimJointsCommand, SimJointsState
from shared.pose import matrix_from_quaternion, quaternion_from_matrix
from shared.robot import load_robot
from shared.service import LatestValue, ServiceContext, log_limited, main_of

log = logging.getLogger("flipper.sim")

COMMAND_TIMEOUT = 0.2  # s: motor commands older than this no longer drive the tracks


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
    emap = load_map(sc.map, (sc.start[0], sc.start[1]), (sc.start[0] + 1.5, sc.start[1]))
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    world = QuasiStaticWorld(
        inflated,
        robot,
        sc,
        x=sc.start[0],
        y=sc.start[1],
        yaw=sc.start[2],
        flippers=np.array(sc.start_flippers),
    )
    q = world.q
    ctx.log.info(
        "world %s; robot at (%.3f, %.3f, %.3f) pitch %.1f roll %.1f deg; %g Hz",
        emap.source,
        q[0],
        q[1],
        q[2],
        math.degrees(q[4]),
        math.degrees(q[5]),
        sc.rate,
    )
    commands = LatestValue()
    sub = ctx.session.declare_subscriber(ctx.keys.sim_joints_command, commands.callback)
    pub_mocap = ctx.session.declare_publisher(ctx.keys.sim_mocap, express=True)
    pub_joints = ctx.session.declare_publisher(ctx.keys.sim_joints_state, express=True)
    mocap = Mocap(sc.mocap_noise_position, sc.mocap_noise_angle, sc.mocap_latency, sc.seed)
    dt = 1.0 / sc.rate
    t0 = time.monotonic()
    k = 0
    seen = 0
    cmd: SimJointsCommand | None = None
    cmd_t = -math.inf
    lost = False
    overruns = 0
    try:
        while not ctx.stop.is_set():
            k += 1
            deadline = t0 + k * dt
            wait = deadline - time.monotonic()
            if wait > 0:
                if ctx.stop.wait(wait):
                    break
            elif wait < -5 * dt:
                overruns += 1
                log_limited(
                    ctx.log,
                    "overrun",
                    logging.WARNING,
                    "world step %.1f ms late (%d overruns); re-synchronising",
                    -1e3 * wait,
                    overruns,
                )
                t0 = time.monotonic() - k * dt
            now = time.monotonic()
            # publish first, on the tick: what the mocap and the motors measured at the end
            # of the last step, so the streams keep the clock's period whatever a step costs
            sim_time = k * dt
            position, quat = world.mocap()
            mocap.observe(now, sim_time, position, quat, valid=not lost)
            for pose in mocap.due(now):
                pub_mocap.put(encode(pose))
            js = world.joint_state()
            tracks, fl = js.track_speeds, js.flippers
            pub_joints.put(
                encode(
                    SimJointsState(
                        track_left=float(tracks[0]),
                        track_right=float(tracks[1]),
                        alpha_l=float(fl[0]),
                        alpha_r=float(fl[1]),
                        beta_l=float(fl[2]),
                        beta_r=float(fl[3]),
                    )
                )
            )
            item = commands.latest()
            if item is not None and item.count != seen:
                seen = item.count
                try:
                    cmd = decode(item.payload, SimJointsCommand)
                    cmd_t = item.t
                except MessageError as exc:
                    log_limited(
                        ctx.log, "cmd", logging.WARNING, "sim/joints/command ignored: %s", exc
                    )
            flippers = world.flippers
            tl = tr = 0.0
            if cmd is not None:
                flippers = np.array([cmd.alpha_l, cmd.alpha_r, cmd.beta_l, cmd.beta_r])
                if now - cmd_t <= COMMAND_TIMEOUT and cmd.torque_enabled:
                    tl, tr = cmd.track_left, cmd.track_right
            if not lost:
                try:
                    world.step(dt, tl, tr, flippers)
                except WorldError as exc:
                    lost = True
                    ctx.log.error("the robot left the world: %s (tracking lost from now on)", exc)
    finally:
        sub.undeclare()


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--map", help="the world's terrain: MAP (scenario spec, .npz or .png)")
    p.add_argument("--start", nargs=3, type=float, metavar=("X", "Y", "YAW"), help="O and yaw")
    p.add_argument("--mocap-noise", type=float, help="m, std dev of the mocap position noise")
    p.add_argument("--mocap-latency", type=float, help="s")


def _over(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "sim.map": args.map,
        "sim.start": args.start,
        "sim.mocap_noise_position": args.mocap_noise,
        "sim.mocap_latency": args.mocap_latency,
    }


def _check(cfg: DeploymentConfig) -> None:
    sc = cfg.sim
    load_robot(sc.robot)
    try:
        load_map(sc.map, (sc.start[0], sc.start[1]), (sc.start[0] + 1.5, sc.start[1]))
    except MapError as exc:
        raise ValueError(f"sim.map: {exc}") from None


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
