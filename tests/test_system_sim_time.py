"""The whole stack on the simulated world's clock (``[time] source = "sim"``, METHOD section 8).

Every timer of every service then runs on ``sim/clock``:

- the whole world stalls (SIGSTOP of the sim for 0.3 s, as a host freeze does): its clock
  stalls with it, so the follower's 50 ms pose timer does not fire and the run ends ``done``
  (on the monotonic clock the same stall stops the robot, ``test_system_faults``);
- the tracker bridge stalls while the world goes on: the follower's pose timer fires on the
  world's time, and the robot stops (``pose_stale``);
- the world at twice real time: the run takes about half its simulated time in wall time.
"""

from __future__ import annotations

import signal
import time

import pytest

from shared.codec import decode
from shared.messages import SimClockTick
from tests.system_harness import (
    Collector,
    assert_run_done,
    rerun_if_host_froze,
    run_end,
    stack,
    start_run,
)

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.xdist_group("realtime")]

STALL = 0.3  # s of wall time a process is stopped for
SIM_TIME = {"time": {"source": "sim"}}
FLAT = {"mapper": {"map": "flat"}, "sim": {"map": "flat"}}
# METHOD's own 50 ms pose timer: on the simulated clock no CI margin is needed for it
METHOD_POSE_TIMEOUT = {"follower": {"pose_timeout": 0.05, "plan_timeout": 30.0}}


def _sections(speed: float = 1.0) -> dict[str, dict[str, object]]:
    return {**FLAT, **METHOD_POSE_TIMEOUT, "time": {"source": "sim", "speed": speed}}


def _clock_span(ticks: Collector, t0: float, t1: float) -> tuple[float, float]:
    """(simulated s, wall s) between the first and the last sim/clock tick received within
    [t0, t1] (monotonic)."""
    inside = [(t, decode(d, SimClockTick).time) for t, d in ticks.snapshot() if t0 <= t <= t1]
    assert len(inside) >= 2, "no sim/clock ticks in the interval"
    (wa, sa), (wb, sb) = inside[0], inside[-1]
    return sb - sa, wb - wa


@rerun_if_host_froze
def test_a_stall_of_the_whole_world_stalls_its_clock_and_the_run_goes_on() -> None:
    with stack(sections=_sections()) as st:
        assert st.cfg.time.source == "sim"
        status = Collector(st.session, st.keys.follower_status)
        ticks = Collector(st.session, st.keys.sim_clock)
        try:
            run_id = start_run(st.session, st.keys, status, ahead=0.5, host=st.host)
            sim = st.child("sim")
            t_stop = time.monotonic()
            sim.send_signal(signal.SIGSTOP)
            try:
                time.sleep(STALL)
            finally:
                sim.send_signal(signal.SIGCONT)
            t_cont = time.monotonic()
            s = run_end(status, run_id, 60)
            assert_run_done(st, status.snapshot(), run_id)
            # the world's clock stood still while the world did: no tick between
            stalled = [t for t, _ in ticks.snapshot() if t_stop + 0.02 < t < t_cont - 0.02]
            sim_s, wall_s = _clock_span(ticks, t_stop - 0.5, t_cont + 0.5)
            print(f"world stopped {STALL:.1f} s: {sim_s:.2f} s of sim time in {wall_s:.2f} s")
            assert not stalled, f"{len(stalled)} ticks while the world was stopped"
            assert wall_s - sim_s >= 0.8 * STALL, (sim_s, wall_s)
            assert s.state == "done"
        finally:
            status.close()
            ticks.close()


@rerun_if_host_froze
def test_on_the_world_clock_a_stalled_tracker_bridge_still_stops_the_robot() -> None:
    with stack(sections=_sections()) as st:
        status = Collector(st.session, st.keys.follower_status)
        try:
            run_id = start_run(st.session, st.keys, status, ahead=0.5, host=st.host)
            bridge = st.child("tracker_bridge")
            bridge.send_signal(signal.SIGSTOP)
            try:
                s = run_end(status, run_id, 5)
            finally:
                bridge.send_signal(signal.SIGCONT)
            assert s.state == "stopped" and s.reason is not None, s
            assert s.reason.startswith("pose_stale"), s.reason
        finally:
            status.close()


@rerun_if_host_froze
def test_the_world_at_twice_real_time() -> None:
    speed = 2.0
    with stack(sections=_sections(speed)) as st:
        status = Collector(st.session, st.keys.follower_status)
        ticks = Collector(st.session, st.keys.sim_clock)
        try:
            run_id = start_run(st.session, st.keys, status, ahead=0.4, host=st.host)
            t0 = time.monotonic()
            run_end(status, run_id, 60)
            assert_run_done(st, status.snapshot(), run_id)
            sim_s, wall_s = _clock_span(ticks, t0, time.monotonic())
            ratio = sim_s / wall_s
            print(f"speed {speed:g}: {sim_s:.2f} s of sim time in {wall_s:.2f} s ({ratio:.2f}x)")
            # the world paces itself at `speed`; a loaded machine can only make it slower
            assert 0.6 * speed <= ratio <= 1.05 * speed, ratio
            last = decode(ticks.snapshot()[-1][1], SimClockTick)
            assert last.speed == speed
        finally:
            status.close()
            ticks.close()
