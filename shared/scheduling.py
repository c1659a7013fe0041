"""Real-time scheduling of the control path's processes (Linux ``SCHED_FIFO``).

With ``[scheduling] realtime_priority = N`` (1..99) the services named in
``realtime_services`` (by default the control path: router, tracker bridge, follower, servo
driver, and the simulated world's mocap clock) take ``SCHED_FIFO`` priority N before their
Zenoh session opens, so the session's own threads inherit it: a pose then preempts the
simulated world's physics, a planner's search or any other normal process on its way from
the tracker to the servos. Their background threads (query workers, the follower's map
watch, the simulated world's physics) go back to the normal scheduler
(:func:`drop_realtime`), so a long plan check never holds a core at real-time priority. The
kernel's real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by default)
still leaves a looping process's core to the others now and then.

Taking the priority needs root, ``CAP_SYS_NICE`` or an ``rtprio`` limit (``ulimit -r``);
without it the service refuses to start, saying so: a robot configured for real-time
scheduling does not silently run without it.
"""

from __future__ import annotations

import os

__all__ = ["SchedulingError", "drop_realtime", "is_realtime", "policy_of", "take_realtime"]


class SchedulingError(RuntimeError):
    """The real-time priority could not be taken; the message says how to allow it."""


def take_realtime(priority: int) -> None:
    """The calling thread (and the threads and processes it starts later: they inherit it)
    to ``SCHED_FIFO`` ``priority``."""
    if not 1 <= priority <= 99:
        raise ValueError(f"SCHED_FIFO priority must be 1..99, got {priority}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise SchedulingError(
            f"cannot take SCHED_FIFO priority {priority}: it needs root, CAP_SYS_NICE or an"
            f" rtprio limit of at least {priority} (ulimit -r; limits.conf); or set"
            " [scheduling] realtime_priority = 0"
        ) from None


def policy_of(tid: int = 0) -> int:
    """The scheduling policy of thread (or process) ``tid`` (0: the calling thread), without
    the ``SCHED_RESET_ON_FORK`` flag."""
    return os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK


def is_realtime() -> bool:
    """Whether the calling thread runs under ``SCHED_FIFO``."""
    return policy_of() == os.SCHED_FIFO


def drop_realtime() -> None:
    """The calling thread back to the normal scheduler (nothing when it is not real-time)."""
    if is_realtime():
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
