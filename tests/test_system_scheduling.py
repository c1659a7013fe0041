"""The stack with ``[scheduling] realtime_priority`` and ``cpu_wakeup_latency_us``: the
control path's processes run under SCHED_FIFO and hold the CPU latency request, the others
neither, and a run ends ``done``; the request goes with the services."""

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
        "scheduling": {"realtime_priority": PRIORITY, "cpu_wakeup_latency_us": WAKEUP_US},
    }
    before = cpu_latency_now()
    with stack(sections=sections) as st:
        holders = {name for name in EVERY_SERVICE if _holds_the_latency_device(st.child(name).pid)}
        assert holders == set(CONTROL_PATH), holders
        assert cpu_latency_now() == min(before, WAKEUP_US)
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
    assert cpu_latency_now() == before  # withdrawn as the services stopped


def _holds_the_latency_device(pid: int) -> bool:
    fds = f"/proc/{pid}/fd"
    return any(os.readlink(f"{fds}/{fd}") == CPU_LATENCY_DEVICE for fd in os.listdir(fds))
