"""How the simulated world's motors are commanded and read: two interchangeable links.

- :class:`ZenohMotors`: ``sim/joints/command`` in (from the servo driver's ``sim`` backend),
  the joint state out on ``sim/joints/state`` (published by the world's clock thread).
- :class:`BusMotors` (``flipper-sim --wire``): an emulated Dynamixel bus of XM430s on a pty
  (``services.servo_driver.xm430_emulator``), so the production ``dynamixel`` backend drives
  the world over the real protocol: the world reads the goal registers and writes the present
  ones, converted with the robot file's servo section (IDs, directions, zero offsets, ratio,
  track radius) exactly as the driver converts them the other way.

Both answer :meth:`command` with track speeds (m/s), flipper angles (rad) and whether the
tracks may move, and take :meth:`report` of what the world's motors did.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from shared.clock import MONOTONIC
from shared.codec import MessageError, decode
from shared.messages import SimJointsCommand
from shared.robot import RobotModel
from shared.service import LatestValue, log_limited

log = logging.getLogger("flipper.sim")

FloatArray = NDArray[np.float64]

SIM_VOLTAGE = 12.0  # V
SIM_TEMPERATURE = 30.0  # deg C
STAMP_EPS = 1e-9  # s: a pose stamp this close counts as the same pose


@dataclass(frozen=True)
class MotorCommand:
    track_left: float  # m/s
    track_right: float  # m/s
    flippers: FloatArray | None  # (4,) rad; None: hold where they are


class MotorLink(Protocol):
    def command(self, now: float) -> MotorCommand: ...

    def report(self, tracks: FloatArray, flippers: FloatArray) -> None: ...

    def close(self) -> None: ...


class ZenohMotors:
    """Commands from ``sim/joints/command`` (latest value)."""

    def __init__(self, commands: LatestValue, watchdog: float) -> None:
        """``watchdog``: s after the last command at which the tracks stop by themselves."""
        self._commands = commands
        self._watchdog = watchdog
        self._seen = 0
        self._cmd: SimJointsCommand | None = None
        self._t = -math.inf

    def _take(self) -> None:
        """Decode the latest command when it is new."""
        item = self._commands.latest()
        if item is not None and item.count != self._seen:
            self._seen = item.count
            try:
                self._cmd = decode(item.payload, SimJointsCommand)
                self._t = item.t
            except MessageError as exc:
                log_limited(log, "cmd", logging.WARNING, "sim/joints/command ignored: %s", exc)

    def answered(self) -> float | None:
        """The ``pose_source_stamp`` of the latest command (None: it says none)."""
        self._take()
        return None if self._cmd is None else self._cmd.pose_source_stamp

    def wait_answer(self, stamp: float, timeout: float) -> bool:
        """Wait (``timeout`` s of wall time at most) for a command that answers the pose of
        ``stamp`` or a later one; whether it came. (The world's ``[time] lockstep``.)"""
        deadline = time.monotonic() + timeout
        while True:
            done = self.answered()
            if done is not None and done >= stamp - STAMP_EPS:
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self._commands.wait_newer(self._seen, left, clock=MONOTONIC)

    def command(self, now: float) -> MotorCommand:
        self._take()
        c = self._cmd
        if c is None:
            return MotorCommand(0.0, 0.0, None)
        fl = np.array([c.alpha_l, c.alpha_r, c.beta_l, c.beta_r])
        if now - self._t > self._watchdog or not c.torque_enabled:
            return MotorCommand(0.0, 0.0, fl)
        return MotorCommand(c.track_left, c.track_right, fl)

    def report(self, tracks: FloatArray, flippers: FloatArray) -> None:
        return None  # the clock thread publishes sim/joints/state

    def close(self) -> None:
        return None


class BusMotors:
    """The world's motors behind an emulated XM430 bus on a pty (symlink at ``port``)."""

    def __init__(self, robot: RobotModel, port: str) -> None:
        from services.servo_driver.dxl_config import dynamixel_config
        from services.servo_driver.xm430_emulator import XM430Bus

        self.cfg = dynamixel_config(robot)
        self.radius = robot.geometry.wheel_radius
        joints = self.cfg.joints()
        self.bus = XM430Bus(
            servos={j.id: j.model for j in joints.values()}, link=port, motion="external"
        )
        self.port = port
        self._joints = joints
        log.info("servos served as an emulated Dynamixel bus on %s", port)

    def command(self, now: float) -> MotorCommand:
        from services.servo_driver.dxl_units import ticks_to_angle, units_to_track_speed

        speeds = []
        for name in ("track_left", "track_right"):
            j = self._joints[name]
            g = self.bus.goals(j.id)
            if g["stopped"] or g["goal_velocity"] is None:
                speeds.append(0.0)
            else:
                speeds.append(
                    units_to_track_speed(g["goal_velocity"], self.radius, j.ratio, j.direction)
                )
        flippers = []
        for name in ("alpha_l", "alpha_r", "beta_l", "beta_r"):
            j = self._joints[name]
            g = self.bus.goals(j.id)
            if g["stopped"] or not g["torque_enabled"]:
                flippers.append(math.nan)  # hold
            else:
                flippers.append(ticks_to_angle(g["goal_position"], j.zero_offset, j.direction))
        f = np.array(flippers)
        return MotorCommand(speeds[0], speeds[1], f if np.all(np.isfinite(f)) else None)

    def report(self, tracks: FloatArray, flippers: FloatArray) -> None:
        from services.servo_driver.dxl_units import angle_to_ticks, track_speed_to_units

        for name, v in zip(("track_left", "track_right"), tracks, strict=True):
            j = self._joints[name]
            self.bus.set_present(
                j.id,
                velocity=track_speed_to_units(float(v), self.radius, j.ratio, j.direction),
                voltage=round(SIM_VOLTAGE * 10),
                temperature=SIM_TEMPERATURE,
            )
        for name, a in zip(("alpha_l", "alpha_r", "beta_l", "beta_r"), flippers, strict=True):
            j = self._joints[name]
            self.bus.set_present(
                j.id,
                position=angle_to_ticks(float(a), j.zero_offset, j.direction, j.mode),
                velocity=0,
                voltage=round(SIM_VOLTAGE * 10),
                temperature=SIM_TEMPERATURE,
            )

    def close(self) -> None:
        self.bus.close()
