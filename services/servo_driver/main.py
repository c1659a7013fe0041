"""``flipper-servo-driver``: drives the servos (the ``sim`` or the ``dynamixel`` backend).

- Subscribes ``servo/command`` (latest value); every command is clamped
  (``services.servo_driver.limits``: track speed, flipper range and rate) and sent at once,
  then the servos are read and ``servo/state`` published (one cycle: for the ``dynamixel``
  backend one bus cycle, write then read): one cycle per command, in the command's rhythm
  (the follower gets the state while it waits for the next pose, not while it answers one).
  Cycles are at least ``MIN_CYCLE_GAP`` tick periods apart (5 ms by default): commands
  faster than that (a 240-360 Hz motion capture) are merged, the latest one sent when the
  gap has passed, so the bus is never asked for more than twice ``state_rate`` cycles. Not
  on the world's clock (``[time] source = "sim"``, where only the simulated motors run):
  there the world stops its clock until the command answering its frame arrives, so a
  command held for the clock to move on would hold the world too.
- The ``state_rate`` tick (default 100 Hz) runs a cycle only when no command came for
  ``TICK_GRACE`` of its periods, at most ``MAX_STATE_GAP`` (the watchdog, the rate limit
  carrying on), then on every period: ``servo/state`` comes at least every
  ``MAX_STATE_GAP`` (50 Hz, the wire contract) whether commands come or not.
- Watchdog: no command for ``[servo_driver] watchdog`` s (default 0.1) -> the tracks are
  commanded to zero (the flippers hold), and ``servo/state`` says ``watchdog: true``.
- ``servo/state`` carries what the servos measure; ``error`` is set when the backend has no
  fresh state (e.g. the simulated world is gone).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import time
from typing import Any

import numpy as np

from services.servo_driver.backends import make_backend
from services.servo_driver.core import BackendState, DriverCore, Targets
from services.servo_driver.limits import limits_of
from shared.codec import MessageError, decode, encode
from shared.deployment import DeploymentConfig, ServoDriverConfig
from shared.messages import JOINTS, JointReport, ServoCommand, ServoState
from shared.robot import load_robot
from shared.service import LatestValue, ServiceContext, StartupError, log_limited, main_of

log = logging.getLogger("flipper.servo_driver")

STARTUP_POLL = 0.01  # s between reads while waiting for the first valid joint state
# tick periods after a command's own cycle before the tick runs one: a command a little late
# (the pose stream's jitter) does not meet a tick just before it
TICK_GRACE = 1.5
MAX_STATE_GAP = 0.02  # s: the longest the tick waits after a command's cycle (50 Hz)
MIN_CYCLE_GAP = 0.5  # tick periods: the shortest time between two cycles (commands merged)


def state_message(st: BackendState | None, targets: Targets) -> ServoState:
    """``servo/state`` of a backend reading (None: nothing measured yet)."""
    if st is None:
        zeros = JointReport(current=0.0, voltage=0.0, temperature=0.0, torque_enabled=False)
        return ServoState(
            track_left=0.0,
            track_right=0.0,
            alpha_l=0.0,
            alpha_r=0.0,
            beta_l=0.0,
            beta_r=0.0,
            joints={j: zeros for j in JOINTS},
            error="no state from the servos yet",
            watchdog=targets.watchdog,
        )
    f = st.flippers
    return ServoState(
        track_left=st.track_left,
        track_right=st.track_right,
        alpha_l=float(f[0]),
        alpha_r=float(f[1]),
        beta_l=float(f[2]),
        beta_r=float(f[3]),
        joints={
            j: JointReport(
                current=float(st.current[i]),
                voltage=float(st.voltage[i]),
                temperature=float(st.temperature[i]),
                torque_enabled=bool(st.torque_enabled[i]),
                error=st.errors[i],
            )
            for i, j in enumerate(JOINTS)
        },
        error=st.error,
        watchdog=targets.watchdog,
    )


def _first_flippers(ctx: ServiceContext, backend: Any, timeout: float) -> np.ndarray | None:
    """Where the flippers are, from the backend's first valid state (4,) rad: the rate limit
    starts from there, so the first command never jumps them. Waits up to ``timeout`` s of
    wall time (the simulated world may still be starting; under ``[time] source = "sim"``
    the service's own clock does not run before the world does); StartupError when no valid
    state came (the last error said), None when the service is stopped meanwhile."""
    clock = ctx.clock
    deadline = time.monotonic() + timeout
    why = "no state at all"
    while not ctx.stop.is_set():
        first = backend.read(clock.now())
        if first is not None and first.error is None:
            return np.asarray(first.flippers, dtype=np.float64)
        if first is not None:
            why = f"the last said: {first.error}"
        if time.monotonic() >= deadline:
            raise StartupError(
                f"no valid joint state from the {ctx.cfg.servo_driver.backend} backend in"
                f" {timeout:g} s ({why}): where the flippers are is unknown, and the first"
                " command's rate limit has to start there ([servo_driver]"
                " startup_state_timeout)"
            )
        ctx.stop.wait(STARTUP_POLL)
    return None


def _close_backend(backend: Any, sc: ServoDriverConfig) -> None:
    """Close the backend (dynamixel: torque off first when ``torque_off_on_exit``)."""
    if sc.backend == "dynamixel":
        backend.close(torque_off=sc.torque_off_on_exit)
    else:
        backend.close()


def _body(ctx: ServiceContext) -> None:
    sc = ctx.cfg.servo_driver
    robot = load_robot(sc.robot)
    from services.servo_driver.dynamixel_backend import DynamixelError

    try:
        backend = make_backend(
            sc.backend,
            ctx.session,
            ctx.keys,
            sc.joint_state_timeout,
            robot,
            port=sc.port,
            dry_run=sc.dry_run,
            clock=ctx.clock,
        )
    except DynamixelError as exc:
        raise StartupError(str(exc)) from None
    # start from where the flippers are (never command a jump to 0 at the first tick); the
    # first read of the dynamixel backend writes zero tracks and no flipper goal
    clock = ctx.clock  # [time] source: the watchdog, the rate limit and the tick run on it
    try:
        flippers0 = _first_flippers(ctx, backend, sc.startup_state_timeout)
    except BaseException:
        _close_backend(backend, sc)  # the port is not left open by a refused start
        raise
    if flippers0 is None:
        _close_backend(backend, sc)  # stopped while waiting
        return
    core = DriverCore(limits_of(robot), sc.watchdog, flippers0)
    commands = LatestValue(clock)
    sub = ctx.session.declare_subscriber(ctx.keys.servo_command, commands.callback)
    pub = ctx.session.declare_publisher(ctx.keys.servo_state, express=True)
    period = 1.0 / sc.state_rate
    next_tick = clock.now()
    seen = 0
    fired = False
    pending = False  # a command not yet sent (it came within min_gap of the last cycle)
    last_cycle = -math.inf
    # a bus to protect runs on wall time; on the world's clock nothing may wait for it to move
    min_gap = MIN_CYCLE_GAP * period if ctx.cfg.time.source == "monotonic" else 0.0

    def cycle(now: float) -> Targets:
        """Send the targets now, read the servos, publish what they measure."""
        nonlocal last_cycle
        targets = core.targets(now)
        backend.send(targets)
        pub.put(encode(state_message(backend.read(now), targets)))
        last_cycle = now
        return targets

    ctx.ready()
    try:
        while not ctx.stop.is_set():
            due = min(next_tick, last_cycle + min_gap) if pending else next_tick
            item = commands.wait_newer(seen, timeout=max(0.0, due - clock.now()))
            now = clock.now()
            if item is not None:
                seen = item.count
                try:
                    cmd = decode(item.payload, ServoCommand)
                    core.on_command(
                        item.t,
                        cmd.track_left,
                        cmd.track_right,
                        np.array(cmd.flippers()),
                        cmd.pose_source_stamp,
                    )
                except (MessageError, ValueError) as exc:
                    log_limited(
                        ctx.log, "command", logging.WARNING, "servo/command ignored: %s", exc
                    )
                else:
                    pending = True
            if pending and now - last_cycle >= min_gap:
                cycle(now)
                pending = fired = False
                next_tick = now + min(TICK_GRACE * period, MAX_STATE_GAP)
                continue
            if now >= next_tick:
                # no command for a while: the watchdog's stop, the rate limit's next step
                targets = cycle(now)
                pending = False  # a merged command went with it
                if targets.watchdog and not fired:
                    ctx.log.warning(
                        "watchdog: no command for %.0f ms, tracks stopped", 1e3 * sc.watchdog
                    )
                fired = targets.watchdog
                next_tick += period
                if next_tick < now:
                    next_tick = now + period
    finally:
        # leave the tracks stopped, the flippers where they are
        try:
            last = core.targets(clock.now())
            backend.send(Targets(0.0, 0.0, last.flippers, watchdog=True))
        finally:
            sub.undeclare()
            _close_backend(backend, sc)


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=("sim", "dynamixel"), help="servo backend (default sim)")
    p.add_argument("--robot", help="robot TOML file (default: the built-in robot)")
    p.add_argument("--watchdog", type=float, help="s without a command before the tracks stop")
    p.add_argument("--port", help="dynamixel: serial port (default: the robot file's)")
    p.add_argument(
        "--dry-run",
        action="store_true",
        default=None,
        help="dynamixel: torque off, nothing written; the commands are logged",
    )


def _over(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "servo_driver.backend": args.backend,
        "servo_driver.robot": args.robot,
        "servo_driver.watchdog": args.watchdog,
        "servo_driver.port": args.port,
        "servo_driver.dry_run": args.dry_run,
    }


def _check(cfg: DeploymentConfig) -> None:
    robot = load_robot(cfg.servo_driver.robot)
    if cfg.servo_driver.backend == "dynamixel":
        from services.servo_driver.dxl_config import dynamixel_config

        port = cfg.servo_driver.port or dynamixel_config(robot).port  # [servos], validated
        if not os.path.exists(port):
            raise ValueError(f"servo_driver: the serial port {port} does not exist (plugged in?)")


main = main_of(
    "servo_driver",
    "Drives the flipper robot's servos with limits and a watchdog.",
    _body,
    _args,
    _over,
    _check,
)

if __name__ == "__main__":
    raise SystemExit(main(None))
