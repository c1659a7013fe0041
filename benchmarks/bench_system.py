"""The distributed system's timing, measured on this machine (prints figures; not a test).

Starts every service (all-in-one simulation, flat map) on a free port, then:

1. follows a 1 m plan and records, in this (observer) process, every ``tracker/pose`` and
   ``servo/command`` with its receive time: the command period (p50/p99; target: p99 within
   1 ms of 10 ms) and the pose-to-command latency (a command carries the ``source_stamp`` of
   the pose it answers; latency = its receive time minus that pose's receive time, both here;
   target p99 <= 2 ms);
2. sends ``--queries`` plan queries for a short flat plan: round trip minus the planner's own
   ``planning_time`` (target <= 5 ms);
3. the safety deadlines: ``follower/stop`` to a zero track command at the motors, and the
   tracker bridge killed to a zero command (target 100 ms), measured as the tests do.

Usage: python benchmarks/bench_system.py [--queries 20] [--realtime-priority N] [--cpus 1/0]
       [--cpu-wakeup-latency US]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from shared.codec import decode, encode  # noqa: E402
from shared.deployment import FollowerConfig  # noqa: E402
from shared.messages import (  # noqa: E402
    ErrorReply,
    ExecuteReply,
    ExecuteRequest,
    FollowerStatus,
    PlanReply,
    PlanRequest,
    Pose,
    ServoCommand,
    StopRequest,
)
from shared.scheduling import (  # noqa: E402
    CPU_LATENCY_DEVICE,
    CPU_LATENCY_NO_LIMIT_US,
    cpu_latency_now,
)
from tests.system_harness import Collector, stack, wait_for  # noqa: E402
from tests.test_system_faults import _first_zero_after  # noqa: E402

FORWARD_SPEED = FollowerConfig().forward_speed  # m/s: how long the run takes

# METHOD's own 50 ms pose timer (the test harness's default is its 2x CI margin)
SECTIONS = {"mapper": {"map": "flat"}, "sim": {"map": "flat"}, "follower": {"pose_timeout": 0.05}}


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q))


def _status(col: Collector) -> FollowerStatus | None:
    items = col.snapshot()
    return decode(items[-1][1], FollowerStatus) if items else None


def _execute(st, status: Collector, length: float) -> str:  # type: ignore[no-untyped-def]
    s = wait_for(lambda: _status(status) and _status(status).position, 5, "a pose")
    x, y = s[0], s[1]
    req = ExecuteRequest(request=PlanRequest(start=(x, y), goal=(x + length, y)))
    replies = list(st.session.get(st.keys.follower_execute, payload=encode(req), timeout=120))
    if not replies or replies[0].ok is None:
        raise SystemExit(
            f"execute failed: {replies and decode(replies[0].err.payload.to_bytes(), ErrorReply)}"
        )
    run_id = decode(replies[0].ok.payload.to_bytes(), ExecuteReply).run_id

    def following() -> bool:
        s = _status(status)
        return bool(s and s.run_id == run_id and s.state == "following")

    wait_for(following, 60, "following")
    # the step that starts following still commands zero tracks: let the tracks drive first,
    # or a deadline measured from here would end at that zero command
    time.sleep(0.3)
    return run_id


def _cpus(text: str) -> tuple[list[int], list[int]]:
    """``--cpus 1/0`` (CONTROL/BACKGROUND, each a comma-separated list of CPUs)."""
    control, slash, background = text.partition("/")
    try:
        pair = (
            [int(c) for c in control.split(",") if c],
            [int(c) for c in background.split(",") if c],
        )
    except ValueError:
        pair = ([], [])
    if not slash or not all(pair):
        raise argparse.ArgumentTypeError(f"{text!r}: CONTROL/BACKGROUND CPU lists, e.g. 1/0")
    return pair


def _scheduling_said(args: argparse.Namespace) -> str:
    """The ``[scheduling]`` settings of this run, in words."""
    said = [
        f"SCHED_FIFO {args.realtime_priority}"
        if args.realtime_priority
        else "the normal scheduler",
        "CPUs {} (the rest on {})".format(*(",".join(map(str, c)) for c in args.cpus))
        if args.cpus
        else "any CPU",
    ]
    if args.cpu_wakeup_latency is not None:
        us = args.cpu_wakeup_latency
        said.append("idle CPUs poll" if us == 0 else f"idle CPUs wake within {us} us")
    return ", ".join(said)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--queries", type=int, default=20)
    ap.add_argument("--length", type=float, default=1.0, help="m of plan to follow")
    ap.add_argument(
        "--realtime-priority",
        type=int,
        default=0,
        help="[scheduling] realtime_priority of the control path, and of this observer's"
        " threads (0: the normal scheduler)",
    )
    ap.add_argument(
        "--cpus",
        type=_cpus,
        metavar="CONTROL/BACKGROUND",
        help="[scheduling] control_cpus and background_cpus, as comma-separated CPU lists,"
        " e.g. 1/0 (default: the services run on any CPU)",
    )
    ap.add_argument(
        "--cpu-wakeup-latency",
        type=int,
        metavar="US",
        help="[scheduling] cpu_wakeup_latency_us: idle CPUs wake within US microseconds while"
        " the control path runs (0: they poll; needs root; default: the kernel decides)",
    )
    args = ap.parse_args()
    sections = dict(SECTIONS)
    scheduling: dict[str, object] = {}
    if args.realtime_priority:
        scheduling["realtime_priority"] = args.realtime_priority
    if args.cpus:
        scheduling["control_cpus"], scheduling["background_cpus"] = args.cpus
    if args.cpu_wakeup_latency is not None:
        scheduling["cpu_wakeup_latency_us"] = args.cpu_wakeup_latency
    if scheduling:
        sections["scheduling"] = scheduling
    with stack(sections=sections) as st:
        if args.realtime_priority:
            # the observer measures receive times: its threads (Zenoh's among them) at the
            # control path's priority, set once the services (which must not inherit it) run
            param = os.sched_param(args.realtime_priority)
            for tid in os.listdir("/proc/self/task"):
                os.sched_setscheduler(int(tid), os.SCHED_FIFO, param)
        k = st.keys
        status = Collector(st.session, k.follower_status)
        poses = Collector(st.session, k.tracker_pose)
        commands = Collector(st.session, k.servo_command)
        joints = Collector(st.session, k.sim_joints_command)
        mocaps = Collector(st.session, k.sim_mocap)
        # the floor: a thread that only wakes every 10 ms, beside the system, at the control
        # path's priority; started before the run so that its start-up disturbs nothing
        timer = subprocess.Popen(
            [
                sys.executable,
                str(Path(__file__).with_name("bench_timer.py")),
                "--duration",
                f"{0.9 * args.length / FORWARD_SPEED:.1f}",
                "--fifo",
                str(args.realtime_priority),
                "--label",
                "a 100 Hz timer thread beside the system",
            ],
            stdout=subprocess.PIPE,
            text=True,
            # not this observer's SCHED_FIFO while it imports (that starved the world's
            # physics thread, holding the GIL its clock thread needs): it takes it after
            preexec_fn=lambda: os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0)),
        )
        run_id = _execute(st, status, args.length)
        t_follow = time.monotonic()
        # what the kernel holds while the services run (the strictest request of any process)
        latency_held = cpu_latency_now() if os.access(CPU_LATENCY_DEVICE, os.R_OK) else None

        def done() -> bool:
            s = _status(status)
            return bool(s and s.run_id == run_id and s.state in ("done", "stopped"))

        wait_for(done, 600, "the run's end", period=0.1)
        t_end = time.monotonic()
        timer_line = timer.communicate(timeout=60)[0].strip()
        final = _status(status)
        pose_t = {decode(d, Pose).source_stamp: t for t, d in poses.snapshot()}
        cmds = [(t, decode(d, ServoCommand)) for t, d in commands.snapshot()]
        cmds = [(t, c) for t, c in cmds if t_follow <= t <= t_end]
        ct = np.array([t for t, _ in cmds])
        period_ms = 1e3 * np.diff(ct)
        # where the period's tail enters: the world's frames, the bridge's poses
        stages = {
            name: 1e3 * np.diff([t for t, _ in col.snapshot() if t_follow <= t <= t_end])
            for name, col in (("sim/mocap", mocaps), ("tracker/pose", poses))
        }
        lat = np.array(
            [
                1e3 * (t - pose_t[c.pose_source_stamp])
                for t, c in cmds
                if c.pose_source_stamp in pose_t
            ]
        )
        mocap_t = {decode(d, Pose).source_stamp: t for t, d in mocaps.snapshot()}
        bridge = np.array([1e3 * (t - mocap_t[s]) for s, t in pose_t.items() if s in mocap_t])
        # plan query overhead
        overhead = []
        for _ in range(args.queries):
            t0 = time.perf_counter()
            replies = list(
                st.session.get(
                    k.plan,
                    payload=encode(PlanRequest(start=(0.0, 0.0), goal=(0.2, 0.0))),
                    timeout=60,
                )
            )
            rt = time.perf_counter() - t0
            plan = decode(replies[0].ok.payload.to_bytes(), PlanReply)
            overhead.append(1e3 * (rt - plan.planning_time))
        ov = np.array(overhead)
        # safety deadlines
        _execute(st, status, 0.5)
        t_stop = time.monotonic()
        st.session.put(k.follower_stop, encode(StopRequest(reason="bench")))
        stop_ms = 1e3 * _first_zero_after(joints, t_stop)
        wait_for(lambda: _status(status).state == "stopped", 2, "stopped")
        _execute(st, status, 0.5)
        st.child("tracker_bridge").send_signal(signal.SIGKILL)
        wait_for(lambda: st.child("tracker_bridge").poll() is not None, 5, "bridge gone")
        t_last = poses.snapshot()[-1][0]
        stale_ms = 1e3 * _first_zero_after(joints, t_last)
        for c in (status, poses, commands, joints, mocaps):
            c.close()

    period_met = abs(pct(period_ms, 99) - 10) <= 1
    print(f"scheduling of the control path: {_scheduling_said(args)}")
    if latency_held is not None:
        print(
            "  the kernel's CPU wake-up latency during the run: "
            + (f"<= {latency_held} us" if latency_held < CPU_LATENCY_NO_LIMIT_US else "no limit")
        )
    print(
        f"run: {final.state if final else '?'} ({final.reason if final else ''}) after "
        f"{t_end - t_follow:.1f} s following, "
        f"{ct.size} commands"
    )
    print(
        f"command period      p50 {pct(period_ms, 50):6.2f} ms  p99 {pct(period_ms, 99):6.2f} ms"
        f"  max {period_ms.max():6.2f} ms   target: p99 within 1 ms of 10 ms "
        f"-> {'met' if period_met else 'MISSED'}"
    )
    if not period_met and not (args.realtime_priority and latency_held == 0):
        print(
            "  (the real-time configuration: --realtime-priority 20 --cpu-wakeup-latency 0;"
            " README, 'Real-time scheduling', and compose/robot.toml)"
        )
    for name, per in stages.items():
        print(
            f"  {name + ' period':<20}p50 {pct(per, 50):6.2f} ms  p99 {pct(per, 99):6.2f} ms"
            f"  max {per.max():6.2f} ms"
        )
    print(f"  {timer_line}")
    print(
        f"mocap-to-pose       p50 {pct(bridge, 50):6.2f} ms  p99 {pct(bridge, 99):6.2f} ms"
        f"  max {bridge.max():6.2f} ms   (the tracker bridge's hop)"
    )
    print(
        f"pose-to-command     p50 {pct(lat, 50):6.2f} ms  p99 {pct(lat, 99):6.2f} ms"
        f"  max {lat.max():6.2f} ms   target: p99 <= 2 ms "
        f"-> {'met' if pct(lat, 99) <= 2 else 'MISSED'}  ({lat.size} matched)"
    )
    print(
        f"plan query overhead p50 {pct(ov, 50):6.2f} ms  p99 {pct(ov, 99):6.2f} ms"
        f"  ({ov.size} queries)   target: <= 5 ms -> {'met' if pct(ov, 50) <= 5 else 'MISSED'}"
    )
    if ov.size > 2:
        # the first replies of a session pair set up Zenoh's shared memory (payloads >= 3 KiB)
        print(
            f"  first two queries {ov[0]:6.2f} / {ov[1]:6.2f} ms; the others p50"
            f" {pct(ov[2:], 50):6.2f} ms  p99 {pct(ov[2:], 99):6.2f} ms"
        )
    print(
        f"follower/stop -> zero track command at the motors: {stop_ms:6.1f} ms"
        f"   target 100 ms -> {'met' if stop_ms <= 100 else 'MISSED'}"
    )
    print(
        f"last pose (bridge killed) -> zero track command:   {stale_ms:6.1f} ms"
        f"   target 100 ms -> {'met' if stale_ms <= 100 else 'MISSED'}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
