"""Faults in the closed loop, in the simulated world: each ends with the tracks stopped.

Deadlines are measured on this host's monotonic clock from the event (the last pose, the last
command, the stop request) to the first joint command with zero track speed reaching the
simulated motors (``sim/joints/command``), and asserted with a 2x margin for a loaded 2-core
CI machine; the measured values are printed (``-s``) and the benchmarks report them.
"""

from __future__ import annotations

import math
import signal
import time

import msgpack
import pytest

from shared.codec import decode, encode, encode_map
from shared.messages import (
    ErrorReply,
    FollowerStatus,
    ServoState,
    SimJointsCommand,
    StopRequest,
)
from tests.system_harness import (
    Collector,
    Stack,
    assert_run_done,
    rerun_if_host_froze,
    run_end,
    stack,
    start_run,
    wait_for,
)

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.xdist_group("realtime")]

MAP = "flat"
MARGIN = 2.0
POSE_STALE_DEADLINE = 0.100  # s, issue 3
WATCHDOG_DEADLINE = 0.150  # s
STOP_DEADLINE = 0.100  # s: "at once" = within a control period plus transport, generously
WORLD = {"mapper": {"map": MAP}, "sim": {"map": MAP}}
# METHOD's own 50 ms pose_timeout (not the harness's CI margin): its stop is tested here
SECTIONS = {**WORLD, "follower": {"pose_timeout": 0.05}}


def _latest(col: Collector, kind):  # type: ignore[no-untyped-def]
    items = col.snapshot()
    return decode(items[-1][1], kind) if items else None


def _status(col: Collector) -> FollowerStatus | None:
    return _latest(col, FollowerStatus)


def _first_after(col: Collector, t_event: float, kind, stopped, what: str) -> float:  # type: ignore[no-untyped-def]
    """Time (s after ``t_event``) of the first ``kind`` message on ``col`` that is ``stopped``."""

    def find() -> float | None:
        for t, data in col.snapshot():
            if t >= t_event and stopped(decode(data, kind)):
                return t - t_event
        return None

    return float(wait_for(find, 5.0, what))


def _first_zero_after(col: Collector, t_event: float) -> float:
    """Time (s after t_event) of the first joint command with both tracks at zero."""
    return _first_after(
        col,
        t_event,
        SimJointsCommand,
        lambda m: m.track_left == 0.0 and m.track_right == 0.0,
        "a zero track command to the motors",
    )


def _measured_stop_after(col: Collector, t_event: float, eps: float = 0.005) -> float:
    """Time (s after t_event) of the first servo state with both tracks below ``eps`` m/s."""
    return _first_after(
        col,
        t_event,
        ServoState,
        lambda m: abs(m.track_left) < eps and abs(m.track_right) < eps,
        "measured track speeds near zero",
    )


GARBAGE = [
    b"\xc1",
    b"",
    encode_map({"schema": "flipper.unknown/1"}),
    msgpack.packb({"schema": "flipper.pose/1", "position": [math.nan, 0, 0]}),
    msgpack.packb([1, 2, 3]),
]


@rerun_if_host_froze
def test_malformed_messages_stop_and_pose_loss() -> None:
    with stack(sections=SECTIONS) as st:
        k = st.keys
        status = Collector(st.session, k.follower_status)
        joints = Collector(st.session, k.sim_joints_command)
        state = Collector(st.session, k.servo_state)
        poses = Collector(st.session, k.tracker_pose)
        try:
            # 1. malformed messages on every key any service subscribes to
            subscribed = [
                k.map_patch,
                k.map_inflated,
                k.tracker_pose,
                k.servo_state,
                k.follower_stop,
                k.servo_command,
                k.sim_joints_command,
                k.sim_joints_state,
                k.sim_mocap,
            ]
            for key in subscribed:
                for g in GARBAGE:
                    st.session.put(key, g)
            for g in GARBAGE:
                for key in (k.plan, k.follower_execute):
                    replies = list(st.session.get(key, payload=g, timeout=10.0))
                    assert len(replies) == 1, (key, g[:40], len(replies))  # never silence
                    err = replies[0].err
                    assert err is not None
                    assert decode(err.payload.to_bytes(), ErrorReply).error == "bad_request"
            wait_for(lambda: len(poses.snapshot()) > 50, 5, "poses flowing after the garbage")
            assert st.launcher.dead() == []
            for name in (
                "router",
                "sim",
                "mapper",
                "planner",
                "tracker_bridge",
                "servo_driver",
                "follower",
            ):
                assert st.alive(name), name
            assert "Traceback" not in st.output.text()

            # 2. follower/stop stops the tracks at once
            run_id = start_run(st.session, st.keys, status, ahead=1.0, host=st.host)
            t_stop = time.monotonic()
            st.session.put(k.follower_stop, encode(StopRequest(reason="test")))
            dt_cmd = _first_zero_after(joints, t_stop)
            dt_meas = _measured_stop_after(state, t_stop)
            s = wait_for(
                lambda: _status(status) if _status(status).state == "stopped" else None,
                2,
                "stopped status",
            )
            assert s.run_id == run_id and s.reason and s.reason.startswith("cancelled"), s
            print(
                f"follower/stop: zero command to the motors after {1e3 * dt_cmd:.1f} ms, "
                f"measured speed < 5 mm/s after {1e3 * dt_meas:.1f} ms"
            )
            assert dt_cmd <= MARGIN * STOP_DEADLINE

            # a stopped follower stays stopped: no track command moves until the next execute
            time.sleep(0.5)
            assert _status(status).state == "stopped"
            assert all(
                decode(d, SimJointsCommand).track_left == 0.0
                for t, d in joints.snapshot()
                if t > t_stop + dt_cmd
            )

            # 3. the tracker bridge dies mid-run: the follower stops the tracks (pose_stale)
            run_id = start_run(st.session, st.keys, status, ahead=1.0, host=st.host)
            st.child("tracker_bridge").send_signal(signal.SIGKILL)
            wait_for(lambda: st.child("tracker_bridge").poll() is not None, 5, "bridge gone")
            t_last = poses.snapshot()[-1][0]
            dt_cmd = _first_zero_after(joints, t_last)
            dt_meas = _measured_stop_after(state, t_last)
            s = wait_for(
                lambda: _status(status) if _status(status).state == "stopped" else None,
                2,
                "stopped status",
            )
            assert s.reason and s.reason.startswith("pose_stale"), s
            print(
                f"tracker bridge killed: zero command to the motors {1e3 * dt_cmd:.1f} ms after "
                f"the last pose (deadline {1e3 * POSE_STALE_DEADLINE:.0f} ms), measured speed "
                f"< 5 mm/s after {1e3 * dt_meas:.1f} ms"
            )
            assert dt_cmd <= MARGIN * POSE_STALE_DEADLINE
            assert dt_cmd >= 0.045, "stopped before the 50 ms pose timeout: not the timer?"
            _restarted_and_a_new_run_succeeds(st, status, "tracker_bridge")
        finally:
            for c in (status, joints, state, poses):
                c.close()


def _restarted_and_a_new_run_succeeds(st: Stack, status: Collector, name: str) -> None:
    """The killed service started again: seen by liveliness, and a new run reaches done."""
    since = time.monotonic()
    st.launcher.restart(name)
    assert st.alive(name), f"{name} not seen again"
    run_id = start_run(st.session, st.keys, status, ahead=0.2, since=since, host=st.host)
    run_end(status, run_id, 60)
    assert_run_done(st, status.snapshot(), run_id)
    print(f"{name} restarted: seen again, and a new run succeeded")


@rerun_if_host_froze
def test_follower_killed_servo_watchdog_stops_tracks() -> None:
    # the servo watchdog is tested here, not the pose timer: the harness's CI pose_timeout
    with stack(sections=WORLD) as st:
        k = st.keys
        status = Collector(st.session, k.follower_status)
        joints = Collector(st.session, k.sim_joints_command)
        state = Collector(st.session, k.servo_state)
        commands = Collector(st.session, k.servo_command)
        try:
            start_run(st.session, st.keys, status, ahead=1.0, host=st.host)
            st.child("follower").send_signal(signal.SIGKILL)
            wait_for(lambda: st.child("follower").poll() is not None, 5, "follower gone")
            t_last = commands.snapshot()[-1][0]
            dt_cmd = _first_zero_after(joints, t_last)
            dt_meas = _measured_stop_after(state, t_last)
            wd = wait_for(
                lambda: any(decode(d, ServoState).watchdog for _, d in state.snapshot()[-5:]),
                2,
                "servo/state reporting the watchdog",
            )
            assert wd
            print(
                f"follower killed: the servo watchdog commanded zero {1e3 * dt_cmd:.1f} ms after "
                f"the last command (deadline {1e3 * WATCHDOG_DEADLINE:.0f} ms), measured speed "
                f"< 5 mm/s after {1e3 * dt_meas:.1f} ms"
            )
            assert 0.095 <= dt_cmd <= MARGIN * WATCHDOG_DEADLINE
            assert st.alive("servo_driver") and st.alive("sim")
            _restarted_and_a_new_run_succeeds(st, status, "follower")
        finally:
            for c in (status, joints, state, commands):
                c.close()
