"""kill -9 of each service during a run, and the router's death (issue 6, "Faults end in a
stopped robot, and the system recovers"), in the simulated world on the flat map.

Per service, what the robot does, then the service restarted (seen again by liveliness)
and a new run that succeeds:

- servo driver: nothing commands the motors; the simulated motors' own watchdog (as the
  XM430s' Bus Watchdog) stops the tracks, and in the wire-level world (the production
  Dynamixel driver on an emulated XM430 bus) the servos' own Bus Watchdog does; the follower
  stops (servo_stale);
- mapper and planner: the run in progress goes on to ``done`` on the plan it holds; while
  they are gone a plan query gets no answer and an execute that needs a plan is refused;
- sim: the world is gone; the follower stops on its stale inputs and the servo driver
  reports the lost motors in ``servo/state.error``;
- router: every link is gone; the follower stops (no pose), the motors stop themselves
  (no command); the services reconnect by themselves when it is back, and nothing moves
  until the next execute.

(The follower's and the tracker bridge's deaths are in test_system_faults.) The robot's stop
is measured on its tracked pose: the first moment after the kill from which it moves less
than 5 mm/s; deadlines are asserted with a 2x margin and printed (``-s``).
"""

from __future__ import annotations

import signal
import time

import pytest

from shared.codec import decode, encode
from shared.demo import free_port, wire_env
from shared.messages import (
    ErrorReply,
    ExecuteRequest,
    PlanRequest,
    Pose,
    ServoState,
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

MARGIN = 2.0
STOP_DEADLINE = 0.150  # s: a robot stopped within 150 ms of losing what drives it
SPEED_EPS = 0.005  # m/s: "not moving"
# (the follower's pose_timeout is the harness's CI margin, CI_POSE_TIMEOUT)
SECTIONS = {
    "mapper": {"map": "flat"},
    "sim": {"map": "flat"},
    "follower": {"plan_timeout": 3.0},
}


def _stop_time(poses: Collector, t_event: float, window: float = 0.05) -> float:
    """s after ``t_event`` from which the tracked position moves less than SPEED_EPS."""

    def find() -> float | None:
        items = [(t, decode(d, Pose).position) for t, d in poses.snapshot() if t >= t_event]
        for i, (t, p) in enumerate(items):
            later = [q for u, q in items[i:] if u <= t + window]
            if items[-1][0] < t + window:
                return None  # not enough samples after t yet
            span = max(abs(q[0] - p[0]) + abs(q[1] - p[1]) for q in later)
            if span < SPEED_EPS * window:
                return t - t_event
        return None

    return float(wait_for(find, 10, "the robot to stop"))


def _new_run_succeeds(st: Stack, status: Collector, since: float = 0.0) -> None:
    run_id = start_run(st.session, st.keys, status, ahead=0.2, since=since, host=st.host)
    run_end(status, run_id, 60)
    assert_run_done(st, status.snapshot(), run_id)


@pytest.mark.parametrize("wire", [False, True], ids=["sim-motors", "wire-bus-watchdog"])
@rerun_if_host_froze
def test_servo_driver_killed_the_motors_stop_themselves(wire: bool) -> None:
    env = wire_env(free_port()) if wire else None
    with stack(env=env, sections=SECTIONS) as st:
        assert st.cfg.sim.wire is wire
        status = Collector(st.session, st.keys.follower_status)
        poses = Collector(st.session, st.keys.tracker_pose)
        try:
            run_id = start_run(st.session, st.keys, status, ahead=0.5, host=st.host)
            st.child("servo_driver").send_signal(signal.SIGKILL)
            t_kill = time.monotonic()
            dt = _stop_time(poses, t_kill)
            s = run_end(status, run_id, 5)
            what = "the servos' Bus Watchdog" if wire else "the simulated motors' watchdog"
            ms = 1e3 * dt
            print(f"servo driver killed: {what} stopped the robot {ms:.0f} ms later ({s.reason})")
            assert s.state == "stopped" and s.reason and s.reason.startswith("servo_stale"), s
            assert dt <= MARGIN * STOP_DEADLINE, dt
            st.launcher.restart("servo_driver")
            assert st.alive("servo_driver")
            _new_run_succeeds(st, status)
        finally:
            status.close()
            poses.close()


@rerun_if_host_froze
def test_mapper_and_planner_killed_the_run_goes_on_and_new_plans_wait_for_them() -> None:
    with stack(sections=SECTIONS) as st:
        status = Collector(st.session, st.keys.follower_status)
        try:
            run_id = start_run(st.session, st.keys, status, ahead=0.4, host=st.host)
            for name in ("planner", "mapper"):
                st.child(name).send_signal(signal.SIGKILL)
            # the run in progress goes on to its end on the plan it holds
            s = run_end(status, run_id, 60)
            assert_run_done(st, status.snapshot(), run_id)
            # meanwhile a plan query has nobody to answer it, and an execute that needs a plan
            # (or the live map) is refused with a reason
            pos = s.position
            assert pos is not None
            req = PlanRequest(start=(pos[0], pos[1]), goal=(pos[0] + 0.2, pos[1]))
            assert list(st.session.get(st.keys.plan, payload=encode(req), timeout=2.0)) == []
            replies = list(
                st.session.get(
                    st.keys.follower_execute,
                    payload=encode(ExecuteRequest(request=req)),
                    timeout=20.0,
                )
            )
            assert len(replies) == 1 and replies[0].err is not None
            err = decode(replies[0].err.payload.to_bytes(), ErrorReply)
            print(f"execute while the planner is gone: {err.error}: {err.message}")
            assert err.error in ("planner", "precondition"), err
            for name in ("mapper", "planner"):
                st.launcher.restart(name)
                assert st.alive(name), name
            _new_run_succeeds(st, status)
        finally:
            status.close()


@rerun_if_host_froze
def test_sim_killed_the_services_report_their_stale_inputs() -> None:
    with stack(sections=SECTIONS) as st:
        status = Collector(st.session, st.keys.follower_status)
        state = Collector(st.session, st.keys.servo_state)
        try:
            run_id = start_run(st.session, st.keys, status, ahead=0.5, host=st.host)
            st.child("sim").send_signal(signal.SIGKILL)
            t_kill = time.monotonic()
            s = run_end(status, run_id, 5)
            assert s.state == "stopped" and s.reason, s
            assert s.reason.startswith(("pose_stale", "servo_stale")), s

            def motors_lost() -> ServoState | None:
                for t, d in state.snapshot():
                    m = decode(d, ServoState)
                    if t > t_kill and m.error:
                        return m
                return None

            m = wait_for(motors_lost, 5, "servo/state reporting the lost motors")
            print(f"sim killed: follower {s.reason}; servo driver: {m.error}")
            for name in ("mapper", "planner", "tracker_bridge", "servo_driver", "follower"):
                assert st.alive(name), name
            assert [n for n, _ in st.launcher.dead()] == ["sim"]
            st.launcher.restart("sim")
            assert st.alive("sim")
            _new_run_succeeds(st, status, since=time.monotonic() + 0.1)
        finally:
            status.close()
            state.close()


@rerun_if_host_froze
def test_router_killed_the_robot_stops_and_the_services_reconnect() -> None:
    with stack(sections=SECTIONS) as st:
        status = Collector(st.session, st.keys.follower_status)
        poses = Collector(st.session, st.keys.tracker_pose)
        try:
            run_id = start_run(st.session, st.keys, status, ahead=0.5, host=st.host)
            last = decode(poses.snapshot()[-1][1], Pose).position
            st.child("router").send_signal(signal.SIGKILL)
            t_kill = time.monotonic()
            time.sleep(1.0)
            st.launcher.restart("router")
            t_back = time.monotonic()
            for name in ("sim", "mapper", "planner", "tracker_bridge", "servo_driver", "follower"):
                wait_for(lambda n=name: st.alive(n), 20, f"{name} back by liveliness")
            t_all = time.monotonic() - t_kill
            # poses flow again; the robot stopped near where the router died and stays there
            wait_for(lambda: poses.snapshot()[-1][0] > t_back, 10, "poses after the restart")
            now = decode(poses.snapshot()[-1][1], Pose).position
            moved = abs(now[0] - last[0]) + abs(now[1] - last[1])
            s = run_end(status, run_id, 10)
            print(
                f"router killed for {t_back - t_kill:.1f} s: the robot moved {1e3 * moved:.1f} mm "
                f"after it ({s.reason}); every service seen again {t_all:.1f} s after the kill"
            )
            assert s.state == "stopped" and s.reason, s
            # at 5 cm/s, a stop within 2 x 150 ms is at most 15 mm (plus the last pose's age)
            assert moved <= 0.05 * MARGIN * STOP_DEADLINE + 0.005, moved
            time.sleep(0.5)
            still = decode(poses.snapshot()[-1][1], Pose).position
            assert abs(still[0] - now[0]) < 0.001, "moved after the router came back"
            _new_run_succeeds(st, status)
        finally:
            status.close()
            poses.close()
