"""An emulated bus of DYNAMIXEL XM430 servos behind a pseudo-terminal, for tests and benchmarks.

:class:`XM430Bus` owns the master side of a pty; ``bus.port`` is the path a driver opens with
dynamixel-sdk's ``PortHandler`` (the slave, or a symlink to it). A thread answers protocol 2.0
(``services.servo_driver.dxl_protocol``) as XM430s do: ping (also broadcast), read, write,
reg write / action, reboot, sync read, sync write (no reply), bulk read, bulk write (no reply).
Packets with a bad CRC are dropped silently; an instruction for an absent ID gets no reply.

Each servo (:class:`XM430Servo`) has a 148-byte control table (addresses 0..147, the XM430's
up to Backup Ready) with the factory defaults of its model (1030 XM430-W210, 1020 XM430-W350),
and the rules of the e-Manual that a driver relies on:

- read-only items and reserved bytes refuse writes (status error 7, access), so does the EEPROM
  area (addresses < 64) while Torque Enable is 1; a refused write changes nothing;
- value checks: Goal Velocity beyond +-Velocity Limit, Goal Position outside the position limits
  (mode 3) or +-1 048 575 (mode 4) -> 6 (data limit); bad mode / baud / ID / watchdog values
  -> 4 (data range);
- Bus Watchdog (98, 20 ms units): while torque is on and the watchdog is 1..127, a bus with no
  valid instruction packet (to any ID) for longer than that makes the servo stop (velocity
  mode: Goal Velocity 0; position modes: Goal Position := Present Position), the register reads
  -1 (0xFF) and writes to the goal registers (100, 102, 104, 116) are refused with error 4
  (data range, as the e-Manual says) until 0 is written to it;
- Hardware Error Status (70): once set (:meth:`XM430Bus.set_hardware_error`), every status
  packet carries the alert bit 0x80; bits in the Shutdown mask (63, default 0x34: overheating,
  electrical shock, overload) turn the torque off and keep it off until a reboot;
- Torque Enable 0 -> 1 in a position mode sets Goal Position to Present Position;
- reboot resets the RAM area (>= 64) to its defaults and clears the errors.

Motion (``motion="internal"``), stepped on ``clock`` each time the thread wakes (every
``tick`` s and on every packet): in velocity mode the velocity follows Goal Velocity with a
first-order lag (``VELOCITY_LAG`` s) and the position integrates it; in position modes the
position moves toward Goal Position at the Velocity Limit (or the Profile Velocity if smaller);
torque off: the servo is still. The current is a crude stand-in (proportional to the velocity
error), not a motor model. With ``motion="external"`` nothing moves by itself: another model
(the simulated world) reads what the servos were told with :meth:`XM430Bus.goals` and writes
what they measure with :meth:`XM430Bus.set_present`; watchdog, errors and the table still work.

Fault injection: :meth:`drop_replies` (an ID stops answering, still obeys), :meth:`corrupt_replies`
(its replies get a bad CRC), :meth:`set_hardware_error`, :meth:`set_silent` (the whole bus
neither hears nor answers), :meth:`unplug` / :meth:`replug` (the adapter disappears and
returns: with ``link`` set, ``bus.port`` is that symlink; unplug closes the pty and removes the
link, so reads and writes on an open port fail and opening it fails; replug makes a new pty and
points the link at it).

Not modelled: Return Delay Time (replies are immediate), baud rates (a pty has none), the
servos' own sync-read chaining (on real hardware a missing servo may also silence the ones
after it in a sync read; here the others still answer), indirect addresses, fast sync/bulk read.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import threading
import time
import tty
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from services.servo_driver import dxl_protocol as dp

__all__ = [
    "ITEMS",
    "ROBOT_SERVOS",
    "TABLE_SIZE",
    "Item",
    "XM430Bus",
    "XM430Servo",
    "item",
]

log = logging.getLogger("flipper.servo_driver.emulator")

ROBOT_SERVOS: dict[int, int] = {4: 1030, 3: 1030, 6: 1020, 1: 1020, 2: 1020, 5: 1020}
"""The authors' robot: ID -> model number (tracks 4, 3: W210; flippers 6, 1, 2, 5: W350)."""

TABLE_SIZE = 148  # addresses 0..147
EEPROM_END = 64
FIRMWARE_VERSION = 48
VELOCITY_LAG = 0.02  # s, first-order lag of the velocity behind Goal Velocity
TICKS_PER_S_PER_UNIT = 0.229 / 60.0 * 4096.0  # position ticks per s per velocity unit
CURRENT_PER_VELOCITY_ERROR = 2.0  # current units per velocity unit of error (a stand-in)
PARTIAL_TIMEOUT = 0.05  # s of silence after which an incomplete packet is dropped
EXTENDED_LIMIT = 1_048_575


@dataclass(frozen=True)
class Item:
    """A control table item: address, size (bytes), writable, signed, and its EEPROM default."""

    name: str
    addr: int
    size: int
    writable: bool
    signed: bool = False
    default: int = 0


ITEMS: tuple[Item, ...] = (
    Item("model_number", 0, 2, False),
    Item("model_information", 2, 4, False),
    Item("firmware_version", 6, 1, False, default=FIRMWARE_VERSION),
    Item("id", 7, 1, True, default=1),
    Item("baud_rate", 8, 1, True, default=1),
    Item("return_delay_time", 9, 1, True, default=250),
    Item("drive_mode", 10, 1, True),
    Item("operating_mode", 11, 1, True, default=3),
    Item("secondary_id", 12, 1, True, default=255),
    Item("protocol_type", 13, 1, True, default=2),
    Item("homing_offset", 20, 4, True, True),
    Item("moving_threshold", 24, 4, True, default=10),
    Item("temperature_limit", 31, 1, True, default=80),
    Item("max_voltage_limit", 32, 2, True, default=160),
    Item("min_voltage_limit", 34, 2, True, default=95),
    Item("pwm_limit", 36, 2, True, default=885),
    Item("current_limit", 38, 2, True, default=1193),
    Item("velocity_limit", 44, 4, True, default=200),
    Item("max_position_limit", 48, 4, True, default=4095),
    Item("min_position_limit", 52, 4, True, default=0),
    Item("startup_configuration", 60, 1, True),
    Item("shutdown", 63, 1, True, default=0x34),
    Item("torque_enable", 64, 1, True),
    Item("led", 65, 1, True),
    Item("status_return_level", 68, 1, True, default=2),
    Item("registered_instruction", 69, 1, False),
    Item("hardware_error_status", 70, 1, False),
    Item("velocity_i_gain", 76, 2, True, default=1920),
    Item("velocity_p_gain", 78, 2, True, default=100),
    Item("position_d_gain", 80, 2, True),
    Item("position_i_gain", 82, 2, True),
    Item("position_p_gain", 84, 2, True, default=800),
    Item("feedforward_2nd_gain", 88, 2, True),
    Item("feedforward_1st_gain", 90, 2, True),
    Item("bus_watchdog", 98, 1, True, True),
    Item("goal_pwm", 100, 2, True, True),
    Item("goal_current", 102, 2, True, True),
    Item("goal_velocity", 104, 4, True, True),
    Item("profile_acceleration", 108, 4, True),
    Item("profile_velocity", 112, 4, True),
    Item("goal_position", 116, 4, True, True),
    Item("realtime_tick", 120, 2, False),
    Item("moving", 122, 1, False),
    Item("moving_status", 123, 1, False),
    Item("present_pwm", 124, 2, False, True),
    Item("present_current", 126, 2, False, True),
    Item("present_velocity", 128, 4, False, True),
    Item("present_position", 132, 4, False, True),
    Item("velocity_trajectory", 136, 4, False, True),
    Item("position_trajectory", 140, 4, False, True),
    Item("present_input_voltage", 144, 2, False, default=120),
    Item("present_temperature", 146, 1, False, default=30),
    Item("backup_ready", 147, 1, False),
)
_BY_NAME = {it.name: it for it in ITEMS}
_OWNER: list[Item | None] = [None] * TABLE_SIZE
for _it in ITEMS:
    for _a in range(_it.addr, _it.addr + _it.size):
        _OWNER[_a] = _it
GOAL_ITEMS = frozenset(("goal_pwm", "goal_current", "goal_velocity", "goal_position"))
MODEL_DEFAULTS: dict[int, dict[str, int]] = {
    1030: {"velocity_limit": 330},  # XM430-W210
    1020: {"velocity_limit": 200},  # XM430-W350
}


def item(name: str) -> Item:
    """The control table item called ``name`` (KeyError when there is none)."""
    return _BY_NAME[name]


class XM430Servo:
    """One servo: its control table and its motion state. Not thread-safe (the bus locks).

    Times ``now`` are the bus clock's seconds.
    """

    def __init__(self, dxl_id: int, model: int, baud_code: int = 1, now: float = 0.0) -> None:
        if not 0 <= dxl_id <= dp.MAX_ID:
            raise ValueError(f"id must be 0..{dp.MAX_ID}, got {dxl_id}")
        self.model = model
        self.table = bytearray(TABLE_SIZE)
        for it in ITEMS:
            self._put(it, it.default)
        for name, value in MODEL_DEFAULTS.get(model, {}).items():
            self.set(name, value)
        self.set("model_number", model)
        self.set("id", dxl_id)
        self.set("baud_rate", baud_code)
        self.position = 2048.0  # ticks
        self.velocity = 0.0  # units
        self.current = 0.0  # units
        self.watchdog_error = False
        self.shutdown_error = False
        self.last_packet_t = now
        self.last_step_t = now
        self.registered: tuple[int, bytes] | None = None
        self.set("goal_position", 2048)
        self._store_presents()

    # -- table access -------------------------------------------------------------------------
    def _put(self, it: Item, value: int) -> None:
        v = int(value)
        if it.signed and v < 0:
            v += 1 << (8 * it.size)
        self.table[it.addr : it.addr + it.size] = (v & ((1 << (8 * it.size)) - 1)).to_bytes(
            it.size, "little"
        )

    def get(self, name: str) -> int:
        """An item's value (signed items as signed)."""
        it = _BY_NAME[name]
        return int.from_bytes(self.table[it.addr : it.addr + it.size], "little", signed=it.signed)

    def set(self, name: str, value: int) -> None:
        """Set an item directly, without the servo's checks (for emulator setup and tests)."""
        self._put(_BY_NAME[name], value)

    @property
    def id(self) -> int:
        return self.table[7]

    @property
    def torque(self) -> bool:
        return self.table[64] == 1

    @property
    def hardware_error(self) -> int:
        return self.table[70]

    def status_error(self, code: int = 0) -> int:
        """The error byte of a status packet: ``code`` plus the alert bit on hardware error."""
        return code | (dp.ERR_ALERT if self.hardware_error else 0)

    # -- instructions -------------------------------------------------------------------------
    def read(self, addr: int, length: int) -> tuple[int, bytes]:
        """(error code, data) of a read of ``length`` bytes at ``addr``."""
        if length < 1 or addr < 0 or addr + length > TABLE_SIZE:
            return dp.ERR_ACCESS, b""
        return 0, bytes(self.table[addr : addr + length])

    def write(self, addr: int, data: bytes, now: float) -> int:
        """Write ``data`` at ``addr`` as the servo would: 0, or the error code (nothing written)."""
        end = addr + len(data)
        if not data or addr < 0 or end > TABLE_SIZE:
            return dp.ERR_ACCESS
        covered: list[Item] = []
        for a in range(addr, end):
            owner = _OWNER[a]
            if owner is None or not owner.writable:
                return dp.ERR_ACCESS
            if not covered or covered[-1] is not owner:
                covered.append(owner)
        if addr < EEPROM_END and self.torque:
            return dp.ERR_ACCESS
        new = bytearray(self.table)
        new[addr:end] = data

        def value(name: str) -> int:
            it = _BY_NAME[name]
            return int.from_bytes(new[it.addr : it.addr + it.size], "little", signed=it.signed)

        names = {it.name for it in covered}
        if names & GOAL_ITEMS and self.watchdog_error:
            return dp.ERR_DATA_RANGE
        if "bus_watchdog" in names and not 0 <= value("bus_watchdog") <= 127:
            return dp.ERR_DATA_RANGE
        if "operating_mode" in names and value("operating_mode") not in (0, 1, 3, 4, 5, 16):
            return dp.ERR_DATA_RANGE
        if "baud_rate" in names and not 0 <= value("baud_rate") <= 7:
            return dp.ERR_DATA_RANGE
        if "id" in names and not 0 <= value("id") <= dp.MAX_ID:
            return dp.ERR_DATA_RANGE
        if "torque_enable" in names and value("torque_enable") not in (0, 1):
            return dp.ERR_DATA_RANGE
        if "status_return_level" in names and value("status_return_level") > 2:
            return dp.ERR_DATA_RANGE
        if "velocity_limit" in names and not 0 <= value("velocity_limit") <= 1023:
            return dp.ERR_DATA_RANGE
        for lim in ("max_position_limit", "min_position_limit"):
            if lim in names and not 0 <= value(lim) <= 4095:
                return dp.ERR_DATA_RANGE
        if "goal_velocity" in names and abs(value("goal_velocity")) > value("velocity_limit"):
            return dp.ERR_DATA_LIMIT
        if "goal_position" in names:
            g = value("goal_position")
            mode = value("operating_mode")
            if mode == 3 and not value("min_position_limit") <= g <= value("max_position_limit"):
                return dp.ERR_DATA_LIMIT
            if mode == 4 and not -EXTENDED_LIMIT <= g <= EXTENDED_LIMIT:
                return dp.ERR_DATA_LIMIT
        if "torque_enable" in names and value("torque_enable") == 1 and self.shutdown_error:
            return dp.ERR_RESULT_FAIL
        torque_on = "torque_enable" in names and not self.torque and value("torque_enable") == 1
        self.table[:] = new
        if torque_on and self.get("operating_mode") in (3, 4, 5):
            self.set("goal_position", int(round(self.position)))
        if "bus_watchdog" in names:
            if self.get("bus_watchdog") == 0:
                self.watchdog_error = False
            self.last_packet_t = now
        return 0

    def reboot(self, now: float) -> None:
        """Restart: the RAM area back to its defaults, errors cleared, the motor still."""
        for it in ITEMS:
            if it.addr >= EEPROM_END and it.writable:
                self._put(it, it.default)
        self.table[69] = 0
        self.table[70] = 0
        self.watchdog_error = False
        self.shutdown_error = False
        self.registered = None
        self.velocity = 0.0
        self.current = 0.0
        if self.get("operating_mode") == 4:
            self.position = math.fmod(self.position, 4096.0) % 4096.0
        self.set("goal_position", int(round(self.position)))
        self.last_packet_t = now
        self._store_presents()

    def set_hardware_error(self, bits: int) -> None:
        """Set Hardware Error Status; bits in the Shutdown mask turn the torque off."""
        self.table[70] = bits & 0xFF
        if bits & self.table[63]:
            self.shutdown_error = True
            self.table[64] = 0
        elif bits == 0:
            self.shutdown_error = False

    # -- time ---------------------------------------------------------------------------------
    def check_watchdog(self, now: float) -> bool:
        """Fire the bus watchdog if the bus has been quiet too long; True when it fired now."""
        wd = self.get("bus_watchdog")
        if self.watchdog_error or not self.torque or not 1 <= wd <= 127:
            return False
        if now - self.last_packet_t <= wd * 0.020:
            return False
        self.watchdog_error = True
        self.set("bus_watchdog", -1)
        self.set("goal_velocity", 0)
        self.set("goal_position", int(round(self.position)))
        return True

    @property
    def stopped(self) -> bool:
        """True when the servo holds still by itself: torque off, watchdog or shutdown error."""
        return not self.torque or self.watchdog_error or self.shutdown_error

    def step(self, now: float, external: bool = False) -> None:
        """Advance the motion model to ``now`` (internal motion) and refresh the table."""
        dt = now - self.last_step_t
        self.last_step_t = now
        if dt > 0 and not external:
            self._move(dt)
        self.set("realtime_tick", int(now * 1000.0) % 32768)
        self._store_presents()

    def _move(self, dt: float) -> None:
        mode = self.get("operating_mode")
        old_v = self.velocity
        if not self.torque:
            self.velocity = 0.0
            target_v = 0.0
        elif mode == 1:
            target_v = 0.0 if self.watchdog_error else float(self.get("goal_velocity"))
            self.velocity += (target_v - self.velocity) * (1.0 - math.exp(-dt / VELOCITY_LAG))
            self.position += self.velocity * TICKS_PER_S_PER_UNIT * dt
        elif mode in (3, 4, 5):
            vmax = self.get("velocity_limit") or 1023
            profile = self.get("profile_velocity")
            if 0 < profile < vmax:
                vmax = profile
            goal = float(self.get("goal_position"))
            step = vmax * TICKS_PER_S_PER_UNIT * dt
            err = goal - self.position
            moved = max(-step, min(step, err))
            self.position += moved
            self.velocity = moved / (TICKS_PER_S_PER_UNIT * dt)
            target_v = self.velocity
        else:
            target_v = self.velocity
        limit = self.get("current_limit")
        cur = CURRENT_PER_VELOCITY_ERROR * (target_v - old_v) + 0.1 * self.velocity
        self.current = max(-limit, min(limit, cur)) if self.torque else 0.0

    def _store_presents(self) -> None:
        self.set("present_position", max(-(2**31), min(2**31 - 1, int(round(self.position)))))
        self.set("present_velocity", int(round(self.velocity)))
        self.set("present_current", max(-32768, min(32767, int(round(self.current)))))
        moving = abs(self.velocity) > self.get("moving_threshold")
        self.table[122] = 1 if moving else 0


@dataclass
class _Faults:
    drop: bool = False
    drop_next: int = 0  # this many of the next status packets are lost
    corrupt: bool = False


class XM430Bus:
    """A bus of emulated XM430s on a pty; see the module docstring.

    ``servos`` maps ID -> model number (default :data:`ROBOT_SERVOS`). ``link``: a symlink path
    that ``port`` will be (needed for :meth:`replug`). ``clock`` gives the motion model's and
    the watchdog's seconds. Thread-safe: the I/O thread and callers share one lock.
    Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        servos: Mapping[int, int] | None = None,
        *,
        link: str | os.PathLike[str] | None = None,
        motion: Literal["internal", "external"] = "internal",
        clock: Callable[[], float] = time.monotonic,
        tick: float = 0.002,
        baud_code: int = 6,
    ) -> None:
        if motion not in ("internal", "external"):
            raise ValueError(f"motion must be 'internal' or 'external', got {motion!r}")
        self.motion = motion
        self._clock = clock
        self._tick = tick
        self._lock = threading.RLock()
        now = clock()
        self._servos: dict[int, XM430Servo] = {}
        for dxl_id, model in (ROBOT_SERVOS if servos is None else servos).items():
            self._servos[dxl_id] = XM430Servo(dxl_id, model, baud_code, now)
        self._faults: dict[int, _Faults] = {}
        self._silent = False
        self._stream = dp.PacketStream()
        self._last_rx_t = now
        self._packets = 0
        self._bad = 0
        self._ignored = 0
        self._by_instruction: dict[int, int] = {}
        self._packet_cv = threading.Condition(self._lock)
        self._link = Path(link) if link is not None else None
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_name = ""
        self._ops: list[tuple[Callable[[], None], threading.Event]] = []
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._stop = False
        self._open_pty()
        self._thread = threading.Thread(target=self._run, name="xm430-bus", daemon=True)
        self._thread.start()

    # -- the pty ------------------------------------------------------------------------------
    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._slave_name = os.ttyname(slave)
        self._stream.drop_partial()
        if self._link is not None:
            tmp = self._link.with_name(self._link.name + ".tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            os.symlink(self._slave_name, tmp)
            os.replace(tmp, self._link)

    def _close_pty(self) -> None:
        if self._link is not None:
            with contextlib.suppress(FileNotFoundError):
                self._link.unlink()
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None

    @property
    def port(self) -> str:
        """The path to open: the symlink when ``link`` was given, else the pty's slave."""
        return str(self._link) if self._link is not None else self._slave_name

    @property
    def plugged(self) -> bool:
        return self._master is not None

    def _in_thread(self, fn: Callable[[], None], timeout: float = 2.0) -> None:
        done = threading.Event()
        with self._lock:
            self._ops.append((fn, done))
        os.write(self._wake_w, b"x")
        if not done.wait(timeout):
            raise RuntimeError("the emulator thread did not answer")

    def unplug(self) -> None:
        """The adapter disappears: the pty closes (an open port fails), the symlink goes."""
        self._in_thread(self._close_pty)

    def replug(self) -> None:
        """The adapter returns: a new pty, the symlink pointing at it (needs ``link``)."""
        if self._link is None:
            raise RuntimeError("replug needs a bus made with link=...: a pty cannot reappear")

        def op() -> None:
            if self._master is None:
                self._open_pty()

        self._in_thread(op)

    def close(self) -> None:
        """Stop the thread and close the pty (idempotent)."""
        if self._stop:
            return
        self._stop = True
        os.write(self._wake_w, b"x")
        self._thread.join(timeout=2.0)
        self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> XM430Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop:
            fds = [self._wake_r] if self._master is None else [self._wake_r, self._master]
            try:
                ready, _, _ = select.select(fds, [], [], self._tick)
            except (OSError, ValueError):
                ready = []
            if self._wake_r in ready:
                with contextlib.suppress(BlockingIOError):
                    os.read(self._wake_r, 4096)
            with self._lock:
                ops, self._ops = self._ops, []
            for fn, done in ops:
                try:
                    fn()
                finally:
                    done.set()
            data = b""
            master = self._master
            if master is not None and master in ready:
                try:
                    data = os.read(master, 4096)
                except (BlockingIOError, InterruptedError):
                    data = b""
                except OSError:
                    data = b""  # no slave open at the moment
            now = self._clock()
            with self._lock:
                self._step_locked(now)
                replies = self._receive_locked(data, now) if data else []
                if not data and self._stream.pending and now - self._last_rx_t > PARTIAL_TIMEOUT:
                    self._stream.drop_partial()
            if replies and master is not None:
                out = b"".join(replies)
                with contextlib.suppress(OSError):
                    os.write(master, out)  # non-blocking: a full buffer loses replies

    def _step_locked(self, now: float) -> None:
        external = self.motion == "external"
        for s in self._servos.values():
            s.step(now, external)
            if s.check_watchdog(now):
                log.info("emulated servo %d: bus watchdog fired", s.id)

    def step(self) -> None:
        """Advance the motion model and the watchdogs to the clock's now (the thread does too)."""
        with self._lock:
            self._step_locked(self._clock())

    def _receive_locked(self, data: bytes, now: float) -> list[bytes]:
        self._last_rx_t = now
        if self._silent:
            self._stream.drop_partial()
            self._ignored += len(data)
            return []
        replies: list[bytes] = []
        for item_ in self._stream.feed(data):
            if isinstance(item_, dp.PacketError):
                self._bad += 1
                continue
            if item_.is_status:
                continue
            self._packets += 1
            self._by_instruction[item_.instruction] = (
                self._by_instruction.get(item_.instruction, 0) + 1
            )
            for s in self._servos.values():
                s.last_packet_t = now
            for dxl_id, frame in self._handle(item_, now):
                faults = self._faults.get(dxl_id)
                if faults is not None and faults.drop:
                    continue
                if faults is not None and faults.drop_next > 0:
                    faults.drop_next -= 1
                    continue
                if faults is not None and faults.corrupt:
                    frame = frame[:-1] + bytes(((frame[-1] ^ 0x5A) & 0xFF,))
                replies.append(frame)
        self._packet_cv.notify_all()
        return replies

    # -- instruction handling (pure given the servos; the bus lock is held) ----------------------
    def _targets(self, dxl_id: int) -> list[XM430Servo]:
        if dxl_id == dp.BROADCAST_ID:
            return [self._servos[k] for k in sorted(self._servos)]
        s = self._servos.get(dxl_id)
        return [s] if s is not None else []

    def _rekey(self) -> None:
        self._servos = {s.id: s for s in self._servos.values()}

    def handle(self, packet: dp.Packet, now: float | None = None) -> list[tuple[int, bytes]]:
        """The status packets (id, frame) the servos send for an instruction ``packet``."""
        with self._lock:
            return self._handle(packet, self._clock() if now is None else now)

    def _handle(self, pkt: dp.Packet, now: float) -> list[tuple[int, bytes]]:
        inst, p, bcast = pkt.instruction, pkt.params, pkt.id == dp.BROADCAST_ID
        out: list[tuple[int, bytes]] = []

        def reply(
            s: XM430Servo, code: int = 0, params: bytes = b"", level: int = 2, as_id: int = -1
        ) -> None:
            if s.table[68] >= level:
                rid = s.id if as_id < 0 else as_id
                out.append((rid, dp.build_status(rid, s.status_error(code), params)))

        if inst == dp.INST_PING:
            for s in self._targets(pkt.id):
                params = bytes((s.model & 0xFF, s.model >> 8, s.table[6]))
                out.append((s.id, dp.build_status(s.id, s.status_error(), params)))
        elif inst == dp.INST_READ:
            if bcast:
                return out
            for s in self._targets(pkt.id):
                if len(p) != 4:
                    reply(s, dp.ERR_DATA_LENGTH, level=1)
                    continue
                code, data = s.read(p[0] | p[1] << 8, p[2] | p[3] << 8)
                reply(s, code, data, level=1)
        elif inst in (dp.INST_WRITE, dp.INST_REG_WRITE):
            for s in self._targets(pkt.id):
                if len(p) < 3:
                    if not bcast:
                        reply(s, dp.ERR_DATA_LENGTH)
                    continue
                addr = p[0] | p[1] << 8
                old_id = s.id  # a new ID takes effect after the status packet
                if inst == dp.INST_WRITE:
                    code = s.write(addr, bytes(p[2:]), now)
                else:
                    s.registered = (addr, bytes(p[2:]))
                    s.table[69] = 1
                    code = 0
                if not bcast:
                    reply(s, code, as_id=old_id)
            self._rekey()
        elif inst == dp.INST_ACTION:
            for s in self._targets(pkt.id):
                code = 0
                if s.registered is not None:
                    code = s.write(*s.registered, now)
                    s.registered = None
                    s.table[69] = 0
                if not bcast:
                    reply(s, code)
            self._rekey()
        elif inst == dp.INST_REBOOT:
            for s in self._targets(pkt.id):
                if not bcast:
                    reply(s)
                s.reboot(now)
        elif inst in (dp.INST_SYNC_READ, dp.INST_SYNC_WRITE):
            if not bcast or len(p) < 4:
                return out
            addr, length = p[0] | p[1] << 8, p[2] | p[3] << 8
            rest = p[4:]
            if inst == dp.INST_SYNC_READ:
                for dxl_id in rest:
                    srv = self._servos.get(dxl_id)
                    if srv is not None:
                        code, data = srv.read(addr, length)
                        reply(srv, code, data, level=1)
            else:
                block = 1 + length
                if length < 1 or len(rest) % block:
                    return out
                for k in range(0, len(rest), block):
                    srv = self._servos.get(rest[k])
                    if srv is not None:
                        srv.write(addr, bytes(rest[k + 1 : k + block]), now)
                self._rekey()
        elif inst == dp.INST_BULK_READ:
            if not bcast or len(p) % 5:
                return out
            for k in range(0, len(p), 5):
                srv = self._servos.get(p[k])
                if srv is not None:
                    addr, length = p[k + 1] | p[k + 2] << 8, p[k + 3] | p[k + 4] << 8
                    code, data = srv.read(addr, length)
                    reply(srv, code, data, level=1)
        elif inst == dp.INST_BULK_WRITE:
            if not bcast:
                return out
            k = 0
            while k + 5 <= len(p):
                dxl_id, addr, length = p[k], p[k + 1] | p[k + 2] << 8, p[k + 3] | p[k + 4] << 8
                data = bytes(p[k + 5 : k + 5 + length])
                k += 5 + length
                srv = self._servos.get(dxl_id)
                if srv is not None and len(data) == length:
                    srv.write(addr, data, now)
            self._rekey()
        else:
            if not bcast:
                for s in self._targets(pkt.id):
                    reply(s, dp.ERR_INSTRUCTION)
        return out

    # -- inspection and the external motion hook -------------------------------------------------
    def ids(self) -> list[int]:
        with self._lock:
            return sorted(self._servos)

    def servo(self, dxl_id: int) -> XM430Servo:
        """The servo object (mutate it only inside ``with bus.locked():``)."""
        with self._lock:
            return self._servos[dxl_id]

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        """Hold the bus lock (e.g. to change several servos at one instant)."""
        with self._lock:
            yield

    def register(self, dxl_id: int, name: str) -> int:
        """A control table item's current value (signed items signed), e.g. 'bus_watchdog'."""
        with self._lock:
            return self._servos[dxl_id].get(name)

    def set_register(self, dxl_id: int, name: str, value: int) -> None:
        """Set an item directly, bypassing the servo's checks (test setup)."""
        with self._lock:
            self._servos[dxl_id].set(name, value)
            self._rekey()

    def goals(self, dxl_id: int) -> dict[str, Any]:
        """What the servo has been told (raw register units), for a model that owns the motor.

        Keys: torque_enabled, operating_mode, goal_velocity (0.229 rpm units), goal_position
        (ticks), goal_current (2.69 mA units), velocity_limit, profile_velocity,
        profile_acceleration, stopped (True: hold still: torque off, watchdog or shutdown),
        watchdog_error, hardware_error (register 70).
        """
        with self._lock:
            s = self._servos[dxl_id]
            return {
                "torque_enabled": s.torque,
                "operating_mode": s.get("operating_mode"),
                "goal_velocity": s.get("goal_velocity"),
                "goal_position": s.get("goal_position"),
                "goal_current": s.get("goal_current"),
                "velocity_limit": s.get("velocity_limit"),
                "profile_velocity": s.get("profile_velocity"),
                "profile_acceleration": s.get("profile_acceleration"),
                "stopped": s.stopped,
                "watchdog_error": s.watchdog_error,
                "hardware_error": s.hardware_error,
            }

    def set_present(
        self,
        dxl_id: int,
        *,
        position: float | None = None,
        velocity: float | None = None,
        current: float | None = None,
        voltage: float | None = None,
        temperature: float | None = None,
    ) -> None:
        """Set what the servo measures, in register units: position ticks, velocity 0.229 rpm
        units, current 2.69 mA units, voltage 0.1 V units, temperature deg C."""
        with self._lock:
            s = self._servos[dxl_id]
            if position is not None:
                s.position = float(position)
            if velocity is not None:
                s.velocity = float(velocity)
            if current is not None:
                s.current = float(current)
            if voltage is not None:
                s.set("present_input_voltage", int(round(voltage)))
            if temperature is not None:
                s.set("present_temperature", int(round(temperature)))
            s._store_presents()

    # -- faults -------------------------------------------------------------------------------
    def drop_replies(self, dxl_id: int, on: bool = True) -> None:
        """The servo stops answering (it still hears and obeys instructions)."""
        with self._lock:
            self._faults.setdefault(dxl_id, _Faults()).drop = on

    def drop_next_replies(self, dxl_id: int, n: int = 1) -> None:
        """The servo's next ``n`` status packets are lost (it still obeys the instructions)."""
        with self._lock:
            self._faults.setdefault(dxl_id, _Faults()).drop_next = n

    def corrupt_replies(self, dxl_id: int, on: bool = True) -> None:
        """The servo's status packets arrive with a bad CRC."""
        with self._lock:
            self._faults.setdefault(dxl_id, _Faults()).corrupt = on

    def set_hardware_error(self, dxl_id: int, bits: int) -> None:
        """Set Hardware Error Status (bits: 0 voltage, 2 heat, 3 encoder, 4 shock, 5 overload)."""
        with self._lock:
            self._servos[dxl_id].set_hardware_error(bits)

    def set_silent(self, on: bool = True) -> None:
        """The whole bus neither hears nor answers (e.g. the servos' power is off)."""
        with self._lock:
            self._silent = on

    def add_servo(self, dxl_id: int, model: int) -> None:
        with self._lock:
            self._servos[dxl_id] = XM430Servo(dxl_id, model, 6, self._clock())

    def remove_servo(self, dxl_id: int) -> None:
        with self._lock:
            del self._servos[dxl_id]

    # -- counters -----------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Counters: valid instruction packets, bad packets, packets by instruction code,
        bytes ignored while silent."""
        with self._lock:
            return {
                "packets": self._packets,
                "bad_packets": self._bad,
                "ignored_bytes": self._ignored,
                "by_instruction": dict(self._by_instruction),
            }

    def wait_packets(self, count: int, timeout: float = 2.0) -> bool:
        """Wait until at least ``count`` valid instruction packets have been handled in all."""
        with self._packet_cv:
            return self._packet_cv.wait_for(lambda: self._packets >= count, timeout)
