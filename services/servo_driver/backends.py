"""Servo backends behind :class:`~services.servo_driver.core.ServoBackend`:

- ``sim``: the simulated world's motors over ``sim/joints/*`` (Zenoh);
- ``dynamixel``: real XM430s (or the emulated bus of ``flipper-sim --wire``) with the
  official dynamixel-sdk (``services.servo_driver.dynamixel_backend``).
"""

from __future__ import annotations

import logging

import numpy as np
import zenoh

from services.servo_driver.core import BackendState, ServoBackend, Targets
from shared.clock import MONOTONIC, Clock
from shared.codec import MessageError, decode, encode
from shared.keys import Keys
from shared.messages import SimJointsCommand, SimJointsState
from shared.robot import RobotModel
from shared.service import LatestValue, log_limited

__all__ = ["SimBackend", "make_backend"]

log = logging.getLogger("flipper.servo_driver")

SIM_VOLTAGE = 12.0
SIM_TEMPERATURE = 30.0


class SimBackend:
    """Joint commands to the simulated world, its joint state back."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, state_timeout: float, clock: Clock = MONOTONIC
    ) -> None:
        """``state_timeout``: s (on ``clock``, the one ``read``'s ``now`` is on) after which
        the world's joint state is stale."""
        self._pub = session.declare_publisher(keys.sim_joints_command, express=True)
        self._state = LatestValue(clock)
        self._sub = session.declare_subscriber(keys.sim_joints_state, self._state.callback)
        self._timeout = state_timeout
        self._last: BackendState | None = None
        self._last_count = 0

    def send(self, targets: Targets) -> None:
        f = targets.flippers
        self._pub.put(
            encode(
                SimJointsCommand(
                    track_left=targets.track_left,
                    track_right=targets.track_right,
                    alpha_l=float(f[0]),
                    alpha_r=float(f[1]),
                    beta_l=float(f[2]),
                    beta_r=float(f[3]),
                    pose_source_stamp=targets.pose_source_stamp,
                )
            )
        )

    def read(self, now: float) -> BackendState | None:
        item = self._state.latest()
        if item is None:
            return None
        if item.count != self._last_count:
            self._last_count = item.count
            try:
                m = decode(item.payload, SimJointsState)
            except MessageError as exc:
                log_limited(log, "joints", logging.WARNING, "sim/joints/state ignored: %s", exc)
            else:
                self._last = BackendState(
                    track_left=m.track_left,
                    track_right=m.track_right,
                    flippers=np.array([m.alpha_l, m.alpha_r, m.beta_l, m.beta_r]),
                    current=np.array(m.currents, dtype=np.float64),
                    voltage=np.full(6, SIM_VOLTAGE),
                    temperature=np.full(6, SIM_TEMPERATURE),
                    torque_enabled=np.ones(6, dtype=bool),
                    errors=(None,) * 6,
                )
        if self._last is None:
            return None
        if now - item.t > self._timeout:
            age = now - item.t
            return BackendState(
                **{**self._last.__dict__, "error": f"sim joint state stale ({age * 1e3:.0f} ms)"}
            )
        return self._last

    def close(self) -> None:
        self._sub.undeclare()
        self._pub.undeclare()


def make_backend(
    name: str,
    session: zenoh.Session,
    keys: Keys,
    state_timeout: float,
    robot: RobotModel,
    *,
    port: str | None = None,
    dry_run: bool = False,
    clock: Clock = MONOTONIC,
) -> ServoBackend:
    """The backend called ``name``: ``sim`` or ``dynamixel`` (connected: its start-up checks
    ran; a missing or wrong servo raises ``DynamixelError`` naming the joint and ID)."""
    if name == "sim":
        return SimBackend(session, keys, state_timeout, clock)
    if name == "dynamixel":
        from services.servo_driver.dynamixel_backend import DynamixelBackend

        backend = DynamixelBackend.from_robot(robot, dry_run=dry_run, port=port)
        backend.connect()
        return backend
    raise ValueError(f"unknown servo backend {name!r} (sim or dynamixel)")
