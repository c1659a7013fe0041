"""How late this host wakes a thread that does nothing else: the floor under any 100 Hz loop.

A cyclictest-style measurement: one thread sleeps until deadlines ``--period`` s apart on
the monotonic clock (deadline k = t0 + k period, the sleep computed from the time left, as
the services' loops do) and records how late each wake-up is, and the period between
consecutive wake-ups. On a host where this thread's
period p99 is more than 1 ms off, no chain of processes woken at 100 Hz can keep a command
period p99 within 1 ms of 10 ms. Prints p50/p99/max (prints figures; not a test).
``benchmarks/bench_system.py`` runs it beside the system.

Usage: python benchmarks/bench_timer.py [--period 0.01] [--duration 20] [--fifo N] [--cpu N]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def measure(period: float, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """Wake-up lateness (s) and periods between wake-ups (s) of ``duration`` s of ticks."""
    n = max(2, int(duration / period))
    late = np.empty(n)
    woke = np.empty(n)
    t0 = time.clock_gettime_ns(time.CLOCK_MONOTONIC) + int(period * 1e9)
    for k in range(n):
        deadline = t0 + int(k * period * 1e9)
        now = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
        if deadline > now:
            time.sleep((deadline - now) * 1e-9)
        woke_ns = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
        late[k] = (woke_ns - deadline) * 1e-9
        woke[k] = woke_ns * 1e-9
    return late, np.diff(woke)


def report(label: str, late: np.ndarray, periods: np.ndarray, period: float) -> str:
    ms = 1e3
    dev = np.abs(periods - period)
    return (
        f"{label}: lateness p50 {ms * np.percentile(late, 50):.2f} ms, p99 "
        f"{ms * np.percentile(late, 99):.2f} ms, max {ms * late.max():.2f} ms; period p99 "
        f"{ms * np.percentile(periods, 99):.2f} ms, {100 * np.mean(dev > 1e-3):.1f} % of "
        f"periods more than 1 ms off ({late.size} ticks)"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--period", type=float, default=0.01)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--fifo", type=int, default=0, help="SCHED_FIFO priority (0: normal)")
    ap.add_argument("--cpu", type=int, default=None, help="pin to this CPU")
    ap.add_argument("--label", default="timer thread")
    args = ap.parse_args()
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    if args.fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
        except PermissionError:
            ap.error("--fifo needs CAP_SYS_NICE (root, or setcap cap_sys_nice on python)")
    late, periods = measure(args.period, args.duration)
    print(report(args.label, late, periods, args.period), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
