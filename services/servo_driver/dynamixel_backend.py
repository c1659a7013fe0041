"""The real servos: six XM430s on one Dynamixel bus, through dynamixel-sdk's low-level API.

:class:`DynamixelBackend` implements :class:`~services.servo_driver.core.ServoBackend`.

The bus cycle
    ``send(targets)`` only stores the targets; no bytes move. ``read(now)`` runs one bus cycle:

    1. when due (``slow_rate`` Hz, at once after a status packet's alert bit, or after a gap
       longer than half the bus watchdog): one GroupSyncRead of addresses 64..146 of all six
       (Torque Enable, Hardware Error Status, Bus Watchdog, Present Input Voltage and
       Temperature); a watchdog that reads -1 (it fired) is re-armed (0, then ``bus_watchdog``);
    2. one GroupSyncWrite of the two tracks' Goal Velocity (104) and one of the four flippers'
       Goal Position (116) -- the latest targets, every cycle, so a lost write is repeated;
    3. one GroupSyncRead of addresses 126..135 (Present Current, Velocity, Position) of all six.

    The driver calls ``send`` then ``read(now)`` on every command (at most twice its
    ``state_rate``, faster commands merged) and at its tick when no command comes: one bus
    cycle per command, which reaches the servos at once, and the write and the read of a
    cycle back to back. On a pty a
    cycle takes ~0.5 ms; on the robot (4 Mbit/s, FTDI latency timer 1 ms, Return Delay Time
    250 = 0.5 ms per status packet) a few ms, within the 10 ms budget.

Faults
    - a servo whose status packet is missing or corrupt (bad CRC) for ``miss_limit``
      consecutive cycles is reported in ``BackendState.errors`` (``"id 4: no reply"``, ``"id 4:
      corrupt reply (bad CRC)"``); until then its last values stand. A lost servo is waited for
      only in the slow cycles, so it costs ``rx_timeout_ms`` twice a second, not every cycle.
      When it answers again it is set up again (model, mode, limits, gains, watchdog, torque),
      as after a power cycle;
    - Hardware Error Status (read at the slow rate, and at once when a status packet carries the
      alert bit) is reported per joint; a servo found with torque off (not in dry run) and no
      hardware error is set up again at most every ``reconnect_period``;
    - any joint fault commands both tracks to 0 (the flippers keep their targets);
    - a serial error (the adapter unplugged, EIO, ...) closes the port, sets
      ``BackendState.error`` (``"bus: /dev/ttyUSB0: port lost (...)"``) and reports the tracks
      as stopped (the servos' bus watchdog stops them); ``read`` then tries to reconnect every
      ``reconnect_period`` s (the whole start-up sequence) and recovers when the port returns.

Start-up (:meth:`DynamixelBackend.connect`)
    open the port, set the baud rate, ping every ID and check its model number (a missing or
    wrong servo: :class:`DynamixelError` naming each joint and ID), then per servo, with the
    torque off only when an EEPROM value must change: Operating Mode, Velocity Limit, position
    limits (mode 3: the robot's flipper range plus ``POSITION_LIMIT_MARGIN``), Position P Gain,
    a safe goal (tracks 0, flippers their present position), torque on; last the Bus Watchdog
    of all six, and a first cycle.

Dry run (``dry_run=True``)
    the bus is only read: nothing is written (no configuration, torque stays as it is -- off on
    a fresh robot -- and no goals); what would be sent is logged, at most once a second.

Threads
    dynamixel-sdk's ``PortHandler.is_using`` is a flag, not a lock: one thread per port. The
    backend has no thread of its own and must be used from a single thread (the driver's loop).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import re
import select
import termios
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from dynamixel_sdk import (
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    GroupSyncRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)

from services.servo_driver.core import BackendState, Targets
from services.servo_driver.dxl_config import (
    JOINT_NAMES,
    DynamixelConfig,
    ServoJoint,
    dynamixel_config,
)
from services.servo_driver.dxl_protocol import ERR_ALERT, error_text
from services.servo_driver.dxl_units import (
    EXTENDED_POSITION_MODE,
    POSITION_MODE,
    angle_to_ticks,
    current_to_amps,
    position_range,
    temperature_to_celsius,
    ticks_to_angle,
    to_signed,
    to_unsigned,
    track_speed_to_units,
    units_to_track_speed,
    voltage_to_volts,
)
from shared.messages import BUS_SILENT
from shared.robot import RobotModel
from shared.service import RateLimiter, log_limited

__all__ = ["POSITION_LIMIT_MARGIN", "DynamixelBackend", "DynamixelError", "hardware_error_text"]

log = logging.getLogger("flipper.servo_driver.dynamixel")

# control table (XM430, protocol 2.0)
ADDR_MODEL = 0
ADDR_OPERATING_MODE = 11
ADDR_VELOCITY_LIMIT = 44
ADDR_MAX_POSITION = 48
ADDR_MIN_POSITION = 52
ADDR_SHUTDOWN = 63
ADDR_TORQUE = 64
ADDR_HW_ERROR = 70
ADDR_POSITION_P_GAIN = 84
ADDR_BUS_WATCHDOG = 98
ADDR_GOAL_VELOCITY = 104
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_CURRENT = 126
ADDR_PRESENT_VELOCITY = 128
ADDR_PRESENT_POSITION = 132
ADDR_VOLTAGE = 144
ADDR_TEMPERATURE = 146
FAST_START, FAST_LEN = ADDR_PRESENT_CURRENT, 10  # current (2), velocity (4), position (4)
SLOW_START, SLOW_LEN = ADDR_TORQUE, ADDR_TEMPERATURE + 1 - ADDR_TORQUE  # 64..146
SETUP_LEN = ADDR_BUS_WATCHDOG + 1  # 0..98 read at set-up

POSITION_LIMIT_MARGIN = math.radians(2.0)
"""rad beyond the robot's flipper range that the servos' position limits (mode 3) allow."""

MODEL_NAMES = {1030: "XM430-W210", 1020: "XM430-W350"}
HW_ERROR_BITS = {
    0: "input voltage",
    2: "overheating",
    3: "motor encoder",
    4: "electrical shock",
    5: "overload",
}
_PORT_ERRORS: tuple[type[BaseException], ...] = (OSError, termios.error)


def hardware_error_text(bits: int) -> str:
    """Hardware Error Status bits in words, e.g. 0x24 -> 'overheating, overload'."""
    names = [name for bit, name in HW_ERROR_BITS.items() if bits & (1 << bit)]
    other = bits & ~sum(1 << b for b in HW_ERROR_BITS)
    if other:
        names.append(f"bits 0x{other:02x}")
    return ", ".join(names)


def _model_name(model: int) -> str:
    return MODEL_NAMES.get(model, "unknown model")


def _le(value: int, size: int) -> list[int]:
    v = to_unsigned(value, 8 * size)
    return [(v >> (8 * k)) & 0xFF for k in range(size)]


def _u(data: bytes, offset: int, size: int) -> int:
    return int.from_bytes(data[offset : offset + size], "little")


class DynamixelError(RuntimeError):
    """The bus or a servo cannot be used; the message names the port, or the joint and ID."""


class _PortLostError(Exception):
    """A transmit that the SDK reports failed (the port is gone or wedged)."""


@dataclass
class _Joint:
    """What the backend knows of one joint's servo."""

    name: str
    index: int
    cfg: ServoJoint
    current: int = 0  # units, signed
    velocity: int = 0  # units, signed
    position: int = 0  # ticks, signed
    voltage: int = 0  # 0.1 V units
    temperature: int = 0  # deg C
    torque: bool = False
    hw_error: int = 0
    misses: int = 0
    miss_kind: str = "no reply"
    lost: bool = False
    setup_error: str | None = None
    next_setup: float = 0.0
    have_state: bool = False

    @property
    def id(self) -> int:
        return self.cfg.id

    def label(self) -> str:
        return f"{self.name} (id {self.cfg.id})"


@dataclass
class _Stats:
    cycles: int = 0
    slow_reads: int = 0
    watchdog_rearms: int = 0
    reconnects: int = 0
    port_losses: int = 0
    last_cycle_s: float = 0.0
    cycle_times: deque[float] = field(default_factory=lambda: deque(maxlen=10_000))


class DynamixelBackend:
    """Six XM430s over dynamixel-sdk; see the module docstring for the cycle and the faults.

    ``config``: the bus (``dxl_config``); ``track_radius`` (m) converts track speeds;
    ``flipper_range`` (rad, min and max) clamps flipper targets and sets the position limits.
    ``port_factory`` makes the SDK's PortHandler (tests may wrap it). Call :meth:`connect`
    before the first :meth:`read`.
    """

    def __init__(
        self,
        config: DynamixelConfig,
        track_radius: float,
        flipper_range: tuple[float, float],
        *,
        dry_run: bool = False,
        port_factory: Callable[[str], Any] = PortHandler,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not track_radius > 0:
            raise ValueError(f"track_radius must be positive, got {track_radius}")
        lo, hi = flipper_range
        if not lo <= hi:
            raise ValueError(f"flipper_range must be (min, max), got {flipper_range}")
        self.config = config
        self.dry_run = dry_run
        self._radius = track_radius
        self._flipper_range = (float(lo), float(hi))
        self._port_factory = port_factory
        self._clock = clock
        self._ph = PacketHandler(config.protocol)
        self._port: Any = None
        self._connected_once = False
        self._closed = False
        self._error: str | None = None
        self._lost_reason: str | None = None
        self._next_reconnect = 0.0
        self._next_slow = 0.0
        self._alert = False
        self._last_cycle_t: float | None = None
        self._targets: Targets | None = None
        self._joints = [_Joint(name, i, j) for i, (name, j) in enumerate(config.joints().items())]
        self._tracks = self._joints[:2]
        self._flippers = self._joints[2:]
        self._all_ids = [j.id for j in self._joints]
        self._sw_tracks: Any = None
        self._sw_flippers: Any = None
        self._sr_fast: Any = None
        self._sr_slow: Any = None
        self.stats = _Stats()
        self._dry_log = RateLimiter(1.0, clock)

    @classmethod
    def from_robot(
        cls, robot: RobotModel, *, dry_run: bool = False, port: str | None = None
    ) -> DynamixelBackend:
        """The backend of a robot file (``[servos]``, ``geometry.wheel_radius``, flipper range).

        ``port`` overrides the file's port.
        """
        cfg = dynamixel_config(robot)
        if port is not None:
            cfg = cfg.model_copy(update={"port": port})
        lim = robot.limits
        return cls(
            cfg,
            robot.geometry.wheel_radius,
            (lim.flipper_min, lim.flipper_max),
            dry_run=dry_run,
        )

    # -- public -----------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._port is not None

    def connect(self) -> None:
        """Open the port and set up the six servos (module docstring); DynamixelError else."""
        if self._closed:
            raise DynamixelError("the backend is closed")
        self._connected_once = True
        self._open()
        try:
            self._check_servos()
            for j in self._joints:
                self._setup(j)
            self._arm_watchdogs()
            now = self._clock()
            self._next_slow = 0.0
            self._cycle(now)
        except DynamixelError:
            self._drop_port()
            raise
        except _PORT_ERRORS + (_PortLostError,) as exc:
            self._drop_port()
            raise DynamixelError(f"bus: {self.config.port}: {exc}") from exc
        self._error = None
        self._lost_reason = None

    def send(self, targets: Targets) -> None:
        """Keep the targets for the next bus cycle (no I/O; see the module docstring)."""
        self._targets = targets

    def read(self, now: float) -> BackendState | None:
        """Run one bus cycle at ``now`` (this host's monotonic s) and return what was measured."""
        if self._closed:
            return None
        if not self._connected_once:
            raise RuntimeError("DynamixelBackend.read before connect()")
        if self._port is None:
            if now >= self._next_reconnect:
                self._reconnect(now)
            if self._port is None:
                return self._state()
        try:
            self._cycle(now)
        except _PORT_ERRORS + (_PortLostError,) as exc:
            self._port_lost(now, exc)
        return self._state()

    def reboot(self, joint: str) -> None:
        """Reboot one servo (clears a hardware error); it is set up again on the next cycle."""
        j = self._joints[JOINT_NAMES.index(joint)]
        if self._port is None:
            raise DynamixelError(f"bus: {self.config.port}: not connected")
        if self.dry_run:
            log.info("dry run: would reboot %s", j.label())
            return
        result, error = self._ph.reboot(self._port, j.id)
        if result != COMM_SUCCESS:
            raise DynamixelError(f"{j.label()}: reboot: {self._ph.getTxRxResult(result)}")
        j.torque = False
        j.hw_error = 0
        j.next_setup = 0.0

    def close(self, torque_off: bool = False) -> None:
        """Stop the tracks (Goal Velocity 0), leave the flippers holding; torque off if asked."""
        if self._closed:
            return
        self._closed = True
        if self._port is None:
            return
        try:
            if not self.dry_run:
                for j in self._tracks:
                    self._write(j, ADDR_GOAL_VELOCITY, 4, 0, "Goal Velocity", strict=False)
                if torque_off:
                    for j in self._joints:
                        self._write(j, ADDR_TORQUE, 1, 0, "Torque Enable", strict=False)
        except _PORT_ERRORS + (_PortLostError, DynamixelError) as exc:
            log.warning("bus: %s: closing: %s", self.config.port, exc)
        finally:
            self._drop_port()

    # -- the port ---------------------------------------------------------------------------
    def _open(self) -> None:
        path = self.config.port
        try:
            port = self._port_factory(path)
            if not port.openPort():
                raise DynamixelError(f"bus: cannot open {path}")
            if not port.setBaudRate(self.config.baud):
                port.closePort()
                raise DynamixelError(f"bus: {path}: cannot set {self.config.baud} bit/s")
        except _PORT_ERRORS as exc:
            raise DynamixelError(f"bus: cannot open {path}: {exc}") from exc
        self._port = port
        ph = self._ph
        self._sw_tracks = GroupSyncWrite(port, ph, ADDR_GOAL_VELOCITY, 4)
        for j in self._tracks:
            self._sw_tracks.addParam(j.id, [0, 0, 0, 0])
        self._sw_flippers = GroupSyncWrite(port, ph, ADDR_GOAL_POSITION, 4)
        for j in self._flippers:
            self._sw_flippers.addParam(j.id, [0, 0, 0, 0])
        self._sr_fast = GroupSyncRead(port, ph, FAST_START, FAST_LEN)
        self._sr_slow = GroupSyncRead(port, ph, SLOW_START, SLOW_LEN)
        for dxl_id in self._all_ids:
            self._sr_fast.addParam(dxl_id)
            self._sr_slow.addParam(dxl_id)
        _warn_latency_timer(path)

    def _drop_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(Exception):
                port.closePort()

    def _port_lost(self, now: float, exc: BaseException) -> None:
        self.stats.port_losses += 1
        self._drop_port()
        self._lost_reason = f"bus: {self.config.port}: port lost ({exc})"
        self._error = self._lost_reason
        self._next_reconnect = now + self.config.reconnect_period
        log.warning("%s; reconnecting every %.1f s", self._error, self.config.reconnect_period)
        for j in self._joints:
            j.velocity = 0
            j.current = 0
            j.torque = False

    def _reconnect(self, now: float) -> None:
        self._next_reconnect = now + self.config.reconnect_period
        try:
            self.connect()
        except DynamixelError as exc:
            base = self._lost_reason or f"bus: {self.config.port}: not connected"
            self._error = f"{base}; reconnect failed: {exc}"
            log_limited(log, "reconnect", logging.WARNING, "%s", self._error)
            return
        self.stats.reconnects += 1
        log.warning("bus: %s: reconnected", self.config.port)

    # -- start-up ---------------------------------------------------------------------------
    def _check_servos(self) -> None:
        problems = []
        for j in self._joints:
            problem = self._ping(j)
            if problem:
                problems.append(problem)
        if problems:
            raise DynamixelError(
                f"bus: {self.config.port} at {self.config.baud} bit/s: " + "; ".join(problems)
            )

    def _ping(self, j: _Joint) -> str | None:
        for _ in range(self.config.write_retries + 1):  # a lost reply is asked for again
            model, result, _ = self._ph.ping(self._port, j.id)
            if result == COMM_SUCCESS:
                break
        if result != COMM_SUCCESS:
            return f"{j.label()}: no answer to ping ({self._ph.getTxRxResult(result)})"
        if model != j.cfg.model:
            return (
                f"{j.label()}: model number {model} ({_model_name(model)}), expected "
                f"{j.cfg.model} ({_model_name(j.cfg.model)})"
            )
        return None

    def _position_limits(self, j: _Joint) -> tuple[int, int]:
        lo, hi = self._flipper_range
        lo_lim, hi_lim = position_range(POSITION_MODE)
        ticks = []
        for angle in (lo - POSITION_LIMIT_MARGIN, hi + POSITION_LIMIT_MARGIN):
            raw = j.cfg.zero_offset + j.cfg.direction * angle * 4096 / (2 * math.pi)
            ticks.append(int(round(min(max(raw, lo_lim), hi_lim))))
        return min(ticks), max(ticks)

    def _setup(self, j: _Joint) -> None:
        """Ping, check and configure one servo; DynamixelError naming it on any failure."""
        problem = self._ping(j)
        if problem:
            raise DynamixelError(problem)
        data, result, error = self._ph.readTxRx(self._port, j.id, 0, SETUP_LEN)
        if result != COMM_SUCCESS or len(data) != SETUP_LEN:
            raise DynamixelError(f"{j.label()}: reading its settings: {self._txrx(result)}")
        table = bytes(data)
        j.hw_error = table[ADDR_HW_ERROR]
        j.torque = table[ADDR_TORQUE] == 1
        eeprom: list[tuple[int, int, int, str]] = [
            (ADDR_OPERATING_MODE, 1, j.cfg.mode, "Operating Mode"),
            (ADDR_VELOCITY_LIMIT, 4, j.cfg.velocity_limit, "Velocity Limit"),
        ]
        if j.cfg.mode == POSITION_MODE:
            lo, hi = self._position_limits(j)
            eeprom += [
                (ADDR_MAX_POSITION, 4, hi, "Max Position Limit"),
                (ADDR_MIN_POSITION, 4, lo, "Min Position Limit"),
            ]
        changes = [e for e in eeprom if _u(table, e[0], e[1]) != e[2]]
        if self.dry_run:
            for addr, size, value, what in changes:
                log.info(
                    "dry run: %s: would set %s to %d (is %d)",
                    j.label(),
                    what,
                    value,
                    _u(table, addr, size),
                )
            if j.torque:
                log.warning("dry run: %s has its torque on; the dry run leaves it", j.label())
            j.setup_error = None
            j.lost = False
            return
        # a fired watchdog refuses goal writes: clear it first
        self._write(j, ADDR_BUS_WATCHDOG, 1, 0, "Bus Watchdog")
        if changes:
            if j.torque:
                self._write(j, ADDR_TORQUE, 1, 0, "Torque Enable")
                j.torque = False
            for addr, size, value, what in changes:
                self._write(j, addr, size, value, what)
                log.info("%s: %s set to %d", j.label(), what, value)
        if j.cfg.position_p_gain is not None:
            self._write(j, ADDR_POSITION_P_GAIN, 2, j.cfg.position_p_gain, "Position P Gain")
        if j.cfg.mode in (POSITION_MODE, EXTENDED_POSITION_MODE):
            pos, result, error = self._ph.read4ByteTxRx(self._port, j.id, ADDR_PRESENT_POSITION)
            if result != COMM_SUCCESS:
                raise DynamixelError(f"{j.label()}: reading Present Position: {self._txrx(result)}")
            goal = to_signed(pos, 32)
            if j.cfg.mode == POSITION_MODE:
                lo, hi = self._position_limits(j)
                goal = min(max(goal, lo), hi)
            self._write(j, ADDR_GOAL_POSITION, 4, goal, "Goal Position")
        else:
            self._write(j, ADDR_GOAL_VELOCITY, 4, 0, "Goal Velocity")
        if j.hw_error & table[ADDR_SHUTDOWN]:
            log.warning(
                "%s: hardware error 0x%02x (%s) has shut it down: torque left off until a reboot",
                j.label(),
                j.hw_error,
                hardware_error_text(j.hw_error),
            )
        elif not j.torque:
            self._write(j, ADDR_TORQUE, 1, 1, "Torque Enable")
            j.torque = True
        j.setup_error = None
        j.lost = False
        j.misses = 0

    def _arm_watchdogs(self) -> None:
        if self.dry_run:
            return
        for j in self._joints:
            self._write(j, ADDR_BUS_WATCHDOG, 1, self.config.bus_watchdog_units, "Bus Watchdog")

    def _rearm(self, j: _Joint) -> None:
        self._write(j, ADDR_BUS_WATCHDOG, 1, 0, "Bus Watchdog", strict=False)
        self._write(
            j, ADDR_BUS_WATCHDOG, 1, self.config.bus_watchdog_units, "Bus Watchdog", strict=False
        )
        self.stats.watchdog_rearms += 1
        log.warning("%s: the bus watchdog had fired; re-armed", j.label())

    def _txrx(self, result: int) -> str:
        return str(self._ph.getTxRxResult(result)) or f"result {result}"

    def _write(
        self, j: _Joint, addr: int, size: int, value: int, what: str, strict: bool = True
    ) -> bool:
        """Write a register and check the status packet; DynamixelError when strict and refused."""
        data = _le(value, size)
        # a lost or garbled status packet: the write may or may not have landed, and writing
        # a register again is harmless, so it is sent again (a refusal is not retried)
        for attempt in range(self.config.write_retries + 1):
            result, error = self._ph.writeTxRx(self._port, j.id, addr, size, data)
            if result == COMM_SUCCESS:
                break
            if attempt < self.config.write_retries:
                log_limited(
                    log,
                    f"retry-{j.id}",
                    logging.INFO,
                    "%s: writing %s again: %s",
                    j.label(),
                    what,
                    self._txrx(result),
                )
        problem = None
        if result != COMM_SUCCESS:
            problem = self._txrx(result)
        elif error & 0x7F:
            problem = f"refused: {error_text(error & 0x7F)}"
        if problem is None:
            return True
        msg = f"{j.label()}: writing {what} = {value}: {problem}"
        if strict:
            raise DynamixelError(msg)
        log_limited(log, f"write-{j.id}-{addr}", logging.WARNING, "%s", msg)
        return False

    # -- the cycle --------------------------------------------------------------------------
    def _cycle(self, now: float) -> None:
        t0 = time.perf_counter()
        gap = None if self._last_cycle_t is None else now - self._last_cycle_t
        stale = gap is not None and gap > 0.5e-3 * self.config.bus_watchdog
        slow = now >= self._next_slow or self._alert or stale
        if slow:
            self._slow_read()
            self._next_slow = now + 1.0 / self.config.slow_rate
        self._write_goals()
        self._fast_read(full=slow)
        self._resetup(now)
        self._last_cycle_t = now
        dt = time.perf_counter() - t0
        st = self.stats
        st.cycles += 1
        st.last_cycle_s = dt
        st.cycle_times.append(dt)

    def _sync_read(
        self, group: Any, length: int, wait: set[int] | None = None
    ) -> tuple[dict[int, tuple[int, bytes]], set[int]]:
        """One sync read of all six: {id: (error byte, data)}, and the IDs whose reply was corrupt.

        Receiving stops when every ID in ``wait`` (default: all six) has answered, or at the
        timeout. Unlike GroupSyncRead.rxPacket, a missing or corrupt reply does not lose the
        others'.
        """
        port, ph = self._port, self._ph
        result = group.txPacket()
        if result != COMM_SUCCESS:
            port.is_using = False
            raise _PortLostError(f"sync read: {self._txrx(result)}")
        want = set(self._all_ids)
        pending = set(want if wait is None else wait)
        got: dict[int, tuple[int, bytes]] = {}
        corrupt: set[int] = set()
        if not pending:
            port.is_using = False
            return got, corrupt
        n = len(self._all_ids)
        timeout = self.config.rx_timeout_ms + port.tx_time_per_byte * (11 + length) * n
        port.setPacketTimeoutMillis(timeout)
        _wait_readable(port, timeout * 1e-3)
        for _ in range(2 * n + 2):
            if not pending:
                break
            pkt, result = ph.rxPacket(port, False)
            if result == COMM_SUCCESS:
                pid = pkt[4]
                if pid in want and (pkt[5] | pkt[6] << 8) - 4 == length:
                    got[pid] = (pkt[8], bytes(pkt[9 : 9 + length]))
                    pending.discard(pid)
            elif result == COMM_RX_TIMEOUT:
                break
            else:
                if len(pkt) > 4 and pkt[4] in want:
                    corrupt.add(pkt[4])
        port.is_using = False
        return got, corrupt

    def _slow_read(self) -> None:
        got, _ = self._sync_read(self._sr_slow, SLOW_LEN)
        self.stats.slow_reads += 1
        self._alert = False
        for j in self._joints:
            if j.id not in got:
                continue
            _, d = got[j.id]
            j.torque = d[ADDR_TORQUE - SLOW_START] == 1
            hw = d[ADDR_HW_ERROR - SLOW_START]
            if hw and hw != j.hw_error:
                log.warning(
                    "%s: hardware error 0x%02x (%s)", j.label(), hw, hardware_error_text(hw)
                )
            j.hw_error = hw
            j.voltage = _u(d, ADDR_VOLTAGE - SLOW_START, 2)
            j.temperature = d[ADDR_TEMPERATURE - SLOW_START]
            wd = d[ADDR_BUS_WATCHDOG - SLOW_START]
            if wd == 0xFF and not self.dry_run:
                self._rearm(j)

    def _faults(self) -> list[str]:
        return [f"{j.name}: {e}" for j in self._joints if (e := self._joint_error(j))]

    def _track_units(self, j: _Joint, speed: float) -> int:
        units = track_speed_to_units(speed, self._radius, j.cfg.ratio, j.cfg.direction)
        lim = j.cfg.velocity_limit
        return max(-lim, min(lim, units))

    def _flipper_ticks(self, j: _Joint, angle: float) -> int:
        lo, hi = self._flipper_range
        a = min(max(float(angle), lo), hi)
        return angle_to_ticks(a, j.cfg.zero_offset, j.cfg.direction, j.cfg.mode)

    def _write_goals(self) -> None:
        t = self._targets
        faults = self._faults()
        if faults:
            log_limited(
                log, "tracks-stopped", logging.WARNING, "tracks stopped: %s", "; ".join(faults)
            )
        stop = t is None or bool(faults)
        left = 0 if stop or t is None else self._track_units(self._tracks[0], t.track_left)
        right = 0 if stop or t is None else self._track_units(self._tracks[1], t.track_right)
        flippers = (
            None
            if t is None
            else [
                self._flipper_ticks(j, a) for j, a in zip(self._flippers, t.flippers, strict=True)
            ]
        )
        if self.dry_run:
            if t is not None:
                ok, suppressed = self._dry_log.allow("send")
                if ok:
                    log.info(
                        "dry run: would send Goal Velocity %s to ids %s, Goal Position %s to ids "
                        "%s%s",
                        [left, right],
                        [j.id for j in self._tracks],
                        flippers,
                        [j.id for j in self._flippers],
                        f" (and {suppressed} more in the last second)" if suppressed else "",
                    )
            return
        for j, units in zip(self._tracks, (left, right), strict=True):
            self._sw_tracks.changeParam(j.id, _le(units, 4))
        self._tx(self._sw_tracks)
        if flippers is not None:
            for j, ticks in zip(self._flippers, flippers, strict=True):
                self._sw_flippers.changeParam(j.id, _le(ticks, 4))
            self._tx(self._sw_flippers)

    def _tx(self, group: Any) -> None:
        result = group.txPacket()
        if result != COMM_SUCCESS:
            self._port.is_using = False
            raise _PortLostError(f"sync write: {self._txrx(result)}")

    def _fast_read(self, full: bool) -> None:
        """The 10-byte read of all six. A lost servo is waited for only when ``full`` (the slow
        cycles), so that it costs the receive timeout twice a second, not every cycle."""
        wait = None if full else {j.id for j in self._joints if not j.lost}
        got, corrupt = self._sync_read(self._sr_fast, FAST_LEN, wait)
        limit = self.config.miss_limit
        for j in self._joints:
            if j.id in got:
                err, d = got[j.id]
                j.current = to_signed(_u(d, 0, 2), 16)
                j.velocity = to_signed(_u(d, 2, 4), 32)
                j.position = to_signed(_u(d, 6, 4), 32)
                j.have_state = True
                if j.misses >= limit:
                    log.warning("%s answers again", j.label())
                j.misses = 0
                if bool(err & ERR_ALERT) != bool(j.hw_error):
                    self._alert = True  # a new hardware error, or one that cleared
            elif full or not j.lost:
                j.misses += 1
                j.miss_kind = "corrupt reply (bad CRC)" if j.id in corrupt else "no reply"
                if j.misses == limit:
                    log.warning("%s: %s for %d cycles", j.label(), j.miss_kind, j.misses)
                    j.lost = True

    def _resetup(self, now: float) -> None:
        """Set up again a servo that came back, or that has its torque off without a reason."""
        if self.dry_run:
            return
        for j in self._joints:
            if j.misses or now < j.next_setup:
                continue
            if not (j.lost or j.setup_error or (not j.torque and not j.hw_error)):
                continue
            j.next_setup = now + self.config.reconnect_period
            try:
                self._setup(j)
            except DynamixelError as exc:
                j.setup_error = str(exc)
                log_limited(log, f"setup-{j.id}", logging.WARNING, "%s", exc)
                continue
            self._write(
                j,
                ADDR_BUS_WATCHDOG,
                1,
                self.config.bus_watchdog_units,
                "Bus Watchdog",
                strict=False,
            )
            log.warning("%s set up again", j.label())

    # -- the state --------------------------------------------------------------------------
    def _joint_error(self, j: _Joint) -> str | None:
        if j.misses >= self.config.miss_limit:
            return f"id {j.id}: {j.miss_kind}"
        if j.setup_error:
            return f"id {j.id}: {j.setup_error}"
        if j.hw_error:
            return (
                f"id {j.id}: hardware error 0x{j.hw_error:02x} ({hardware_error_text(j.hw_error)})"
            )
        if not j.torque and not self.dry_run:
            return f"id {j.id}: torque off"
        return None

    def _state(self) -> BackendState:
        lost = self._port is None
        tracks = [
            0.0
            if lost
            else units_to_track_speed(j.velocity, self._radius, j.cfg.ratio, j.cfg.direction)
            for j in self._tracks
        ]
        flippers = np.array(
            [ticks_to_angle(j.position, j.cfg.zero_offset, j.cfg.direction) for j in self._flippers]
        )
        errors = tuple(None if lost else self._joint_error(j) for j in self._joints)
        error = self._error
        if not lost and all(j.misses >= self.config.miss_limit for j in self._joints):
            error = f"bus: {self.config.port}: {BUS_SILENT}"
        return BackendState(
            track_left=tracks[0],
            track_right=tracks[1],
            flippers=flippers,
            current=np.array(
                [
                    0.0 if lost else j.cfg.direction * current_to_amps(j.current)
                    for j in self._joints
                ]
            ),
            voltage=np.array([voltage_to_volts(j.voltage) for j in self._joints]),
            temperature=np.array([temperature_to_celsius(j.temperature) for j in self._joints]),
            torque_enabled=np.array([j.torque and not lost for j in self._joints], dtype=bool),
            errors=errors,
            error=error,
        )


def _wait_readable(port: Any, timeout: float) -> None:
    """Block (no CPU) until the port has bytes or ``timeout`` s pass: the SDK's receive loop
    polls without sleeping, which starves whatever must produce the bytes on a busy host."""
    ser: Any = getattr(port, "ser", None)
    try:
        fd = ser.fileno() if ser is not None else None
    except (AttributeError, ValueError):
        return
    if fd is None or ser.in_waiting:
        return
    select.select([fd], [], [], timeout)


def _warn_latency_timer(path: str) -> None:
    """Warn when an FTDI adapter's latency timer (default 16 ms) would break a 10 ms cycle."""
    try:
        name = os.path.basename(os.path.realpath(path))
    except OSError:
        return
    if not re.fullmatch(r"ttyUSB\d+", name):
        return
    timer = Path("/sys/bus/usb-serial/devices") / name / "latency_timer"
    try:
        ms = int(timer.read_text().strip())
    except (OSError, ValueError):
        return
    if ms > 1:
        log.warning(
            "%s: USB latency timer is %d ms; a 10 ms servo cycle needs 1 ms: echo 1 | sudo tee %s",
            path,
            ms,
            timer,
        )
