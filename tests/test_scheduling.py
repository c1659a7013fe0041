"""Real-time scheduling of the control path (``shared.scheduling``, ``[scheduling]``)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from shared.deployment import DeploymentError, load_deployment
from shared.scheduling import SchedulingError, drop_realtime, is_realtime, take_realtime


def _in_child(code: str, *, without_the_right: bool = False) -> subprocess.CompletedProcess[str]:
    """Run ``code`` in a new Python; ``without_the_right``: without CAP_SYS_NICE (setpriv,
    util-linux) and with an rtprio limit of 0, as a normal user is."""
    prefix = ["setpriv", "--bounding-set=-sys_nice"] if without_the_right else []
    limit = "import resource; resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))\n"
    return subprocess.run(
        [*prefix, sys.executable, "-c", (limit if without_the_right else "") + code],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )


pytestmark = pytest.mark.skipif(
    os.geteuid() != 0, reason="SCHED_FIFO needs root here (make test runs as root)"
)


def test_take_and_drop_in_a_thread() -> None:
    """SCHED_FIFO for the calling thread and the threads it starts; a thread that drops it
    runs normally, the others keep it."""
    code = """
import os, threading
from shared.scheduling import drop_realtime, is_realtime, take_realtime
assert not is_realtime()
take_realtime(5)
seen = {}
def child():
    seen["inherited"] = is_realtime()
    drop_realtime()
    seen["dropped"] = is_realtime()
t = threading.Thread(target=child); t.start(); t.join()
import subprocess, sys
forked = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                        capture_output=True, text=True).stdout.strip()
print(seen["inherited"], seen["dropped"], is_realtime(), forked == str(os.SCHED_FIFO))
"""
    r = _in_child(code)
    assert r.returncode == 0, r.stderr
    # the thread inherits it and drops it; the process keeps it; a child process inherits it
    assert r.stdout.split() == ["True", "False", "True", "True"]


def test_refused_without_the_right_says_how_to_get_it() -> None:
    code = """
from shared.scheduling import SchedulingError, take_realtime
try:
    take_realtime(10)
except SchedulingError as exc:
    print(exc)
"""
    r = _in_child(code, without_the_right=True)
    assert r.returncode == 0, r.stderr
    assert "cannot take SCHED_FIFO priority 10" in r.stdout and "ulimit -r" in r.stdout


def test_a_service_refuses_to_start_without_its_priority() -> None:
    """A service configured for real-time scheduling that cannot have it exits 1, saying
    why, before it opens a session (no router is needed to see it)."""
    code = """
import sys
from services.tracker_bridge.main import main
sys.exit(main(["--connect", "tcp/127.0.0.1:9"]))
"""
    env_code = "import os; os.environ['FLIPPER_SCHEDULING__REALTIME_PRIORITY'] = '10'\n" + code
    r = _in_child(env_code, without_the_right=True)
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert "cannot take SCHED_FIFO priority 10" in r.stderr


def test_the_settings_are_validated() -> None:
    cfg = load_deployment(None, overrides={"scheduling.realtime_priority": 20})
    assert cfg.scheduling.realtime_priority == 20
    assert "follower" in cfg.scheduling.realtime_services
    for bad in ({"scheduling.realtime_priority": 100}, {"scheduling.realtime_priority": -1}):
        with pytest.raises(DeploymentError, match="realtime_priority"):
            load_deployment(None, overrides=bad)
    with pytest.raises(DeploymentError, match="unknown services"):
        load_deployment(None, overrides={"scheduling.realtime_services": ["folower"]})
    with pytest.raises(ValueError):
        take_realtime(0)


def test_drop_is_harmless_on_a_normal_thread() -> None:
    result: list[bool] = []

    def run() -> None:
        drop_realtime()
        result.append(is_realtime())

    t = threading.Thread(target=run)
    t.start()
    t.join()
    assert result == [False]
    assert issubclass(SchedulingError, RuntimeError)


def test_spawned_background_work_runs_normally_and_the_thread_keeps_its_priority() -> None:
    code = """
import os, subprocess, sys
from shared.scheduling import is_realtime, spawning_background, take_realtime
take_realtime(5)
with spawning_background():
    inside = is_realtime()
    child = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                           capture_output=True, text=True).stdout.strip()
print(inside, child == str(os.SCHED_OTHER), is_realtime(), os.sched_getparam(0).sched_priority)
"""
    r = _in_child(code)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", "True", "True", "5"], r.stdout
