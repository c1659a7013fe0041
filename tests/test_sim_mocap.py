"""The simulated motion capture: latency delays frames exactly, noise has the asked spread."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from services.sim.main import Mocap
from shared.pose import matrix_from_quaternion


def test_latency_delays_each_frame() -> None:
    m = Mocap(0.0, 0.0, latency=0.03, seed=1)
    q = np.array([0.0, 0.0, 0.0, 1.0])
    out = []
    for k in range(10):
        now = 0.01 * k
        m.observe(now, now, np.array([now, 0.0, 0.0]), q, True)
        out += [(now, p) for p in m.due(now)]
    # frame k (stamped 0.01 k) is published at 0.01 k + 0.03
    assert [round(p.source_stamp, 6) for _, p in out] == [round(0.01 * k, 6) for k in range(7)]
    assert all(abs(t - p.source_stamp - 0.03) < 1e-9 for t, p in out)


def test_noise_spread_and_unit_quaternions() -> None:
    m = Mocap(0.002, 0.01, latency=0.0, seed=2)
    q = np.array([0.0, 0.0, 0.0, 1.0])
    pos, ang = [], []
    for k in range(4000):
        m.observe(k, k, np.zeros(3), q, True)
        p = m.due(k)[0]
        pos.append(p.position)
        r = matrix_from_quaternion(p.orientation)
        ang.append(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
        assert abs(np.linalg.norm(p.orientation) - 1) < 1e-9
    pos_a = np.array(pos)
    assert np.allclose(pos_a.std(axis=0), 0.002, rtol=0.1)
    assert abs(pos_a.mean()) < 2e-4
    # the rotation angle of 3 axes of N(0, s^2) noise has rms s * sqrt(3)
    assert abs(np.sqrt(np.mean(np.square(ang))) - np.sqrt(3) * 0.01) < 0.1 * np.sqrt(3) * 0.01


def test_no_noise_is_exact() -> None:
    m = Mocap(0.0, 0.0, 0.0, seed=3)
    q = np.array([0.1, -0.2, 0.3, 0.9])
    q = q / np.linalg.norm(q)
    m.observe(0.0, 0.0, np.array([1.0, 2.0, 3.0]), q, False)
    p = m.due(0.0)[0]
    assert p.position == (1.0, 2.0, 3.0) and not p.valid
    assert np.allclose(p.orientation, q)


@pytest.mark.parametrize("latency_ticks", [0, 2])
def test_the_clock_sends_on_its_ticks_frames_held_back_by_whole_ticks(latency_ticks: int) -> None:
    """``_publish_on_ticks`` with fake publishers: a joint state on every tick, and the mocap
    frame of each tick sent ``latency_ticks`` ticks later; the sends keep the period."""
    import threading
    import time
    from types import SimpleNamespace

    from services.sim.main import Mocap, Pacer, _publish_on_ticks

    dt = 0.05
    sent: dict[str, list[float]] = {"mocap": [], "joints": []}

    class Pub:
        def __init__(self, name: str) -> None:
            self.name = name

        def put(self, data: bytes) -> None:
            sent[self.name].append(time.monotonic())

    state = SimpleNamespace(
        lock=threading.Lock(),
        position=np.array([0.0, 0.0, 0.1]),
        quat=np.array([0.0, 0.0, 0.0, 1.0]),
        lost=False,
        tracks=np.zeros(2),
        flippers=np.zeros(4),
        sim_time=0.0,
    )
    ctx = SimpleNamespace(stop=threading.Event(), log=logging.getLogger("test.sim.clock"))
    mocap = Mocap(0.0, 0.0, latency_ticks * dt, seed=0)
    t = threading.Thread(
        target=_publish_on_ticks,
        args=(ctx, state, mocap, Pub("mocap"), Pub("joints"), Pacer(dt)),
        daemon=True,
    )
    t.start()
    time.sleep(12.5 * dt)
    ctx.stop.set()
    t.join(2.0)
    joints, frames = sent["joints"], sent["mocap"]
    assert len(joints) >= 10
    # every tick's frame, latency_ticks ticks later, on the same ticks as the joint states
    assert len(frames) in (len(joints) - latency_ticks, len(joints) - latency_ticks + 1)
    if latency_ticks:
        assert frames[0] >= joints[latency_ticks] - 1e-3
    assert np.median(np.diff(joints)) == pytest.approx(dt, abs=0.005)
