"""The control path on CPUs of its own (``[scheduling] control_cpus`` / ``background_cpus``,
``shared.scheduling.pin``): no privilege needed, so these run as any user. Each pins a
child Python, never the test process."""

from __future__ import annotations

import os
import subprocess
import sys
from typing import Any

import pytest

from shared.deployment import DeploymentError, load_deployment
from shared.scheduling import SchedulingError, pin

CPUS = sorted(os.sched_getaffinity(0))
CONTROL, BACKGROUND = CPUS[-1], CPUS[0]  # the same CPU on a one-CPU machine
NOT_A_CPU = 4095  # no machine here has it


def _in_child(code: str, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": os.getcwd(), **env},
    )


def test_pinned_threads_inherit_and_background_threads_move() -> None:
    code = f"""
import os, subprocess, sys, threading
from shared.scheduling import background_cpus, pin, to_background
pin([{CONTROL}], [{BACKGROUND}])
seen = {{}}
def worker():
    seen["inherited"] = sorted(os.sched_getaffinity(0))
    to_background()
    seen["background"] = sorted(os.sched_getaffinity(0))
t = threading.Thread(target=worker); t.start(); t.join()
child = subprocess.run([sys.executable, "-c", "import os; print(sorted(os.sched_getaffinity(0)))"],
                       capture_output=True, text=True).stdout.strip()
print(seen["inherited"], seen["background"], sorted(os.sched_getaffinity(0)), child,
      sorted(background_cpus()))
"""
    r = _in_child(code)
    assert r.returncode == 0, r.stderr
    c, b = f"[{CONTROL}]", f"[{BACKGROUND}]"
    # a thread started later inherits the control CPUs and moves; the main thread stays;
    # a process started later inherits them too
    assert r.stdout.split() == [c, b, c, c, b], r.stdout


def test_a_cpu_this_process_may_not_use_is_refused_and_nothing_changes() -> None:
    before = os.sched_getaffinity(0)
    with pytest.raises(SchedulingError, match=f"background_cpus .*CPU {NOT_A_CPU} is not one"):
        pin([CONTROL], [NOT_A_CPU])
    with pytest.raises(SchedulingError, match=f"control_cpus .*CPU {NOT_A_CPU}"):
        pin([NOT_A_CPU], [BACKGROUND])
    assert os.sched_getaffinity(0) == before


def test_the_cpu_settings_are_validated() -> None:
    cfg = load_deployment(
        None, overrides={"scheduling.control_cpus": [1], "scheduling.background_cpus": [0]}
    )
    assert cfg.scheduling.control_cpus == (1,) and cfg.scheduling.background_cpus == (0,)
    assert load_deployment(None).scheduling.control_cpus == ()  # by default: any CPU
    for bad in ([-1], [0, 0]):
        with pytest.raises(DeploymentError, match="distinct numbers"):
            load_deployment(
                None,
                overrides={"scheduling.background_cpus": bad, "scheduling.control_cpus": [5]},
            )
    with pytest.raises(DeploymentError, match="go together"):
        load_deployment(None, overrides={"scheduling.control_cpus": [1]})
    with pytest.raises(DeploymentError, match="go together"):
        load_deployment(None, overrides={"scheduling.background_cpus": [0]})
    with pytest.raises(DeploymentError, match="share CPU 1"):
        load_deployment(
            None,
            overrides={"scheduling.control_cpus": [1], "scheduling.background_cpus": [0, 1]},
        )


def test_a_service_refuses_a_cpu_it_may_not_use() -> None:
    """Exit 2 (configuration), saying which CPU, before it opens a session (no router)."""
    code = """
import sys
from services.tracker_bridge.main import main
sys.exit(main(["--connect", "tcp/127.0.0.1:9"]))
"""
    r = _in_child(
        code,
        FLIPPER_SCHEDULING__CONTROL_CPUS=f"[{NOT_A_CPU}]",
        FLIPPER_SCHEDULING__BACKGROUND_CPUS=f"[{BACKGROUND}]",
    )
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert f"control_cpus [{NOT_A_CPU}]: CPU {NOT_A_CPU} is not one" in r.stderr


def _affinities(pid: int) -> dict[int, frozenset[int]]:
    """Each thread of process ``pid``: its CPUs."""
    return {
        int(tid): frozenset(os.sched_getaffinity(int(tid)))
        for tid in os.listdir(f"/proc/{pid}/task")
    }


def _children(pid: int) -> list[int]:
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(c) for c in f.read().split()]


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.xdist_group("realtime")
@pytest.mark.skipif(len(CPUS) < 2, reason="needs two CPUs to tell control from background")
def test_the_control_path_runs_on_its_own_cpus() -> None:
    from tests.system_harness import rerun_if_host_froze, short_run_done, stack, wait_for

    control, background = frozenset([CONTROL]), frozenset([BACKGROUND])
    sections = {
        "mapper": {"map": "flat"},
        "sim": {"map": "flat"},
        "scheduling": {"control_cpus": [CONTROL], "background_cpus": [BACKGROUND]},
    }

    def placed(st: Any) -> bool:
        """Every thread where it belongs (background threads move once they start)."""
        for name in ("mapper", "planner"):  # every thread on the background CPUs
            if set(_affinities(st.child(name).pid).values()) != {background}:
                return False
        for name in ("router", "tracker_bridge", "servo_driver"):
            pid = st.child(name).pid
            if _affinities(pid)[pid] != control:
                return False
        # the follower's loop (its main thread) on the control CPUs; its query workers and
        # map watch apart
        pid = st.child("follower").pid
        got = _affinities(pid)
        if got[pid] != control or set(got.values()) != {control, background}:
            return False
        # the world is stepped by the sim's main thread; its clock and Zenoh's threads stay
        pid = st.child("sim").pid
        got = _affinities(pid)
        if got[pid] != background or set(got.values()) != {control, background}:
            return False
        # the world's physics process (and multiprocessing's resource tracker): every thread
        world = _children(pid)
        return bool(world) and all(set(_affinities(c).values()) == {background} for c in world)

    @rerun_if_host_froze
    def run() -> None:
        with stack(sections=sections) as st:
            wait_for(lambda: placed(st), 10, "every thread on its CPUs")
            short_run_done(st)

    run()


def test_a_process_spawned_as_background_work_starts_there_and_the_thread_comes_back() -> None:
    code = f"""
import os, subprocess, sys
from shared.scheduling import pin, spawning_background
pin([{CONTROL}], [{BACKGROUND}])
probe = "import os; print(sorted(os.sched_getaffinity(0)))"
with spawning_background():
    child = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
print(child.stdout.strip(), sorted(os.sched_getaffinity(0)))
"""
    r = _in_child(code)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [f"[{BACKGROUND}]", f"[{CONTROL}]"], r.stdout
