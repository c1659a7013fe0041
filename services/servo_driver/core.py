"""The servo driver's logic, free of Zenoh and of hardware: limits, watchdog, state.

:class:`DriverCore` takes commands (``on_command``) and clock ticks (``targets``) and says what
to send to the servos; a backend (``services.servo_driver.backends``) sends it and reads the
servos back. The same core drives the simulated and the real servos.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from services.servo_driver.limits import JointLimits, clamp_flippers, clamp_tracks

FloatArray = NDArray[np.float64]

__all__ = ["BackendState", "DriverCore", "ServoBackend", "Targets"]


@dataclass(frozen=True)
class Targets:
    """What the servos are told: track speeds (m/s), flipper angles (4,) rad."""

    track_left: float
    track_right: float
    flippers: FloatArray
    watchdog: bool  # true: the tracks are stopped because commands stopped coming
    pose_source_stamp: float | None = None  # the pose the last command answered (if said)


@dataclass(frozen=True)
class BackendState:
    """What the servos measure. Per joint arrays in the order of ``shared.messages.JOINTS``."""

    track_left: float
    track_right: float
    flippers: FloatArray  # (4,) rad
    current: FloatArray  # (6,) A
    voltage: FloatArray  # (6,) V
    temperature: FloatArray  # (6,) deg C
    torque_enabled: NDArray[np.bool_]  # (6,)
    errors: tuple[str | None, ...]  # (6,)
    error: str | None = None  # backend-level (bus, stale, ...)


class ServoBackend(Protocol):
    """The seam between the driver and the servos (sim now; Dynamixel later)."""

    def send(self, targets: Targets) -> None: ...

    def read(self, now: float) -> BackendState | None: ...

    def close(self) -> None: ...


class DriverCore:
    """Limits and the watchdog. Times are seconds on the service's clock (``shared.clock``)."""

    def __init__(self, limits: JointLimits, watchdog: float, flippers0: FloatArray) -> None:
        self.limits = limits
        self.watchdog = watchdog
        self._last_command_t: float | None = None
        self._want_tracks = (0.0, 0.0)
        self._want_flippers = np.asarray(flippers0, dtype=np.float64).copy()
        self._sent_flippers = self._want_flippers.copy()
        self._sent_t: float | None = None
        self._pose_source_stamp: float | None = None
        self.watchdog_fired = False

    def on_command(
        self,
        now: float,
        track_left: float,
        track_right: float,
        flippers: FloatArray,
        pose_source_stamp: float | None = None,
    ) -> None:
        """A new command (answering the pose of ``pose_source_stamp``, if it says); ValueError
        (and the command ignored) when not finite."""
        tracks = clamp_tracks(track_left, track_right, self.limits)
        f = np.asarray(flippers, dtype=np.float64)
        if f.shape != (4,) or not np.all(np.isfinite(f)):
            raise ValueError(f"flipper angles must be 4 finite numbers, got {flippers!r}")
        self._want_tracks = tracks
        self._want_flippers = f
        self._last_command_t = now
        self._pose_source_stamp = pose_source_stamp

    def targets(self, now: float) -> Targets:
        """What to send now: the last command, clamped, or stopped tracks by the watchdog."""
        stale = self._last_command_t is None or now - self._last_command_t > self.watchdog
        if stale and self._last_command_t is not None and not self.watchdog_fired:
            self.watchdog_fired = True
        if not stale:
            self.watchdog_fired = False
        dt = 0.0 if self._sent_t is None else now - self._sent_t
        flippers = clamp_flippers(self._want_flippers, self._sent_flippers, dt, self.limits)
        self._sent_flippers = flippers
        self._sent_t = now
        left, right = (0.0, 0.0) if stale else self._want_tracks
        return Targets(
            left,
            right,
            flippers,
            watchdog=stale and self._last_command_t is not None,
            pose_source_stamp=self._pose_source_stamp,
        )
