"""Host freezes: an independent witness for "the whole machine stopped running us".

Some virtual machines pause every process for tens of milliseconds now and then (the 2-core
sandbox this project is developed on does, for ~150 ms every two minutes, 25-70 ms at a
time, idle or loaded). A real-time loop cannot tell such a freeze from a dead sensor: the
follower sees no pose for more than its 50 ms ``pose_timeout`` and stops the robot, which is
the right thing to do. To say *why* a run stopped, a tiny separate process sleeps ``period``
and reports each wake-up that came more than ``threshold`` late: the machine did not run it.

``python -m shared.host_stalls [--period S] [--threshold S]`` prints one line per stall,
``<start> <duration>`` in seconds of ``time.monotonic()`` (one clock for every process on a
Linux host), until it is killed. :class:`HostStallWatch` runs it and collects the lines.
"""

from __future__ import annotations

import argparse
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
    """The host did not run the witness from ``start`` for ``duration`` s (monotonic clock)."""

    start: float
    duration: float

    @property
    def end(self) -> float:
        return self.start + self.duration


def stalls_overlapping(stalls: Sequence[Stall], t0: float, t1: float) -> list[Stall]:
    """The stalls that overlap the interval [t0, t1] (s, monotonic)."""
    if t1 < t0:
        raise ValueError(f"interval end {t1} before its start {t0}")
    return [s for s in stalls if s.start <= t1 and s.end >= t0]


def parse_line(line: str) -> Stall:
    """One witness line ``<start> <duration>`` as a :class:`Stall`; ValueError if malformed."""
    parts = line.split()
    if len(parts) != 2:
        raise ValueError(f"host stall line {line!r}: expected '<start> <duration>'")
    start, duration = float(parts[0]), float(parts[1])
    if not duration >= 0.0:
        raise ValueError(f"host stall line {line!r}: negative duration")
    return Stall(start, duration)


class HostStallWatch:
    """Runs the witness process while the context is open; :meth:`stalls` is what it saw."""

    def __init__(
        self, period: float = DEFAULT_PERIOD, threshold: float = DEFAULT_THRESHOLD
    ) -> None:
        if not 0.0 < period < threshold:
            raise ValueError(f"need 0 < period ({period}) < threshold ({threshold})")
        self.period = period
        self.threshold = threshold
        self._stalls: list[Stall] = []
        self._errors: list[str] = []
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None

    def __enter__(self) -> HostStallWatch:
        self._proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "shared.host_stalls",
                "--period",
                repr(self.period),
                "--threshold",
                repr(self.threshold),
            ],
            stdout=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            text=True,
        )
        self._reader = threading.Thread(target=self._read, name="host-stalls", daemon=True)
        self._reader.start()
        if not self._ready.wait(10.0):
            self.__exit__(None, None, None)
            raise RuntimeError("the host stall witness did not start within 10 s")
        return self

    def _read(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        for raw in self._proc.stdout:
            line = raw.strip()
            if line == READY_LINE:
                self._ready.set()
                continue
            try:
                stall = parse_line(line)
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
        if self._proc is not None:
            self._proc.terminate()
            try:
                self._proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        if self._reader is not None:
            self._reader.join(5.0)

    def stalls(self) -> list[Stall]:
        """Every stall seen so far, oldest first."""
        with self._lock:
            if self._errors:
                raise RuntimeError(f"host stall witness: {self._errors[0]}")
            return list(self._stalls)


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
    args = ap.parse_args(argv)
    if not 0.0 < args.period < args.threshold:
        ap.error("need 0 < --period < --threshold")
    try:
        witness(args.period, args.threshold, sys.stdout)
    except (KeyboardInterrupt, BrokenPipeError):
        return 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
