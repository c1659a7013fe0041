"""The host stall witness and the attribution of a run's stop to a host freeze."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from shared.demo import HOST_STALL_LOOKBACK, host_stalls_at_stop, timeout_stop
from shared.host_stalls import HostStallWatch, Stall, parse_line, stalls_overlapping


def test_parse_line() -> None:
    assert parse_line("12.5 0.031\n") == Stall(12.5, 0.031)
    assert parse_line("12.5 0.031", cpu=1) == Stall(12.5, 0.031, 1)
    for bad in ("", "1.0", "1 2 3", "a 0.1", "1.0 -0.5"):
        with pytest.raises(ValueError):
            parse_line(bad)


def test_overlapping_matches_brute_force() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        stalls = [Stall(float(a), float(d)) for a, d in rng.uniform(0, 1, (5, 2)) * [10, 0.5]]
        t0 = float(rng.uniform(0, 10))
        t1 = t0 + float(rng.uniform(0, 1))
        grid = np.linspace(t0, t1, 2001)
        want = [s for s in stalls if np.any((grid >= s.start) & (grid <= s.end))]
        got = stalls_overlapping(stalls, t0, t1)
        # the grid misses overlaps shorter than its spacing; the exact answer has them all
        assert all(s in got for s in want)
        for s in got:
            assert s.start <= t1 and s.end >= t0
    with pytest.raises(ValueError):
        stalls_overlapping([], 1.0, 0.0)


def test_watch_sees_its_witness_stopped() -> None:
    """SIGSTOP the witness on one CPU for 150 ms: it reports one stall of about that length,
    on that CPU; the others report none that long."""
    with HostStallWatch(period=0.002, threshold=0.03) as watch:
        assert watch.cpus == sorted(os.sched_getaffinity(0))
        for pid, cpu in zip(watch.pids, watch.cpus, strict=True):
            assert os.sched_getaffinity(pid) == {cpu}
        stopped_cpu, pid = watch.cpus[-1], watch.pids[-1]
        time.sleep(0.2)
        before = [s for s in watch.stalls() if s.duration > 0.1]
        t_stop = time.monotonic()
        os.kill(pid, signal.SIGSTOP)
        time.sleep(0.15)
        os.kill(pid, signal.SIGCONT)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            big = [s for s in watch.stalls() if s.duration > 0.1]
            if len(big) > len(before):
                break
            time.sleep(0.01)
    new = [s for s in big if s not in before]
    assert len(new) == 1, watch.stalls()
    assert new[0].cpu == stopped_cpu
    assert 0.14 <= new[0].duration <= 0.6
    assert new[0].start <= t_stop + 0.01 and new[0].end >= t_stop + 0.15


def test_witness_refuses_a_cpu_it_may_not_run_on() -> None:
    bad = max(os.sched_getaffinity(0)) + 1
    r = subprocess.run(
        [sys.executable, "-m", "shared.host_stalls", "--cpu", str(bad)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and f"--cpu {bad}" in r.stderr, r.stderr


def test_watch_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError):
        HostStallWatch(period=0.05, threshold=0.02)
    with pytest.raises(ValueError):
        HostStallWatch(cpus=[])


def _log(t: list[float], state: list[str], reason: list[str | None]) -> SimpleNamespace:
    return SimpleNamespace(
        status_t=np.array(t), status_state=tuple(state), status_reason=tuple(reason)
    )


def test_stop_blamed_on_host_stall_only_for_a_timeout_near_a_stall() -> None:
    t0 = 100.0
    log = _log(
        [1.0, 2.0, 3.0],
        ["following", "stopped", "stopped"],
        [None, "pose_stale: no pose for 60 ms (limit 50 ms)", "pose_stale: ..."],
    )
    near = Stall(t0 + 2.0 - 0.1, 0.06)
    far = Stall(t0 + 2.0 - HOST_STALL_LOOKBACK - 0.2, 0.06)
    assert host_stalls_at_stop(log, t0, [far, near]) == [near]
    assert host_stalls_at_stop(log, t0, [far]) == []
    corridor = _log([1.0, 2.0], ["following", "stopped"], [None, "corridor: 0.2 m off"])
    assert host_stalls_at_stop(corridor, t0, [near]) == []
    done = _log([1.0, 2.0], ["following", "done"], [None, None])
    assert host_stalls_at_stop(done, t0, [near]) == []
    # the emulated bus's server froze with the host: every servo missed its replies
    silent = "servo_error: bus: /tmp/flipper-35001-dynamixel: no servo answers"
    bus = _log([1.0, 2.0], ["following", "stopped"], [None, silent])
    assert host_stalls_at_stop(bus, t0, [far, near]) == [near]
    assert host_stalls_at_stop(bus, t0, [far]) == []
    # a servo's own fault is not a timeout, whatever the host did
    for reason in ("servo_error: alpha_l (id 6): overheating", "servo_error: bus: gone"):
        own = _log([1.0, 2.0], ["following", "stopped"], [None, reason])
        assert host_stalls_at_stop(own, t0, [near]) == []


def test_timeout_stops() -> None:
    assert timeout_stop("pose_stale: no pose for 60 ms (limit 50 ms)")
    assert timeout_stop("servo_stale: no servo state for 120 ms")
    assert timeout_stop("servo_error: bus: /dev/ttyUSB0: no servo answers")
    assert not timeout_stop("servo_error: beta_r (id 5): no reply")
    assert not timeout_stop("corridor: 0.2 m off")
    assert not timeout_stop(None) and not timeout_stop("")


def test_rerun_if_host_froze(tmp_path: Path) -> None:
    from tests.system_harness import HostFreezeError, rerun_if_host_froze

    seen: list[Path] = []

    @rerun_if_host_froze
    def once(tmp_path: Path) -> str:
        seen.append(tmp_path)
        if len(seen) == 1:
            raise HostFreezeError("froze")
        return "ok"

    with pytest.warns(UserWarning, match="froze; running it again"):
        assert once(tmp_path=tmp_path) == "ok"
    assert seen == [tmp_path, tmp_path / "rerun"] and seen[1].is_dir()

    @rerun_if_host_froze
    def always() -> None:
        raise HostFreezeError("froze")

    with pytest.warns(UserWarning), pytest.raises(pytest.fail.Exception, match="both attempts"):
        always()

    @rerun_if_host_froze
    def broken() -> None:
        raise AssertionError("a real failure")

    with pytest.raises(AssertionError, match="a real failure"):
        broken()
