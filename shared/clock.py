"""The clock every service's timers run on: this host's monotonic clock, or the simulated
world's time (METHOD section 8).

With ``[time] source = "sim"`` the simulated world publishes ``<prefix>/sim/clock`` (its own
time, seconds since it started) once per world step, and every timer of every service (the
follower's 50 ms pose timer, 0.2 s freeze and 0.5 s stuck checks, the 100 ms watchdogs, the
tracker bridge's dropouts, status periods) runs on it, as ROS nodes do on ``/clock`` with
``use_sim_time``. The world then paces itself at ``[time] speed`` (simulated seconds per wall
second) and never skips time: when the host stalls, the world stalls with it, so a stall
is no longer a lost pose. Startup waits and network timeouts stay on the wall clock.

A receiver judges time by the latest clock message it has *received* (``SimClock.now``), so
a service that falls behind the world sees its timers fire, as it should.

Waiting ``timeout`` seconds of simulated time cannot be handed to the operating system:
:meth:`Clock.wall_timeout` says how long to wait on the wall clock before checking again
(the whole ``timeout`` on the monotonic clock, at most ``SIM_POLL`` on the simulated one).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Protocol

import zenoh

from shared.codec import MessageError, decode
from shared.messages import SimClockTick

log = logging.getLogger("flipper.clock")

SIM_POLL = 0.001  # s of wall time between checks of a timer on the simulated clock


class Clock(Protocol):
    """A source of time for timers (seconds; only differences mean anything)."""

    def now(self) -> float: ...

    def wall_timeout(self, timeout: float) -> float:
        """The wall-clock seconds to wait before checking again whether ``timeout`` s of
        this clock have passed (``timeout`` >= 0)."""
        ...


class MonotonicClock:
    """This host's ``time.monotonic()``."""

    def now(self) -> float:
        return time.monotonic()

    def wall_timeout(self, timeout: float) -> float:
        return max(0.0, timeout)


MONOTONIC = MonotonicClock()


class ManualClock:
    """A clock set by its owner (the simulated world's own time, and tests)."""

    def __init__(self, t: float = 0.0) -> None:
        self._t = t
        self._lock = threading.Lock()

    def set(self, t: float) -> None:
        with self._lock:
            self._t = t

    def now(self) -> float:
        with self._lock:
            return self._t

    def wall_timeout(self, timeout: float) -> float:
        return min(max(0.0, timeout), SIM_POLL)


class SimClock:
    """The simulated world's time as received on ``<prefix>/sim/clock``.

    :meth:`callback` is the subscriber's callback (it only decodes the small tick and stores
    its time); :meth:`now` is the latest time received; NaN before the first tick, which
    :meth:`wait_started` waits for. A tick that goes back in time (the world restarted) is
    taken as the new time and logged once per restart.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._t = math.nan
        self.ticks = 0
        self.rejected = 0
        self.restarts = 0

    def callback(self, sample: zenoh.Sample) -> None:
        try:
            tick = decode(sample.payload.to_bytes(), SimClockTick)
        except MessageError:
            with self._cond:
                self.rejected += 1
            return
        with self._cond:
            if tick.time < self._t:
                self.restarts += 1
                log.warning(
                    "sim/clock went back from %.3f s to %.3f s: the world restarted",
                    self._t,
                    tick.time,
                )
            self._t = tick.time
            self.ticks += 1
            self._cond.notify_all()

    def now(self) -> float:
        with self._cond:
            return self._t

    def wall_timeout(self, timeout: float) -> float:
        return min(max(0.0, timeout), SIM_POLL)

    def wait_started(self, timeout: float, stop: threading.Event | None = None) -> bool:
        """True once a first tick has arrived; False after ``timeout`` wall seconds (or
        when ``stop`` is set)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self.ticks == 0:
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return False
                self._cond.wait(min(left, 0.1))
            return True
