"""The operator's side of the contract: ``flipper up|execute|stop|status|map patch``.

Each command is a thin Zenoh client (client mode, to the deployment's router):

- ``flipper up [SPEC]``: start the services of a launch spec (default: the all-in-one
  simulation, ``compose/sim.launch.toml``) and watch them (``shared.launcher``).
- ``flipper execute PLAN.json`` or ``--from X Y --to X Y``: hand a plan (or a plan request)
  to the follower; ``--wait`` follows the run's status until it ends.
- ``flipper stop``: stop the robot now.
- ``flipper status [--watch]``: one status line (or a live one): state, target, progress,
  pose, track speeds, flipper angles, loop rate.
- ``flipper map patch FILE.npz``: send new heights for a sub-rectangle of the live map and
  wait until the mapper publishes them.

With ``[security] mode = "usrpwd"`` every command authenticates as ``operator`` (or
``[security] identity``): the only identity the access-control policy lets execute a plan,
stop the robot or patch the map (``shared.security``).

Exit codes: 0 ok; 1 no answer / internal; 2 bad input; 3 refused by the service (its error
code and message on stderr); 4 the run ended stopped (``execute --wait``).
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from shared.codec import MessageError, decode, encode
from shared.deployment import DeploymentConfig, DeploymentError, load_deployment
from shared.keys import Keys
from shared.messages import (
    ErrorReply,
    ExecuteRequest,
    FollowerStatus,
    MapMessage,
    MapPatch,
    PlanRequest,
)

EXIT_OK, EXIT_FAIL, EXIT_BAD, EXIT_REFUSED, EXIT_STOPPED = 0, 1, 2, 3, 4


def _zenoh_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="deployment file (default $FLIPPER_CONFIG)")
    p.add_argument("--prefix", help="key prefix (default flipper)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="router endpoint")


def _deployment(args: argparse.Namespace) -> DeploymentConfig:
    return load_deployment(
        getattr(args, "config", None),
        overrides={"zenoh.prefix": args.prefix, "zenoh.connect": args.connect},
    )


def _say(prog: str, text: str) -> None:
    sys.stderr.write(f"{prog}: {text}\n")


def status_line(st: FollowerStatus) -> str:
    """One line of ``flipper status``."""
    pos = (
        f"O=({st.position[0]:+.3f}, {st.position[1]:+.3f}, {st.position[2]:+.3f}) m"
        if st.position is not None
        else "O=(no pose)"
    )
    ang = ""
    if st.yaw is not None and st.pitch is not None and st.roll is not None:
        ang = (
            f" yaw {math.degrees(st.yaw):+6.1f} pitch {math.degrees(st.pitch):+6.1f} "
            f"roll {math.degrees(st.roll):+6.1f} deg"
        )
    fl = " ".join(f"{math.degrees(a):+5.1f}" for a in st.flippers)
    text = (
        f"{st.state:<9} target {st.target_index:>3}/{max(st.configurations - 1, 0):<3} "
        f"{100 * st.progress:5.1f}% {pos}{ang} tracks {st.track_left:+.3f} {st.track_right:+.3f}"
        f" m/s flippers [{fl}] deg {st.loop_rate:5.1f} Hz"
    )
    if st.reason:
        text += f" | {st.reason}"
    return text


class StatusWatcher:
    """Latest ``follower/status`` (decoded on the caller's thread)."""

    def __init__(self, session: Any, keys: Keys) -> None:
        from shared.service import LatestValue

        self._latest = LatestValue()
        self._sub = session.declare_subscriber(keys.follower_status, self._latest.callback)
        self._seen = 0

    def next(self, timeout: float) -> FollowerStatus | None:
        item = self._latest.wait_newer(self._seen, timeout)
        if item is None:
            return None
        self._seen = item.count
        try:
            return decode(item.payload, FollowerStatus)
        except MessageError:
            return None

    def close(self) -> None:
        self._sub.undeclare()


class LiveLine:
    """The live status line: on a terminal, one line rewritten in place, cut to the
    terminal's width (a wrapped line would leave its rows behind); elsewhere (a log file, CI)
    a full line every ``period`` s at most, and whenever the text's first word (the state)
    changes."""

    def __init__(self, out: Any = None, period: float = 1.0) -> None:
        self.out = sys.stdout if out is None else out
        self.tty = bool(getattr(self.out, "isatty", lambda: False)())
        self.period = period
        self._last_t = -math.inf
        self._last_state: str | None = None
        self._text: str | None = None  # on a terminal: the line being shown
        self._cut = False

    def show(self, text: str) -> None:
        if self.tty:
            width = max(20, shutil.get_terminal_size().columns - 1)
            self.out.write("\r" + text[:width].ljust(width))
            self._text, self._cut = text, len(text) > width
        else:
            now = time.monotonic()
            state = text.split(" ", 1)[0]
            if now - self._last_t < self.period and state == self._last_state:
                return
            self._last_t, self._last_state = now, state
            self.out.write(text + "\n")
        self.out.flush()

    def end(self) -> None:
        """End the line (on a terminal: move below it, the last line written in full when
        it was cut: a stop's reason is at its end)."""
        if self._text is not None:
            self.out.write(("\r" + self._text if self._cut else "") + "\n")
            self.out.flush()
            self._text = None


def watch_run(
    session: Any, keys: Keys, run_id: str | None, *, live: bool = True, timeout: float = 3600.0
) -> FollowerStatus | None:
    """Print the status line of the run until it is done or stopped; its last status."""
    w = StatusWatcher(session, keys)
    line = LiveLine()
    last: FollowerStatus | None = None
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            st = w.next(2.0)
            if st is None:
                if last is not None:
                    line.end()
                    sys.stdout.write("(no status from the follower for 2 s)\n")
                    sys.stdout.flush()
                continue
            if run_id is not None and st.run_id != run_id:
                continue
            last = st
            if live:
                line.show(status_line(st))
            if st.state in ("done", "stopped"):
                break  # a new state: shown above, in full by line.end()
    finally:
        w.close()
        line.end()
    return last


# ---------------------------------------------------------------------------------------------


def _cmd_up(args: argparse.Namespace) -> int:
    from shared.launcher import LaunchError, up
    from shared.service import setup_logging

    setup_logging("INFO")
    try:
        return up(args.spec)
    except (LaunchError, DeploymentError) as exc:
        _say("flipper up", f"error: {exc}")
        return EXIT_BAD


def _cmd_execute(args: argparse.Namespace) -> int:
    from shared.client import ClientError, client_session, execute
    from shared.plan_io import PlanFileError, load_plan

    prog = "flipper execute"
    try:
        cfg = _deployment(args)
        if args.plan is not None:
            if args.from_ is not None or args.to is not None:
                raise ValueError("give PLAN.json or --from/--to, not both")
            request = ExecuteRequest(plan=load_plan(Path(args.plan)))
        else:
            if args.from_ is None or args.to is None:
                raise ValueError("give PLAN.json, or both --from X Y and --to X Y")
            request = ExecuteRequest(
                request=PlanRequest(start=tuple(args.from_), goal=tuple(args.to), step=args.step)
            )
    except (DeploymentError, PlanFileError, ValueError, OSError) as exc:
        _say(prog, f"error: {exc}")
        return EXIT_BAD
    try:
        with client_session(cfg) as session:
            keys = Keys(cfg.zenoh.prefix)
            reply = execute(session, keys, request, timeout=args.timeout)
            if isinstance(reply, ErrorReply):
                _say(prog, f"refused: {reply.error}: {reply.message}")
                return EXIT_REFUSED
            sys.stdout.write(
                f"{prog}: accepted run {reply.run_id} ({reply.configurations} configurations)\n"
            )
            if not args.wait:
                return EXIT_OK
            last = watch_run(session, keys, reply.run_id)
            if last is None or last.state != "done":
                why = last.reason if last is not None else "no status"
                _say(prog, f"the run ended {last.state if last else 'unknown'}: {why}")
                return EXIT_STOPPED
            return EXIT_OK
    except (ClientError, DeploymentError, RuntimeError) as exc:
        _say(prog, f"error: {exc}")
        return EXIT_FAIL


def _cmd_stop(args: argparse.Namespace) -> int:
    from shared.client import client_session, stop

    try:
        cfg = _deployment(args)
        with client_session(cfg) as session:
            stop(session, Keys(cfg.zenoh.prefix), reason=args.reason)
    except (DeploymentError, RuntimeError) as exc:
        _say("flipper stop", f"error: {exc}")
        return EXIT_FAIL
    sys.stdout.write("flipper stop: sent\n")
    return EXIT_OK


def _cmd_status(args: argparse.Namespace) -> int:
    from shared.client import client_session

    try:
        cfg = _deployment(args)
        with client_session(cfg) as session:
            w = StatusWatcher(session, Keys(cfg.zenoh.prefix))
            try:
                if not args.watch:
                    st = w.next(args.timeout)
                    if st is None:
                        _say("flipper status", f"no status within {args.timeout:g} s")
                        return EXIT_FAIL
                    sys.stdout.write(status_line(st) + "\n")
                    return EXIT_OK
                stop = threading.Event()
                line = LiveLine()
                try:
                    while not stop.is_set():
                        st = w.next(1.0)
                        if st is not None:
                            line.show(status_line(st))
                except KeyboardInterrupt:
                    pass
                finally:
                    line.end()
                return EXIT_OK
            finally:
                w.close()
    except (DeploymentError, RuntimeError) as exc:
        _say("flipper status", f"error: {exc}")
        return EXIT_FAIL


def _cmd_map_patch(args: argparse.Namespace) -> int:
    from shared.client import client_session
    from shared.elevation import MapError
    from shared.maps import load_npz
    from shared.service import LatestValue

    prog = "flipper map patch"
    try:
        cfg = _deployment(args)
        patch_map = load_npz(Path(args.file))
    except (DeploymentError, MapError, OSError) as exc:
        _say(prog, f"error: {exc}")
        return EXIT_BAD
    heights = np.ascontiguousarray(patch_map.heights, dtype="<f4")
    patch = MapPatch(heights=heights.tobytes(), shape=heights.shape, origin=patch_map.origin)
    try:
        with client_session(cfg) as session:
            keys = Keys(cfg.zenoh.prefix)
            current = None
            for reply in session.get(keys.map_elevation, timeout=5.0):
                if reply.ok is not None:
                    current = decode(reply.ok.payload.to_bytes(), MapMessage)
            if current is None:
                _say(prog, "error: no map from the mapper (is it up?)")
                return EXIT_FAIL
            if abs(current.resolution - patch_map.resolution) > 1e-12:
                _say(
                    prog,
                    f"error: the patch has {patch_map.resolution:g} m cells, the live map "
                    f"{current.resolution:g} m",
                )
                return EXIT_BAD
            maps = LatestValue()
            sub = session.declare_subscriber(keys.map_elevation, maps.callback)
            try:
                session.put(keys.map_patch, encode(patch))
                deadline = time.monotonic() + args.timeout
                seen = 0
                while time.monotonic() < deadline:
                    item = maps.wait_newer(seen, deadline - time.monotonic())
                    if item is None:
                        break
                    seen = item.count
                    m = decode(item.payload, MapMessage)
                    if m.epoch == current.epoch and m.seq > current.seq:
                        sys.stdout.write(f"{prog}: applied, map seq {m.seq}\n")
                        return EXIT_OK
            finally:
                sub.undeclare()
            _say(prog, "the mapper did not publish a new map: rejected (see its log)?")
            return EXIT_REFUSED
    except (DeploymentError, RuntimeError, MessageError) as exc:
        _say(prog, f"error: {exc}")
        return EXIT_FAIL


def add_operator_commands(sub: Any) -> None:
    """Add up, execute, stop, status and map to the ``flipper`` sub-command parser."""
    p = sub.add_parser(
        "up",
        help="start the services of a launch spec and watch them",
        description="Start every service of the launch spec as its own process, each once the"
        " one before is seen alive, prefix their output, and stop them all (last first) on"
        " Ctrl-C or as soon as one dies.",
    )
    p.add_argument("spec", nargs="?", help="launch spec (default: compose/sim.launch.toml)")
    p.set_defaults(func=_cmd_up)

    p = sub.add_parser("execute", help="have the follower drive a plan")
    p.add_argument("plan", nargs="?", metavar="PLAN.json", help="a plan file (flipper plan --out)")
    p.add_argument(
        "--from",
        dest="from_",
        nargs=2,
        type=float,
        metavar=("X", "Y"),
        help="instead of PLAN.json: the follower asks the planner for a plan from S_middle,2 here",
    )
    p.add_argument("--to", nargs=2, type=float, metavar=("X", "Y"), help="... to here (m)")
    p.add_argument("--step", type=float, help="planner step (m), with --from/--to")
    p.add_argument("--wait", action="store_true", help="follow the run's status until it ends")
    p.add_argument("--timeout", type=float, default=660.0, help="s to wait for the answer")
    _zenoh_options(p)
    p.set_defaults(func=_cmd_execute)

    p = sub.add_parser("stop", help="stop the robot now")
    p.add_argument("--reason", default="operator", help="recorded in the follower's status")
    _zenoh_options(p)
    p.set_defaults(func=_cmd_stop)

    p = sub.add_parser("status", help="the follower's status (--watch: a live line)")
    p.add_argument("--watch", action="store_true", help="a live line until Ctrl-C")
    p.add_argument("--timeout", type=float, default=3.0, help="s to wait for a status")
    _zenoh_options(p)
    p.set_defaults(func=_cmd_status)

    p = sub.add_parser("map", help="map operations")
    msub = p.add_subparsers(dest="map_command", metavar="MAPCOMMAND", required=True)
    q = msub.add_parser("patch", help="send new heights for a sub-rectangle of the live map")
    q.add_argument("file", metavar="FILE.npz", help="heights, resolution, origin (on the grid)")
    q.add_argument("--timeout", type=float, default=10.0)
    _zenoh_options(q)
    q.set_defaults(func=_cmd_map_patch)
