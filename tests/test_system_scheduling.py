"""The stack with ``[scheduling] realtime_priority``: the control path's processes run under
SCHED_FIFO, the others under the normal scheduler, and a run ends ``done``; with
``cpu_wakeup_latency_us``: the control path's processes (not their children) hold the CPU
latency request while they run, the others do not, and the request goes with them."""

from __future__ import annotations

import os

import pytest

from shared.scheduling import CPU_LATENCY_DEVICE, cpu_latency_now, policy_of
from tests.system_harness import rerun_if_host_froze, short_run_done, stack

pytestmark = [
    pytest.mark.slow,
    pytest.mark.realtime,
    pytest.mark.xdist_group("realtime"),
    pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root here"),
]

PRIORITY = 10
WAKEUP_US = 20
CONTROL_PATH = ("router", "sim", "tracker_bridge", "follower", "servo_driver")
EVERY_SERVICE = (*CONTROL_PATH, "mapper", "planner")


@rerun_if_host_froze
def test_the_control_path_runs_at_real_time_priority() -> None:
    sections = {
        "mapper": {"map": "flat"},
        "sim": {"map": "flat"},
        "scheduling": {"realtime_priority": PRIORITY},
    }
    with stack(sections=sections) as st:
        for name in ("router", "mapper", "planner", "tracker_bridge", "servo_driver"):
            pid = st.child(name).pid
            policy = policy_of(pid)
            want = os.SCHED_FIFO if name in CONTROL_PATH else os.SCHED_OTHER
            assert policy == want, (name, policy)
            if name in CONTROL_PATH:
                assert os.sched_getparam(pid).sched_priority == PRIORITY
        follower = st.child("follower").pid
        assert policy_of(follower) == os.SCHED_FIFO
        # the follower's background threads (query workers, map watch) run normally
        policies = {os.sched_getscheduler(int(tid)) for tid in os.listdir(f"/proc/{follower}/task")}
        assert policies == {os.SCHED_FIFO, os.SCHED_OTHER}, policies
        short_run_done(st)


@pytest.mark.skipif(not os.path.exists(CPU_LATENCY_DEVICE), reason=f"no {CPU_LATENCY_DEVICE}")
def test_the_control_path_holds_the_cpu_wakeup_latency_while_it_runs() -> None:
    sections = {
        "mapper": {"map": "flat"},
        "sim": {"map": "flat"},
        "scheduling": {"cpu_wakeup_latency_us": WAKEUP_US},
    }
    before = cpu_latency_now()
    with stack(sections=sections) as st:
        holders = {
            name: [p for p in _tree(st.child(name).pid) if _holds_the_latency_device(p)]
            for name in EVERY_SERVICE
        }
        # each control-path service itself, none of its children (the world's physics
        # process is spawned: it must not keep the request after the service has gone)
        assert holders == {
            name: [st.child(name).pid] if name in CONTROL_PATH else [] for name in EVERY_SERVICE
        }, holders
        assert cpu_latency_now() == min(before, WAKEUP_US)
    assert cpu_latency_now() == before  # withdrawn as the services stopped


def _tree(pid: int) -> list[int]:
    """``pid`` and its descendants."""
    out = [pid]
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:  # the process ended meanwhile
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                children = [int(c) for c in f.read().split()]
        except OSError:  # the thread ended meanwhile
            continue
        for c in children:
            out.extend(_tree(c))
    return out


def _holds_the_latency_device(pid: int) -> bool:
    fds = f"/proc/{pid}/fd"
    try:
        open_fds = os.listdir(fds)
    except OSError:  # the process ended meanwhile
        return False
    for fd in open_fds:
        try:
            if os.readlink(f"{fds}/{fd}") == CPU_LATENCY_DEVICE:
                return True
        except OSError:  # closed meanwhile
            continue
    return False
