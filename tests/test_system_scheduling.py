"""The stack with ``[scheduling] realtime_priority``: the control path's processes run under
SCHED_FIFO, the others under the normal scheduler, and a run ends ``done``."""

from __future__ import annotations

import os

import pytest

from shared.scheduling import policy_of
from tests.system_harness import rerun_if_host_froze, short_run_done, stack

pytestmark = [
    pytest.mark.slow,
    pytest.mark.realtime,
    pytest.mark.xdist_group("realtime"),
    pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root here"),
]

PRIORITY = 10
CONTROL_PATH = ("router", "sim", "tracker_bridge", "follower", "servo_driver")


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
