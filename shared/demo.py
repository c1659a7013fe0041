"""The main job: ``flipper demo`` runs the whole system in simulation and writes a run report.

1. Brings the all-in-one simulation up (``compose/sim.launch.toml``, on a free local port so
   it never collides with another deployment), with the scenario as both the mapper's map and
   the simulated world's terrain.
2. Asks the planner for a plan over Zenoh (a plain ``plan`` query).
3. Hands it to the follower (``follower/execute``) and shows its status line while the
   robot drives in closed loop.
4. Records every pose, servo command, servo state and status from the network
   (:class:`RunRecorder`) and writes the report (``shared.run_report``) into ``--out``.

``flipper demo --replay BAG`` replays a recorded real run instead (pose only: router and
tracker bridge; the robot is not driven) and writes the tracked path and the pose rate.
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from shared.cli import add_start_goal_options
from shared.host_stalls import HostStallWatch, Stall, stalls_overlapping
from shared.keys import Keys
from shared.messages import (
    BUS_SILENT,
    ErrorReply,
    ExecuteRequest,
    PlanRequest,
)
from shared.recording import RUN_STREAMS, run_log_from_samples
from shared.service import subscribe_in_order

log = logging.getLogger("flipper.demo")

DEFAULT_SCENARIO = "step:angle=20"
DEFAULT_OUT = Path("out/demo")
TIMEOUT_STOPS = ("pose_stale", "servo_stale")  # stop reasons a host freeze can cause
_BUS = "servo_error: bus: "  # ... and a servo bus on which no servo answered (BUS_SILENT)
HOST_STALL_LOOKBACK = 0.25  # s before the stop's status in which a host stall explains it


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def local_env(port: int, *, tls: bool = False, **sections: dict[str, Any]) -> dict[str, str]:
    """Environment for services on ``port`` (router and clients; ``tls/`` endpoints with
    ``tls``, as ``[security] mode = "mtls"`` needs), plus section overrides."""
    endpoint = f"{'tls' if tls else 'tcp'}/127.0.0.1:{port}"
    env = {
        "FLIPPER_ZENOH__CONNECT": json.dumps([endpoint]),
        "FLIPPER_ZENOH__ROUTER_LISTEN": json.dumps([endpoint]),
    }
    for section, fields in sections.items():
        for field, value in fields.items():
            env[f"FLIPPER_{section.upper()}__{field.upper()}"] = (
                value if isinstance(value, str) else json.dumps(value)
            )
    return env


def wire_env(port: int) -> dict[str, str]:
    """``--wire``: the world speaks the real protocols and the production drivers use them:
    an emulated Dynamixel bus on a pty (unique per run) and a NatNet server on a free port."""
    bus = f"/tmp/flipper-{port}-dynamixel"
    return {
        "FLIPPER_SIM__WIRE": "true",
        "FLIPPER_SIM__WIRE_PORT": bus,
        "FLIPPER_SERVO_DRIVER__BACKEND": "dynamixel",
        "FLIPPER_SERVO_DRIVER__PORT": bus,
        "FLIPPER_TRACKER_BRIDGE__SOURCE": "natnet",
        "FLIPPER_TRACKER_BRIDGE__NATNET_COMMAND_PORT": str(free_port()),
    }


class RunRecorder:
    """Records the run's streams; the callbacks only append (bytes, receive time)."""

    def __init__(self, session: Any, keys: Keys) -> None:
        self._lock = threading.Lock()
        self.raw: dict[str, list[tuple[float, bytes]]] = {k: [] for k in RUN_STREAMS}
        self.t0 = time.monotonic()
        # the streams' receive times in the order the samples came
        self._subs = [
            subscribe_in_order(session, keys.prefix + "/" + suffix, self._cb(suffix))
            for suffix in RUN_STREAMS
        ]

    def _cb(self, name: str) -> Any:
        def cb(sample: Any) -> None:
            t = time.monotonic()
            data = sample.payload.to_bytes()
            with self._lock:
                self.raw[name].append((t, data))

        return cb

    def restart(self) -> None:
        with self._lock:
            for v in self.raw.values():
                v.clear()
            self.t0 = time.monotonic()

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()

    def run_log(self, time_map: Callable[[np.ndarray], np.ndarray] | None = None) -> Any:
        """The recorded streams as a ``shared.run_report.RunLog`` (bad messages skipped).
        ``time_map``: receive times (monotonic s, array) to the log's clock (e.g. the
        simulated world's, ``shared.stack_run``); None: the monotonic clock."""
        with self._lock:
            raw = {k: list(v) for k, v in self.raw.items()}
        if time_map is None:
            return run_log_from_samples(raw, self.t0)
        mapped = {
            name: list(
                zip(time_map(np.array([t for t, _ in items])), [d for _, d in items], strict=True)
            )
            for name, items in raw.items()
            if items
        }
        return run_log_from_samples(mapped, float(time_map(np.array([self.t0]))[0]))


def run_demo(
    scenario: str,
    out: Path,
    *,
    start: tuple[float, float] = (0.0, 0.0),
    goal: tuple[float, float] = (1.5, 0.0),
    step: float | None = None,
    live: bool = True,
    extra_env: dict[str, str] | None = None,
    timeout: float = 900.0,
    wire: bool = False,
    physics: str = "quasi_static",
    friction: float | None = None,
) -> dict[str, Any]:
    """Bring the simulation up, plan, follow, record, report; returns the summary."""
    from shared.client import client_session, execute, plan
    from shared.launcher import Launcher, load_spec
    from shared.operator_cli import watch_run
    from shared.plan_io import write_json_atomic
    from shared.robot import load_robot
    from shared.run_report import write_run_report

    port = free_port()
    env = local_env(
        port,
        recorder={"directory": str(out / "recording")},
        mapper={"map": scenario, "start": list(start), "goal": list(goal)},
        sim={
            "map": scenario,
            "start": [start[0], start[1], 0.0],
            "physics": physics,
            **({} if friction is None else {"friction": friction}),
        },
    )
    if wire:
        env.update(wire_env(port))
    env.update(extra_env or {})
    spec, cfg_path = load_spec(None)
    out.mkdir(parents=True, exist_ok=True)
    t_begin = time.monotonic()
    with (
        HostStallWatch() as host,
        Launcher(spec, cfg_path, env=env, log_dir=out / "logs", out=ServiceLog()) as launcher,
    ):
        cfg = launcher.cfg
        keys = Keys(cfg.zenoh.prefix)
        log.info("all services up in %.1f s (router on port %d)", time.monotonic() - t_begin, port)
        with client_session(cfg) as session:
            log.info("asking the planner for a plan %s -> %s over %s", start, goal, scenario)
            t_plan = time.perf_counter()
            reply = plan(session, keys, PlanRequest(start=start, goal=goal, step=step), timeout)
            round_trip = time.perf_counter() - t_plan
            if isinstance(reply, ErrorReply):
                raise RuntimeError(f"the planner refused: {reply.error}: {reply.message}")
            doc = reply.plan_document()
            write_json_atomic(out / "plan.json", doc)
            log.info(
                "plan: %d configurations, planning %.2f s (round trip %.2f s)",
                len(doc["configurations"]),
                reply.planning_time,
                round_trip,
            )
            recorder = RunRecorder(session, keys)
            try:
                ex = execute(session, keys, ExecuteRequest(plan=doc), timeout=30.0)
                if isinstance(ex, ErrorReply):
                    raise RuntimeError(f"the follower refused: {ex.error}: {ex.message}")
                log.info("following run %s", ex.run_id)
                last = watch_run(session, keys, ex.run_id, live=live, timeout=timeout)
                time.sleep(0.3)  # the last states after the stop
            finally:
                recorder.close()
            dead = launcher.dead()
            run_log = recorder.run_log()
            t0 = recorder.t0
        stalls = [s for s in host.stalls() if s.end >= t0]
    robot = load_robot(cfg.follower.robot)
    blamed = host_stalls_at_stop(run_log, t0, stalls)
    if blamed:
        log.warning(
            "the run stopped on a timeout while the host froze (a CPU ran none of its "
            "processes: %s); the follower stopped the robot as it must",
            ", ".join(f"{1e3 * s.duration:.0f} ms at {s.start - t0:.2f} s" for s in blamed),
        )
    summary = write_run_report(
        doc,
        run_log,
        robot,
        out,
        extra={
            "scenario": scenario,
            "wire": wire,
            "physics": physics,
            "friction": cfg.sim.friction if physics == "mujoco" else None,
            "plan_query_round_trip": round_trip,
            "planning_time": reply.planning_time,
            "services_died": [f"{n} (exit {c})" for n, c in dead],
            "final_status": last.model_dump(mode="json", by_alias=True) if last else None,
            "host_stalls": [[s.start - t0, s.duration] for s in stalls],
            "stopped_by_host_stall": bool(blamed),
            "recording": str(out / "recording" / f"{ex.run_id}.mcap"),
        },
        save_log=True,
    )
    if physics == "mujoco":
        _add_rendered_view(summary, run_log, cfg, out)
    return summary


def _add_rendered_view(summary: dict[str, Any], run_log: Any, cfg: Any, out: Path) -> None:
    """render.png and render.gif: the robot in the MuJoCo world during the run (from the
    recorded poses and flipper angles); a failure to render is a report warning."""
    from services.sim.mjcf import physics_settings
    from services.sim.render import render_run
    from shared.maps import load_map
    from shared.plan_io import write_json_atomic
    from shared.robot import load_robot

    sc = cfg.sim
    try:
        emap = load_map(sc.map, (sc.start[0], sc.start[1]), (sc.start[0] + 1.5, sc.start[1]))
        summary["figures"] += render_run(
            run_log, emap, load_robot(sc.robot), physics_settings(sc), out
        )
    except Exception as exc:  # noqa: BLE001 - any renderer failure is reported, not fatal
        log.warning("render.png / render.gif not made: %s", exc)
        summary["warnings"].append(f"render.png / render.gif not made: {exc}")
    write_json_atomic(out / "summary.json", summary)


def timeout_stop(reason: str | None) -> bool:
    """Whether a stop reason is a timeout, which a frozen host causes as surely as a fault
    does: no pose or no servo state in time (``TIMEOUT_STOPS``), or a Dynamixel bus on
    which every servo missed its replies (``servo_error: bus: PORT: no servo answers``; an
    emulated bus's server is one of the frozen processes). A servo's own error is not."""
    if not reason:
        return False
    silent_bus = reason.startswith(_BUS) and reason.endswith(f": {BUS_SILENT}")
    return reason.startswith(TIMEOUT_STOPS) or silent_bus


def host_stalls_at_stop(run_log: Any, t0: float, stalls: list[Stall]) -> list[Stall]:
    """The host stalls that explain the run's stop, or [] when none does.

    The run must have stopped (its first ``stopped`` status, at ``run_log.status_t`` s after
    ``t0`` on the monotonic clock) for a timeout (``timeout_stop``), and a stall must overlap
    the ``HOST_STALL_LOOKBACK`` s before that status arrived.
    """
    for t, state, reason in zip(
        run_log.status_t, run_log.status_state, run_log.status_reason, strict=True
    ):
        if state != "stopped":
            continue
        if not timeout_stop(reason):
            return []
        t_stop = t0 + float(t)
        return stalls_overlapping(stalls, t_stop - HOST_STALL_LOOKBACK, t_stop)
    return []


def run_demo_retrying(
    scenario: str, out: Path, *, host_stall_retries: int = 1, **kwargs: Any
) -> dict[str, Any]:
    """:func:`run_demo`, run again (up to ``host_stall_retries`` times) when a run stopped
    because the host froze (``stopped_by_host_stall``). Nothing is lost: each earlier attempt's
    report is moved into ``out/attempt-<n>/`` and listed in the final summary's
    ``earlier_attempts``."""
    import shutil

    if host_stall_retries < 0:
        raise ValueError(f"host_stall_retries must be >= 0, not {host_stall_retries}")
    earlier: list[dict[str, Any]] = []
    for attempt in range(1, host_stall_retries + 2):
        summary = run_demo(scenario, out, **kwargs)
        if not summary.get("stopped_by_host_stall") or attempt > host_stall_retries:
            break
        keep = out / f"attempt-{attempt}"
        keep.mkdir()
        for item in list(out.iterdir()):
            if not item.name.startswith("attempt-"):
                shutil.move(str(item), str(keep / item.name))
        earlier.append(
            {
                "report": keep.name,
                "stop_reasons": summary["stop_reasons"],
                "host_stalls": summary["host_stalls"],
            }
        )
        log.warning("attempt %d stopped by a host freeze (report kept in %s); again", attempt, keep)
    if earlier:
        summary["earlier_attempts"] = earlier
        from shared.plan_io import write_json_atomic

        write_json_atomic(out / "summary.json", summary)
    return summary


class ServiceLog:
    """Where the services' prefixed output goes during the demo: the log, at debug level."""

    def write(self, text: str) -> int:
        for line in text.splitlines():
            if " WARNING " in line or " ERROR " in line:
                logging.getLogger("flipper.services").warning("%s", line)
            else:
                logging.getLogger("flipper.services").debug("%s", line)
        return len(text)

    def flush(self) -> None:
        return None


def _cmd_demo(args: argparse.Namespace) -> int:
    from shared.service import setup_logging

    setup_logging("DEBUG" if getattr(args, "verbose_main", 0) else "INFO")
    out = Path(args.out)
    if args.replay is not None:
        from shared.replay_demo import run_replay_demo

        summary = run_replay_demo(Path(args.replay), out, duration=args.duration)
        sys.stdout.write(f"flipper demo: replay report in {out} ({summary['poses']} poses)\n")
        return 0
    try:
        summary = run_demo_retrying(
            args.scenario,
            out,
            host_stall_retries=args.host_stall_retries,
            start=tuple(args.start),
            goal=tuple(args.goal),
            step=args.step,
            live=not args.quiet,
            wire=args.wire,
            physics=args.physics,
            friction=args.friction,
        )
    except RuntimeError as exc:
        sys.stderr.write(f"flipper demo: {exc}\n")
        return 1
    verdict = "SUCCESS" if summary.get("success") else "FAILED"
    for a in summary.get("earlier_attempts", []):
        sys.stdout.write(
            f"flipper demo: an earlier attempt stopped ({', '.join(a['stop_reasons'])}) while "
            f"the host froze; its report is in {out / a['report']}/\n"
        )
    if summary.get("stopped_by_host_stall"):
        verdict += " (the host froze: a CPU ran none of its processes for tens of ms)"
    for w in summary.get("warnings", []):
        sys.stdout.write(f"flipper demo: warning: {w}\n")
    sys.stdout.write(
        f"flipper demo: {verdict}: final position error "
        f"{_mm(summary.get('final_position_error'))}, max lateral error "
        f"{_mm(summary.get('max_lateral_error'))}, command rate "
        f"{summary.get('command_rate_hz') or 0:.1f} Hz; report in {out}/ "
        f"(summary.json, position.png, orientation.png, flippers.png, tracks.png, plan.png)\n"
    )
    return 0 if summary.get("success") else 4


def _non_negative_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, not {n}")
    return n


def _mm(v: Any) -> str:
    return "n/a" if v is None else f"{1e3 * float(v):.1f} mm"


def add_demo_command(sub: Any) -> None:
    p = sub.add_parser(
        "demo",
        help="the main job: run the whole system in simulation and write a run report",
        description="Start every service in simulation, plan over the scenario through the "
        "planner service, follow the plan in closed loop, and write a run report.",
        epilog="exit codes: 0 the run succeeded, 1 the system could not run, 2 bad input,"
        " 4 the run did not succeed (its report is written either way)",
    )
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, help="MAP (default %(default)s)")
    add_start_goal_options(p)
    p.add_argument("--step", type=float, help="planner step (m)")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="report folder (default %(default)s)")
    p.add_argument("--replay", metavar="BAG", help="replay a recorded run instead (pose only)")
    p.add_argument("--duration", type=float, help="--replay: s to record (default: the bag's)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument(
        "--wire",
        action="store_true",
        help="the simulated world speaks the real protocols (an emulated Dynamixel bus, a "
        "NatNet server) and the production servo driver and tracker bridge use them",
    )
    p.add_argument(
        "--physics",
        choices=("quasi_static", "mujoco"),
        default="quasi_static",
        help="the simulated world: quasi_static (geometry) or mujoco (rigid-body physics; "
        "default %(default)s)",
    )
    p.add_argument("--friction", type=float, help="mujoco: sliding friction (default 0.7)")
    p.add_argument(
        "--host-stall-retries",
        type=_non_negative_int,
        default=2,
        metavar="N",
        help="run again, at most N times, when a run stopped because the whole host froze "
        "(measured by an independent witness process; earlier reports kept in "
        "OUT/attempt-<n>/; default %(default)s)",
    )
    p.set_defaults(func=_cmd_demo)
