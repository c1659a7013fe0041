"""What one pose's work costs in the follower, run back to back and after a 10 ms sleep.

A service on the control path sleeps between poses (10 ms at 100 Hz); on a virtual machine
whose idle CPUs halt, the code then runs with cold caches. This prints, per piece of the
follower's per-pose path, the time of one call in a tight loop and one call after each
sleep (p50 and p99), and their ratio: what a hop of the control path costs on this host
(prints figures; not a test).

Usage: python benchmarks/bench_wakeup.py [--calls 300] [--sleep 0.01]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from services.follower.control import (  # noqa: E402
    FOLLOWING,
    FollowPlan,
    ServoSample,
    control_step,
    follow_plan_from_doc,
    initial_state,
    pose_sample,
)
from shared.codec import decode, encode  # noqa: E402
from shared.deployment import FollowerConfig  # noqa: E402
from shared.messages import Pose, ServoCommand  # noqa: E402
from shared.pose import base_from_rigid_body, rigid_body_pose  # noqa: E402
from shared.robot import RobotModel  # noqa: E402
from tests.test_lockstep import _plan as plan_of  # noqa: E402


def _plan() -> FollowPlan:
    """The follower's plan of a 1 m run on the flat map."""
    doc, _ = plan_of("flat", 1.0)
    return follow_plan_from_doc(doc)


def _times(fn: Callable[[], object], calls: int, sleep: float) -> np.ndarray:
    out = np.empty(calls)
    for i in range(calls):
        if sleep:
            time.sleep(sleep)
        t = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t
    return 1e6 * out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--sleep", type=float, default=0.01, help="s between the calls")
    args = ap.parse_args()
    robot = RobotModel()
    plan = _plan()
    q0 = plan.configurations[0]
    pos, quat = rigid_body_pose(q0[:3], q0[3], q0[4], q0[5], robot)
    wire = encode(Pose(position=tuple(pos), orientation=tuple(quat), source_stamp=1.0))
    pose = pose_sample(1.0, pos, quat, True, robot)
    cfg = FollowerConfig()
    state = replace(
        initial_state(0.0),
        phase=FOLLOWING,
        last_t=0.99,
        command_flippers=plan.flippers[0].copy(),
        pitch_ref=0.0,
    )
    servo = ServoSample(t=1.0, flippers=plan.flippers[0].copy())
    cmd = ServoCommand(
        track_left=0.1, track_right=0.1, alpha_l=0.0, alpha_r=0.0, beta_l=0.0, beta_r=0.0
    )
    pieces: list[tuple[str, Callable[[], object]]] = [
        ("msgpack.unpackb (a pose)", lambda: msgpack.unpackb(wire)),
        ("decode(Pose) (msgpack + pydantic)", lambda: decode(wire, Pose)),
        ("base_from_rigid_body (numpy)", lambda: base_from_rigid_body(pos, quat, robot)),
        ("pose_sample (plain floats)", lambda: pose_sample(1.0, pos, quat, True, robot)),
        (
            "control_step (following)",
            lambda: control_step(plan, state, pose, servo, cfg, robot),
        ),
        ("encode(ServoCommand)", lambda: encode(cmd)),
    ]
    print(f"{args.calls} calls each; 'after sleep': one call after each {1e3 * args.sleep:g} ms")
    print(f"{'piece':36s} {'back to back p50/p99 us':>24s} {'after sleep p50/p99 us':>24s} ratio")
    for name, fn in pieces:
        hot = _times(fn, args.calls, 0.0)
        cold = _times(fn, args.calls, args.sleep)
        print(
            f"{name:36s} {np.percentile(hot, 50):10.1f} / {np.percentile(hot, 99):8.1f}"
            f"     {np.percentile(cold, 50):10.1f} / {np.percentile(cold, 99):8.1f}"
            f"  {np.percentile(cold, 50) / np.percentile(hot, 50):5.1f}x"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
