"""The servo driver starts its rate limit from where the flippers are: it waits for the
backend's first valid state and refuses to start without one (never a silent zero)."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest

from services.servo_driver.core import BackendState
from services.servo_driver.main import _first_flippers
from shared.clock import MONOTONIC
from shared.service import StartupError


def _state(flippers: list[float], error: str | None = None) -> BackendState:
    return BackendState(
        track_left=0.0,
        track_right=0.0,
        flippers=np.array(flippers),
        current=np.zeros(6),
        voltage=np.zeros(6),
        temperature=np.zeros(6),
        torque_enabled=np.ones(6, bool),
        errors=(None,) * 6,
        error=error,
    )


class _Backend:
    def __init__(self, states: list[BackendState | None]) -> None:
        self.states = states
        self.reads = 0

    def read(self, now: float) -> BackendState | None:
        self.reads += 1
        return self.states[min(self.reads - 1, len(self.states) - 1)]


def _ctx(stop: threading.Event | None = None) -> SimpleNamespace:
    return SimpleNamespace(
        clock=MONOTONIC,
        stop=stop or threading.Event(),
        cfg=SimpleNamespace(servo_driver=SimpleNamespace(backend="sim")),
    )


def test_it_waits_for_the_first_valid_state_and_starts_there() -> None:
    valid = _state([0.3, -0.2, 0.5, 0.1])
    be = _Backend([None, None, _state([9, 9, 9, 9], error="stale"), valid])
    fl = _first_flippers(_ctx(), be, timeout=5.0)  # type: ignore[arg-type]
    assert fl is not None
    np.testing.assert_array_equal(fl, [0.3, -0.2, 0.5, 0.1])
    assert be.reads == 4


def test_no_valid_state_in_time_is_a_clear_refusal() -> None:
    be = _Backend([None, _state([0, 0, 0, 0], error="bus: no status packet from id 3")])
    with pytest.raises(StartupError, match="no valid joint state .* id 3"):
        _first_flippers(_ctx(), be, timeout=0.1)  # type: ignore[arg-type]
    with pytest.raises(StartupError, match="no state at all"):
        _first_flippers(_ctx(), _Backend([None]), timeout=0.05)  # type: ignore[arg-type]


def test_a_stop_while_waiting_ends_the_wait() -> None:
    stop = threading.Event()
    threading.Timer(0.05, stop.set).start()
    assert _first_flippers(_ctx(stop), _Backend([None]), timeout=30.0) is None  # type: ignore[arg-type]
