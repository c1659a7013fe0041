"""The servo driver writes each command to the servos once (on arrival) and publishes the
state it then reads, and its tick writes only after 1.5 periods without one: one write per
command, not two (issue 3: the servo bus's cycle time; in simulation, sim/joints/command's
traffic), and servo/state in the commands' rhythm (the follower gets it between poses).
Commands faster than twice the tick's rate are merged: the bus is never asked for more."""

from __future__ import annotations

import time

import pytest

from shared.codec import decode, encode
from shared.messages import ServoCommand, ServoState, SimJointsCommand
from tests.system_harness import Collector, stack, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.xdist_group("realtime")]


def test_one_servo_write_per_command_and_the_tick_fills_the_gaps() -> None:
    with stack(("router", "sim", "servo_driver")) as st:
        k = st.keys
        writes = Collector(st.session, k.sim_joints_command)
        states = Collector(st.session, k.servo_state)
        pub = st.session.declare_publisher(k.servo_command, express=True)
        try:
            wait_for(lambda: writes.snapshot(), 5, "the driver's first write")
            cmd = ServoCommand(
                track_left=0.02, track_right=0.02, alpha_l=0, alpha_r=0, beta_l=0, beta_r=0
            )
            # 100 Hz commands for 2 s
            t0 = time.monotonic()
            n = 0
            while time.monotonic() - t0 < 2.0:
                pub.put(encode(cmd))
                n += 1
                time.sleep(max(0.0, t0 + n * 0.01 - time.monotonic()))
            t1 = time.monotonic()
            during = [d for t, d in writes.snapshot() if t0 + 0.1 <= t <= t1]
            rate = len(during) / (t1 - t0 - 0.1)
            print(f"{n} commands in 2 s: {rate:.0f} servo writes per second")
            assert 85 <= rate <= 130, rate  # ~100: one per command (two would be ~200)
            # a state after each write, at once (the tick's own phase would spread these
            # delays over its whole period)
            write_t = [t for t, _ in writes.snapshot() if t0 + 0.1 <= t <= t1]
            state_t = [t for t, _ in states.snapshot() if t0 + 0.1 <= t <= t1]
            assert 85 <= len(state_t) / (t1 - t0 - 0.1) <= 130, len(state_t)
            delays = [min((s - w for w in write_t if w <= s), default=1.0) for s in state_t]
            soon = sum(d <= 0.002 for d in delays) / len(delays)
            print(f"servo/state within 2 ms of a write: {100 * soon:.0f} %")
            assert soon >= 0.8, sorted(delays)[len(delays) // 2]
            # the commands stop: the tick keeps writing, the watchdog's stop among them
            time.sleep(0.5)
            after = [decode(d, SimJointsCommand) for t, d in writes.snapshot() if t > t1 + 0.2]
            assert len(after) >= 20, len(after)
            assert all(c.track_left == 0.0 and c.track_right == 0.0 for c in after)
            late = [decode(d, ServoState) for t, d in states.snapshot() if t > t1 + 0.2]
            assert len(late) >= 20 and late[-1].watchdog, len(late)  # the tick's, >= 50 Hz
        finally:
            states.close()
            writes.close()
            pub.undeclare()


def test_commands_faster_than_twice_the_tick_are_merged_and_the_latest_goes() -> None:
    with stack(("router", "sim", "servo_driver")) as st:
        k = st.keys
        writes = Collector(st.session, k.sim_joints_command)
        pub = st.session.declare_publisher(k.servo_command, express=True)
        try:
            wait_for(lambda: writes.snapshot(), 5, "the driver's first write")
            # 400 Hz commands for 1.5 s (a 360 Hz motion capture's), then a last one
            t0 = time.monotonic()
            n = 0
            while time.monotonic() - t0 < 1.5:
                speed = 0.01 + 0.02 * (n % 2)
                pub.put(encode(ServoCommand(track_left=speed, track_right=speed, **FLAT)))
                n += 1
                time.sleep(max(0.0, t0 + n * 0.0025 - time.monotonic()))
            t1 = time.monotonic()
            pub.put(encode(ServoCommand(track_left=0.04, track_right=0.04, **FLAT)))
            wait_for(
                lambda: decode(writes.snapshot()[-1][1], SimJointsCommand).track_left == 0.04,
                2,
                "the last command written",
            )
            during = [d for t, d in writes.snapshot() if t0 + 0.1 <= t <= t1]
            rate = len(during) / (t1 - t0 - 0.1)
            print(f"{n} commands in 1.5 s: {rate:.0f} servo writes per second")
            assert 100 <= rate <= 215, rate  # at most 2 x the 100 Hz tick (400 unmerged)
        finally:
            writes.close()
            pub.undeclare()


FLAT = {"alpha_l": 0.0, "alpha_r": 0.0, "beta_l": 0.0, "beta_r": 0.0}
