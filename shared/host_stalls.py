"""Host freezes: an independent witness for "the whole machine stopped running us".

Some virtual machines pause every process for tens of milliseconds now and then (the 2-core
sandbox this project is developed on does, for ~150 ms every two minutes, 25-70 ms at a
time, idle or loaded), and a hypervisor can also pause one virtual CPU while the other runs
(the kernel counts it as *steal* time in ``/proc/stat``). A real-time loop cannot tell such
a freeze from a dead sensor: the follower sees no pose for more than its 50 ms
``pose_timeout`` and stops the robot, which is the right thing to do. To say *why* a run
stopped, tiny separate processes, one pinned to each CPU this process may run on, sleep
``period`` and report each wake-up that came more than ``threshold`` late: that CPU did not
run them.

``python -m shared.host_stalls [--period S] [--threshold S] [--cpu N]`` prints one line per
stall, ``<start> <duration>`` in seconds of ``time.monotonic()`` (one clock for every
process on a Linux host), until it is killed. :class:`HostStallWatch` runs one per CPU and
collects the lines.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import TextIO

DEFAULT_PERIOD = 0.002  # s between the witness's wake-ups
DEFAULT_THRESHOLD = 0.020  # s: a wake-up this late means the host did not run the witness
READY_LINE = "ready"


@dataclass(frozen=True)
class Stall:
    """The host did not run the witness from ``start`` for ``duration`` s (monotonic clock);
    ``cpu``: the CPU the witness was pinned to (None: not pinned)."""

    start: float
    duration: float
    cpu: int | None = None

    @property
    def end(self) -> float:
        return self.start + self.duration


def stalls_overlapping(stalls: Sequence[Stall], t0: float, t1: float) -> list[Stall]:
    """The stalls that overlap the interval [t0, t1] (s, monotonic)."""
    if t1 < t0:
        raise ValueError(f"interval end {t1} before its start {t0}")
    return [s for s in stalls if s.start <= t1 and s.end >= t0]


def parse_line(line: str, cpu: int | None = None) -> Stall:
    """One witness line ``<start> <duration>`` (from the witness on ``cpu``) as a
    :class:`Stall`; ValueError if malformed."""
    parts = line.split()
    if len(parts) != 2:
        raise ValueError(f"host stall line {line!r}: expected '<start> <duration>'")
    start, duration = float(parts[0]), float(parts[1])
    if not duration >= 0.0:
        raise ValueError(f"host stall line {line!r}: negative duration")
    return Stall(start, duration, cpu)


class HostStallWatch:
    """Runs one witness process per CPU (``cpus``; default every CPU this process may run
    on) while the context is open; :meth:`stalls` is what they saw."""

    def __init__(
        self,
        period: float = DEFAULT_PERIOD,
        threshold: float = DEFAULT_THRESHOLD,
        cpus: Sequence[int] | None = None,
    ) -> None:
        if not 0.0 < period < threshold:
            raise ValueError(f"need 0 < period ({period}) < threshold ({threshold})")
        self.period = period
        self.threshold = threshold
        self.cpus: list[int] = sorted(os.sched_getaffinity(0)) if cpus is None else list(cpus)
        if not self.cpus:
            raise ValueError("no CPU to watch")
        self._stalls: list[Stall] = []
        self._errors: list[str] = []
        self._lock = threading.Lock()
        self._ready: list[threading.Event] = []
        self._procs: list[subprocess.Popen[str]] = []
        self._readers: list[threading.Thread] = []

    def __enter__(self) -> HostStallWatch:
        try:
            for cpu in self.cpus:
                proc = subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "shared.host_stalls",
                        "--period",
                        repr(self.period),
                        "--threshold",
                        repr(self.threshold),
                        "--cpu",
                        str(cpu),
                    ],
                    stdout=subprocess.PIPE,
                    stdin=subprocess.DEVNULL,
                    text=True,
                )
                self._procs.append(proc)
                ready = threading.Event()
                self._ready.append(ready)
                reader = threading.Thread(
                    target=self._read,
                    args=(proc, cpu, ready),
                    name=f"host-stalls-{cpu}",
                    daemon=True,
                )
                reader.start()
                self._readers.append(reader)
            deadline = time.monotonic() + 10.0
            for cpu, ready, proc in zip(self.cpus, self._ready, self._procs, strict=True):
                if not ready.wait(max(0.0, deadline - time.monotonic())):
                    raise RuntimeError(
                        f"the host stall witness on CPU {cpu} did not start within 10 s"
                        f" (exit code {proc.poll()})"
                    )
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    @property
    def pids(self) -> list[int]:
        """The witness processes' pids, in the order of :attr:`cpus`."""
        return [p.pid for p in self._procs]

    def _read(self, proc: subprocess.Popen[str], cpu: int, ready: threading.Event) -> None:
        assert proc.stdout is not None
        for raw in proc.stdout:
            line = raw.strip()
            if line == READY_LINE:
                ready.set()
                continue
            try:
                stall = parse_line(line, cpu)
            except ValueError as exc:
                with self._lock:
                    self._errors.append(str(exc))
                continue
            with self._lock:
                self._stalls.append(stall)

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        for proc in self._procs:
            proc.terminate()
        for proc in self._procs:
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for reader in self._readers:
            reader.join(5.0)

    def stalls(self) -> list[Stall]:
        """Every stall seen so far on any CPU, by start time."""
        with self._lock:
            if self._errors:
                raise RuntimeError(f"host stall witness: {self._errors[0]}")
            return sorted(self._stalls, key=lambda s: s.start)


def witness(period: float, threshold: float, out: TextIO) -> None:
    """Sleep ``period`` s at a time forever; write each wake-up more than ``threshold`` s late
    to ``out`` as ``<start> <duration>`` (this process's output protocol, not a log)."""
    out.write(READY_LINE + "\n")
    out.flush()
    last = time.monotonic()
    while True:
        time.sleep(period)
        now = time.monotonic()
        if now - last - period > threshold:
            out.write(f"{last:.6f} {now - last:.6f}\n")
            out.flush()
        last = now


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--period", type=float, default=DEFAULT_PERIOD, help="s between wake-ups")
    ap.add_argument(
        "--threshold", type=float, default=DEFAULT_THRESHOLD, help="s late counts as a stall"
    )
    ap.add_argument("--cpu", type=int, help="pin the witness to this CPU (default: not pinned)")
    args = ap.parse_args(argv)
    if not 0.0 < args.period < args.threshold:
        ap.error("need 0 < --period < --threshold")
    if args.cpu is not None:
        allowed = os.sched_getaffinity(0)
        if args.cpu not in allowed:
            ap.error(f"--cpu {args.cpu}: this process may run on CPUs {sorted(allowed)} only")
        os.sched_setaffinity(0, {args.cpu})
    try:
        witness(args.period, args.threshold, sys.stdout)
    except (KeyboardInterrupt, BrokenPipeError):
        return 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
