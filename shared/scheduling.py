"""Real-time scheduling of the control path's processes (Linux ``SCHED_FIFO``).

With ``[scheduling] realtime_priority = N`` (1..99) the services named in
``realtime_services`` (by default the control path: router, tracker bridge, follower, servo
driver, and the simulated world's mocap clock) take ``SCHED_FIFO`` priority N before their
Zenoh session opens, so the session's own threads inherit it: a pose then preempts the
simulated world's physics, a planner's search or any other normal process on its way from
the tracker to the servos. Their background threads (query workers, the follower's map
watch, the simulated world's physics) go back to the normal scheduler
(:func:`to_background`), so a long plan check never holds a core at real-time priority. The
kernel's real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by default)
still leaves a looping process's core to the others now and then.

Taking the priority needs root, ``CAP_SYS_NICE`` or an ``rtprio`` limit (``ulimit -r``);
without it the service refuses to start, saying so: a robot configured for real-time
scheduling does not silently run without it.

With ``[scheduling] control_cpus`` (and ``background_cpus``) the same services run on CPUs of
their own, the rest on others (:func:`pin`, before the session opens; the threads started
later inherit it); the background threads, which call :func:`to_background` when they start,
go to the background CPUs too. Any user may do this (no privilege), and it helps on its own:
a pose then never waits for a core the world's physics, a plan or a map check holds, nor
meets a cold cache on another core. A CPU this process may not use is refused at start.

With ``[scheduling] cpu_wakeup_latency_us = N`` the same services ask the kernel, for as long
as they run, to keep every CPU's wake-up latency at most N us (its CPU latency QoS:
:func:`hold_cpu_latency`): idle CPUs then stay out of the sleep states that take longer to
leave (a laptop's deep C-states, a virtual machine's halted vCPUs), so a pose does not wait
for a sleeping core at every hop; 0 has idle CPUs poll. It costs power, and needs root or
write access to ``/dev/cpu_dma_latency``; a service that cannot have it refuses to start.
"""

from __future__ import annotations

import contextlib
import os
import stat
import struct
from collections.abc import Iterable, Iterator
from typing import BinaryIO

__all__ = [
    "CPU_LATENCY_DEVICE",
    "CPU_LATENCY_NO_LIMIT_US",
    "SchedulingError",
    "background_cpus",
    "cpu_latency_now",
    "drop_realtime",
    "hold_cpu_latency",
    "is_realtime",
    "pin",
    "policy_of",
    "spawning_background",
    "take_realtime",
    "to_background",
]

_background: frozenset[int] = frozenset()  # CPUs of to_background's threads (empty: any)
# the CPUs this process could run on before anything pinned it (a pinned thread's own
# affinity no longer shows the others)
_ALLOWED = frozenset(os.sched_getaffinity(0))


CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"  # the kernel's CPU latency QoS, for user space
CPU_LATENCY_NO_LIMIT_US = 2_000_000_000  # what the device reads with no request held


class SchedulingError(RuntimeError):
    """A scheduling setting (the real-time priority, the CPUs, the CPU wake-up latency) could
    not be had; the message says how to allow it."""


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


def _usable(what: str, cpus: Iterable[int]) -> frozenset[int]:
    """``cpus`` as a set, each one this process may run on; SchedulingError names the others."""
    want = frozenset(cpus)
    allowed = _ALLOWED
    missing = sorted(want - allowed)
    if missing:
        raise SchedulingError(
            f"[scheduling] {what} {sorted(want)}: CPU {', '.join(map(str, missing))} is not one"
            f" this process may run on ({', '.join(map(str, sorted(allowed)))})"
        )
    return want


def pin(cpus: Iterable[int], background: Iterable[int] = (), what: str = "control_cpus") -> None:
    """This process's threads (those already running too, such as a BLAS library's), and the
    threads and processes it starts later (they inherit it), to ``cpus`` (empty: unchanged;
    ``what``: the setting they come from, for errors); the
    threads that call :func:`to_background` to ``background`` (empty: unchanged). Raises
    SchedulingError, changing nothing, when a CPU is not one this process may run on."""
    global _background
    control = _usable(what, cpus)
    back = _usable("background_cpus", background)
    if control:
        for tid in os.listdir("/proc/self/task"):
            with contextlib.suppress(ProcessLookupError):  # the thread ended meanwhile
                os.sched_setaffinity(int(tid), control)
    _background = back


def background_cpus() -> frozenset[int]:
    """The CPUs :func:`to_background` moves a thread to (empty: it leaves them)."""
    return _background


@contextlib.contextmanager
def spawning_background() -> Iterator[None]:
    """While in it, the calling thread is background work (:func:`to_background`), so that a
    process it starts inherits that from its first instruction (its imports' threads too,
    such as a BLAS library's); then the thread's own policy and CPUs again."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    cpus = os.sched_getaffinity(0)
    to_background()
    try:
        yield
    finally:
        os.sched_setaffinity(0, cpus)
        if policy_of() != policy & ~os.SCHED_RESET_ON_FORK:
            os.sched_setscheduler(0, policy, param)


def to_background() -> None:
    """The calling thread to background work: the normal scheduler (:func:`drop_realtime`)
    and, when :func:`pin` set them, the background CPUs."""
    drop_realtime()
    if _background:
        os.sched_setaffinity(0, _background)


def hold_cpu_latency(
    us: int, device: str = CPU_LATENCY_DEVICE, *, require_device: bool = True
) -> BinaryIO:
    """Ask the kernel to keep every CPU's wake-up latency at most ``us`` microseconds, for as
    long as the returned file stays open: closing it, or this process ending, withdraws the
    request (the kernel's CPU latency QoS, ``Documentation/power/pm_qos_interface.rst``: the
    request is a native 32-bit integer written to ``device``; the strictest of all held
    requests applies). The file is not inherited across exec (a spawned process holds no
    request), but a plain ``fork`` shares it, and the request then lasts until both close it.
    SchedulingError, saying how to allow it, when ``device`` cannot be opened for writing or
    (``require_device``) is not a character device: an ordinary file of that name, as a
    shell's ``echo 0 > /dev/cpu_dma_latency`` leaves in a container's ``/dev``, holds
    nothing."""
    if not 0 <= us <= CPU_LATENCY_NO_LIMIT_US:
        raise ValueError(f"CPU wake-up latency must be 0..{CPU_LATENCY_NO_LIMIT_US} us, got {us}")
    cannot = f"cannot hold the CPU wake-up latency at {us} us:"
    unset = "or leave [scheduling] cpu_wakeup_latency_us unset"
    try:
        # never created (no O_CREAT): a kernel without the device gets no file of that name
        fd = _open_device(device, os.O_WRONLY | os.O_CLOEXEC)
    except PermissionError:
        raise SchedulingError(
            f"{cannot} writing {device} needs root, or a udev rule giving this user's group"
            ' write access (KERNEL=="cpu_dma_latency", GROUP="<group>", MODE="0660"); in a'
            f" container, the device passed in (docker --device {CPU_LATENCY_DEVICE}); {unset}"
        ) from None
    except FileNotFoundError:
        raise SchedulingError(
            f"{cannot} {device} does not exist (a kernel without CPU latency QoS, or a"
            f" container the device was not passed to: docker --device {CPU_LATENCY_DEVICE});"
            f" {unset}"
        ) from None
    except OSError as exc:
        raise SchedulingError(f"{cannot} opening {device}: {exc.strerror}; {unset}") from None
    f = os.fdopen(fd, "wb", buffering=0)  # held open: that is the request
    try:
        if require_device and not stat.S_ISCHR(os.fstat(fd).st_mode):
            raise SchedulingError(
                f"{cannot} {device} is not the kernel's character device (an ordinary file"
                f" of that name holds nothing); {unset}"
            )
        try:
            f.write(struct.pack("=i", us))
        except OSError as exc:
            raise SchedulingError(f"{cannot} writing {device}: {exc.strerror}; {unset}") from None
    except BaseException:
        f.close()
        raise
    return f


# how hold_cpu_latency opens the device (a test's seam: refusals without patching os itself)
_open_device = os.open


def cpu_latency_now(device: str = CPU_LATENCY_DEVICE) -> int:
    """The CPU wake-up latency the kernel holds now (us): the strictest request held, or
    :data:`CPU_LATENCY_NO_LIMIT_US` when there is none (reading needs what writing does)."""
    with open(device, "rb") as f:
        (us,) = struct.unpack("=i", f.read(4))
    return int(us)
