"""The clocks timers run on (``shared.clock``): the simulated world's time and the waits on it."""

from __future__ import annotations

import logging
import math
import threading
import time
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from shared.clock import MONOTONIC, SIM_POLL, ManualClock, SimClock
from shared.codec import encode
from shared.deployment import DeploymentError, load_deployment
from shared.messages import SimClockTick
from shared.service import LatestValue, SampleQueue

WAKE = 0.05  # s: a wake-up's own lateness on a loaded VM (not a missed tick)


def _sample(data: bytes) -> SimpleNamespace:
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: data))


def _tick(t: float) -> SimpleNamespace:
    return _sample(encode(SimClockTick(time=t, speed=1.0)))


def test_sim_clock_follows_its_ticks_and_counts_what_it_rejects() -> None:
    clock = SimClock()
    assert math.isnan(clock.now())
    assert not clock.wait_started(0.05)
    for t in (0.01, 0.02, 0.03):
        clock.callback(_tick(t))
    assert clock.now() == 0.03 and clock.ticks == 3
    clock.callback(_sample(b"\x00 not msgpack"))
    clock.callback(
        _sample(encode(SimClockTick(time=5.0, speed=1.0)).replace(b"sim_clock", b"sim_clack"))
    )
    assert clock.rejected == 2 and clock.now() == 0.03
    assert clock.wait_started(0.0)
    # the world restarted: its time starts again, and the restart is counted
    clock.callback(_tick(0.01))
    assert clock.now() == 0.01 and clock.restarts == 1


def test_sim_clock_wait_started_wakes_on_the_first_tick() -> None:
    clock = SimClock()
    threading.Timer(0.05, clock.callback, args=(_tick(0.01),)).start()
    t0 = time.monotonic()
    assert clock.wait_started(5.0)
    assert time.monotonic() - t0 < 2.0
    stop = threading.Event()
    stop.set()
    assert not SimClock().wait_started(5.0, stop)


def test_wall_timeouts() -> None:
    assert MONOTONIC.wall_timeout(0.3) == 0.3 and MONOTONIC.wall_timeout(-1.0) == 0.0
    for clock in (ManualClock(), SimClock()):
        assert clock.wall_timeout(0.3) == SIM_POLL
        assert clock.wall_timeout(SIM_POLL / 2) == SIM_POLL / 2
        assert clock.wall_timeout(-1.0) == 0.0


def test_a_wait_on_a_stopped_clock_does_not_time_out() -> None:
    """LatestValue.wait_newer on a simulated clock: wall time passing does not end the wait;
    the clock passing the timeout does; a new value ends it at once. Arrival times are the
    clock's."""
    clock = ManualClock(10.0)
    values = LatestValue(clock)
    result: list[object] = []

    def waiter() -> None:
        result.append(values.wait_newer(0, timeout=0.05))

    th = threading.Thread(target=waiter)
    th.start()
    time.sleep(0.3)  # six timeouts of wall time: the clock has not moved
    assert th.is_alive() and not result
    clock.set(10.049)
    time.sleep(0.05)
    assert th.is_alive()
    clock.set(10.051)
    th.join(2.0)
    assert result == [None]

    th = threading.Thread(target=waiter)
    th.start()
    time.sleep(0.05)
    clock.set(10.5)  # the new wait began at 10.051 or later: 0.05 s from then has passed
    th.join(2.0)
    assert result[-1] is None

    clock.set(11.0)
    th = threading.Thread(target=waiter)
    th.start()
    time.sleep(0.05)
    values.callback(_sample(b"x"))
    th.join(2.0)
    got = result[-1]
    assert got is not None and got.payload == b"x" and got.t == 11.0  # type: ignore[attr-defined]


def test_sample_queue_on_a_manual_clock() -> None:
    clock = ManualClock(3.0)
    q = SampleQueue(4, clock)
    q.callback(_sample(b"a"))
    item = q.get(0.0)
    assert item is not None and item.t == 3.0
    t0 = time.monotonic()
    done: list[object] = []
    th = threading.Thread(target=lambda: done.append(q.get(0.01)))
    th.start()
    time.sleep(0.1)
    assert th.is_alive()
    clock.set(3.02)
    th.join(2.0)
    assert done == [None] and time.monotonic() - t0 < 2.0


@pytest.mark.parametrize(
    "overrides, words",
    [
        ({"time.speed": 2.0}, 'time.speed 2 needs time.source = "sim"'),
        ({"time.source": "sim", "sim.wire": True}, "sim.wire"),
        ({"time.source": "sim", "servo_driver.backend": "dynamixel"}, "real servos"),
        ({"time.source": "sim", "tracker_bridge.source": "natnet"}, "tracker_bridge.source"),
        ({"time.source": "sim", "time.speed": 0.0}, "time.speed"),
        ({"time.source": "sim", "time.speed": 100.0}, "time.speed"),
        ({"time.source": "wall"}, "time.source"),
    ],
)
def test_sim_time_is_refused_outside_the_simulation(overrides: dict, words: str) -> None:
    with pytest.raises(DeploymentError, match=words.replace("(", r"\(").replace(")", r"\)")):
        load_deployment(None, overrides=overrides)


def test_sim_time_settings_load() -> None:
    cfg = load_deployment(None, overrides={"time.source": "sim", "time.speed": 3.0})
    assert cfg.time.source == "sim" and cfg.time.speed == 3.0
    assert load_deployment(None).time.source == "monotonic"


def _command(stamp: float | None) -> SimpleNamespace:
    from shared.messages import SimJointsCommand

    msg = SimJointsCommand(
        track_left=0.1,
        track_right=0.1,
        alpha_l=0.0,
        alpha_r=0.0,
        beta_l=0.0,
        beta_r=0.0,
        pose_source_stamp=stamp,
    )
    return _sample(encode(msg))


def test_the_world_waits_for_the_answer_to_its_last_frame() -> None:
    """``[time] lockstep``: ZenohMotors.wait_answer returns once a command answers the frame
    (or a later one), and gives up after its wall-clock timeout; the loop counts as closed
    only while the answers are recent."""
    from services.sim.main import LOCKSTEP_WINDOW, _loop_closed
    from services.sim.motors import ZenohMotors

    clock = ManualClock(0.0)
    values = LatestValue(clock)
    motors = ZenohMotors(values, watchdog=0.1)
    assert motors.answered() is None and not _loop_closed(motors, 1.0)
    values.callback(_command(None))  # a command that answers no pose (the driver's own tick)
    t0 = time.monotonic()
    assert not motors.wait_answer(1.0, 0.05)
    assert 0.04 <= time.monotonic() - t0 < 1.0
    values.callback(_command(0.99))
    assert motors.answered() == 0.99 and _loop_closed(motors, 1.0)
    assert not _loop_closed(motors, 0.99 + LOCKSTEP_WINDOW + 0.01)
    threading.Timer(0.05, values.callback, args=(_command(1.0),)).start()
    t0 = time.monotonic()
    assert motors.wait_answer(1.0, 5.0)
    assert time.monotonic() - t0 < 2.0
    assert motors.wait_answer(0.5, 0.0)  # an older frame is answered already
    # the commands still drive the motors, their age on the world's clock
    clock.set(0.05)
    cmd = motors.command(clock.now())
    assert cmd.track_left == 0.1
    clock.set(0.2)
    assert motors.command(clock.now()).track_left == 0.0  # the world's own watchdog


def test_the_pacer_ticks_on_its_period_and_does_not_make_up_for_late_ticks() -> None:
    from services.sim.main import Pacer

    stop = threading.Event()
    pacer = Pacer(0.01)
    t0 = time.monotonic()
    lates = [pacer.next(stop) for _ in range(5)]
    took = time.monotonic() - t0
    assert pacer.k == 5 and 0.045 <= took < 0.5, took
    time.sleep(0.05)  # five ticks missed
    late = pacer.next(stop)
    assert late is not None and late >= 0.035
    pacer.rebase()
    t1 = time.monotonic()
    assert pacer.next(stop) < WAKE and time.monotonic() - t1 >= 0.009
    pacer.set_period(0.001)
    t2 = time.monotonic()
    for _ in range(10):
        pacer.next(stop)
    assert time.monotonic() - t2 < 0.2 and pacer.k == 17
    time.sleep(0.05)  # waited elsewhere (the lockstep's answer): due now, not late
    pacer.due_by_now()
    late = pacer.next(stop)
    assert late is not None and late < 0.005  # not the 50 ms it waited
    pacer.set_period(0.2)
    pacer.due_by_now()  # the next tick still a period away: it stays so
    t3 = time.monotonic()
    assert pacer.next(stop) < WAKE and time.monotonic() - t3 >= 0.15
    stop.set()
    pacer.set_period(10.0)
    assert pacer.next(stop) is None
    assert all(x is not None and x >= 0 for x in lates)


def test_the_pacer_wakes_a_lead_before_the_tick_and_waits_for_it() -> None:
    from services.sim.main import Pacer

    stop = threading.Event()
    pacer = Pacer(0.2)
    t0 = time.monotonic()
    assert pacer.next(stop, lead=0.1) == 0.0  # within the lead: the tick is not late
    woke = time.monotonic()
    assert woke < pacer.due() and woke - t0 >= 0.099  # 100 ms in, before the 200 ms tick
    assert pacer.wait_due(stop) and time.monotonic() >= pacer.due()
    late = pacer.next(stop, lead=0.0)  # tick 2: its own wake-up's lateness, no more
    assert late is not None and late < WAKE and time.monotonic() >= pacer.due()
    stop.set()
    assert pacer.next(stop, lead=0.01) is None
    assert pacer.wait_due(stop) is False  # tick 3 not due yet, and stopped


@pytest.mark.parametrize("seed", range(4))
def test_the_pacer_gives_the_first_phase_point_after_a_time(seed: int) -> None:
    """``Pacer.after`` against a walk over the schedule's points t0 + (j + phase) period."""
    from services.sim.main import Pacer

    rng = np.random.default_rng(seed)
    pacer = Pacer(float(rng.uniform(0.001, 0.1)))
    pacer.k = int(rng.integers(0, 50))
    if seed % 2:
        pacer.rebase()
    t0, period = pacer._t0, pacer.period
    for _ in range(200):
        phase = float(rng.uniform(0.0, 1.0))
        t = t0 + float(rng.uniform(-5.0, 60.0)) * period
        if rng.random() < 0.2:  # on a phase point itself: the next one
            t = t0 + (int(rng.integers(-5, 60)) + phase) * period
        j = -10
        while t0 + (j + phase) * period <= t:
            j += 1
        got = pacer.after(t, phase)
        assert got > t and got == pytest.approx(t0 + (j + phase) * period, abs=1e-9)


def test_the_world_steps_between_the_clock_s_ticks() -> None:
    """``_step_world`` steps once a period of the clock's schedule, ``WORLD_PHASE`` of a
    period after its ticks (away from the frames' traffic), by the real time elapsed."""
    from services.sim.main import MAX_STEP, WORLD_PHASE

    dt = 0.04
    ticks, nows, steps = _step_the_fake_world(dt, 12)
    phase = ((nows - ticks._t0) / dt) % 1.0
    assert np.median(phase) == pytest.approx(WORLD_PHASE, abs=0.1), phase
    assert np.median(np.diff(nows)) == pytest.approx(dt, rel=0.1)
    # each step integrates the time since the last one (the first: since the loop began)
    assert np.array_equal(steps[1:], np.minimum(np.diff(nows), MAX_STEP))


def _step_the_fake_world(
    dt: float, n: int, slow: dict[int, float] | None = None
) -> tuple[Any, np.ndarray, np.ndarray]:
    """``_step_world`` on a fake world for ``n`` steps of the clock's schedule of period
    ``dt``; step i takes ``slow[i]`` s. Returns the schedule, the times the loop stepped at
    (n,) and the world time of each step (n,)."""
    from services.sim.main import Pacer, _step_world
    from services.sim.motors import MotorCommand

    ticks = Pacer(dt)
    nows: list[float] = []
    steps: list[float] = []
    stop = threading.Event()

    class FakeWorld:
        flippers = np.zeros(4)

        def step(self, step: float, *_: object) -> None:
            steps.append(step)
            time.sleep((slow or {}).get(len(steps) - 1, 0.0))
            if len(steps) >= n:
                stop.set()

        def joint_state(self) -> SimpleNamespace:
            return SimpleNamespace(track_speeds=np.zeros(2), flippers=np.zeros(4))

    def command(now: float) -> MotorCommand:
        nows.append(now)
        return MotorCommand(0.0, 0.0, None)

    motors = SimpleNamespace(command=command, report=lambda *a: None)
    state = SimpleNamespace(update=lambda *a: None)
    ctx = SimpleNamespace(stop=stop, log=logging.getLogger("test.sim.world"))
    _step_world(ctx, state, FakeWorld(), motors, ticks)  # type: ignore[arg-type]
    return ticks, np.array(nows), np.array(steps)


def test_a_step_just_late_for_the_next_one_runs_it_at_once() -> None:
    """A step that ends a little past the next one's time (at most ``STEP_CATCH_UP`` of a
    period) is followed at once; one that ends later waits for the phase again."""
    from services.sim.main import STEP_CATCH_UP, WORLD_PHASE

    dt = 0.05
    # step 2 ends 0.1 period past step 3's time; step 5 ends 0.6 period past step 6's
    ticks, nows, _ = _step_the_fake_world(dt, 9, {2: 1.1 * dt, 5: 1.6 * dt})
    assert STEP_CATCH_UP > 0.15
    assert nows[3] - nows[2] < 1.1 * dt + 0.15 * dt  # at once, not at the phase 0.9 dt on
    gap = (nows[6] - nows[5]) / dt  # skipped to the phase point after the step's end
    assert 1.6 < gap < 2.1, gap
    phase = ((nows[6:] - ticks._t0) / dt) % 1.0
    assert np.allclose(phase, WORLD_PHASE, atol=0.1), phase
