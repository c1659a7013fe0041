"""The simulated world stepped in a process of its own, so that its physics never holds the
interpreter the mocap clock needs.

A world step (the quasi-static rest solve, or MuJoCo) runs 1-2 ms of numpy and C calls that
keep Python's global interpreter lock: in the sim service's own process the clock thread,
waking for a tick, waited for it whatever the switch interval (measured: the clock's wake-up
lateness p99 0.35-0.42 ms alone, 1.44-1.50 ms beside a thread stepping the world at 100 Hz),
and every mocap frame, so every pose and command downstream, carried that jitter. A real
motion-capture system is clocked by its own hardware, not by the robot's physics.

:class:`ProcessWorld` is a :class:`services.sim.world.World` whose steps are done by a child
process (``multiprocessing``, started by ``spawn``: never a fork of a process with a Zenoh
session, ``ZENOH.md``), one request and one reply per step over a pipe: while it steps, the
caller waits in a system call, without the interpreter lock. The child builds the world
itself from the same ``SimConfig`` (:func:`make_world`), so both are the same world; it runs
under the normal scheduler (as the in-process physics thread does), ignores SIGINT and
SIGTERM (its parent stops it) and ends when its parent goes away (the pipe closes).

Errors are not swallowed: a :class:`WorldError` in the child is raised by ``step`` in the
parent (the robot left the world, as in process); a child that fails to build its world,
crashes or dies makes the parent raise :class:`WorldProcessError` with the child's message or
exit code.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import signal
import traceback
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.sim.world import JointState, QuasiStaticWorld, World, WorldError
from shared.deployment import SimConfig
from shared.elevation import ElevationMap
from shared.inflation import inflate_map
from shared.maps import load_map
from shared.robot import RobotModel, load_robot
from shared.scheduling import spawning_background
from shared.service import setup_logging

log = logging.getLogger("flipper.sim")

FloatArray = NDArray[np.float64]
START_TIMEOUT = 120.0  # s: the child's imports and its world (a MuJoCo model, a large map)


class WorldProcessError(RuntimeError):
    """The world's process failed to start, crashed or died; the message says how."""


def sim_map(sc: SimConfig) -> ElevationMap:
    """The world's terrain: ``[sim] map`` over the extent of its start and 1.5 m ahead."""
    return load_map(sc.map, (sc.start[0], sc.start[1]), (sc.start[0] + 1.5, sc.start[1]))


def make_world(sc: SimConfig, emap: ElevationMap, robot: RobotModel) -> World:
    """The world of ``[sim] physics`` on ``emap``, the robot at ``[sim] start``."""
    x, y, yaw = sc.start
    flippers = np.array(sc.start_flippers)
    if sc.physics == "mujoco":
        from services.sim.mjcf import physics_settings
        from services.sim.mujoco_world import MujocoWorld

        world = MujocoWorld(emap, robot, sc, physics_settings(sc), x, y, yaw, flippers)
        log.info(
            "MuJoCo physics: friction %g, timestep %g s, height field %g m, %d geoms",
            sc.friction,
            sc.physics_timestep,
            world.terrain.resolution,
            world.model.ngeom,
        )
        return world
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    return QuasiStaticWorld(inflated, robot, sc, x, y, yaw, flippers)


@dataclass(frozen=True)
class _Snapshot:
    """What the parent reads of the world between steps."""

    q: FloatArray
    flippers: FloatArray
    joints: JointState
    position: FloatArray
    quat: FloatArray


def _snapshot(world: World) -> _Snapshot:
    position, quat = world.mocap()
    return _Snapshot(
        np.array(world.q, dtype=np.float64),
        np.array(world.flippers, dtype=np.float64),
        world.joint_state(),
        np.array(position, dtype=np.float64),
        np.array(quat, dtype=np.float64),
    )


def _serve(conn: Connection, sc: SimConfig, log_level: int) -> None:
    """The child: build the world, then answer step requests until told to stop or the
    parent goes away."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    setup_logging(logging.getLevelName(log_level))
    try:
        robot = load_robot(sc.robot)
        emap = sim_map(sc)
        world = make_world(sc, emap, robot)
    except Exception as exc:  # noqa: BLE001 - every failure goes to the parent, which raises
        conn.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", emap.source, _snapshot(world)))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # the parent is gone
        if msg[0] == "stop":
            return
        _, dt, left, right, flippers = msg
        try:
            world.step(dt, left, right, flippers)
        except WorldError as exc:
            conn.send(("world_error", str(exc)))
            continue
        except Exception:  # noqa: BLE001 - a crash goes to the parent, which raises
            conn.send(("crashed", traceback.format_exc()))
            return
        conn.send(("state", _snapshot(world)))


class ProcessWorld:
    """A :class:`World` stepped in a child process (see the module's docstring)."""

    def __init__(self, sc: SimConfig, start_timeout: float = START_TIMEOUT) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve,
            args=(child, sc, logging.getLogger().getEffectiveLevel()),
            name="flipper-sim-world",
            daemon=True,
        )
        # the physics is not the control path: the child starts at the normal policy, on the
        # background CPUs ([scheduling]), and so do the threads its imports start
        with spawning_background():
            self._proc.start()
        child.close()
        try:
            if not self._conn.poll(start_timeout):
                raise WorldProcessError(f"the world's process did not start in {start_timeout:g} s")
            reply = self._recv()
            if reply[0] != "ready":
                raise WorldProcessError(
                    f"the world's process could not build the world: {reply[1]}"
                )
        except BaseException:
            self.close()
            raise
        self.source: str = reply[1]
        self._snap: _Snapshot = reply[2]

    def _recv(self) -> Any:
        try:
            return self._conn.recv()
        except (EOFError, OSError):
            raise self._died() from None

    def _died(self) -> WorldProcessError:
        self._proc.join(timeout=1.0)
        return WorldProcessError(f"the world's process died (exit code {self._proc.exitcode})")

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    @property
    def q(self) -> FloatArray:
        return self._snap.q

    @property
    def flippers(self) -> FloatArray:
        return self._snap.flippers

    def joint_state(self) -> JointState:
        return self._snap.joints

    def mocap(self) -> tuple[FloatArray, FloatArray]:
        return self._snap.position, self._snap.quat

    def step(
        self,
        dt: float,
        track_left_cmd: float,
        track_right_cmd: float,
        flipper_cmd: ArrayLike | None = None,
    ) -> None:
        """One world step in the child; the caller waits for it without the interpreter
        lock. Raises WorldError as the world does, WorldProcessError when the child fails."""
        fl = None if flipper_cmd is None else np.asarray(flipper_cmd, dtype=np.float64)
        try:
            self._conn.send(("step", float(dt), float(track_left_cmd), float(track_right_cmd), fl))
        except (BrokenPipeError, OSError):
            raise self._died() from None
        reply = self._recv()
        if reply[0] == "world_error":
            raise WorldError(reply[1])
        if reply[0] == "crashed":
            raise WorldProcessError(f"the world's process crashed:\n{reply[1]}")
        self._snap = reply[1]

    def close(self) -> None:
        """Stop the child (at once if it does not stop when asked)."""
        if self._proc.is_alive():
            with contextlib.suppress(BrokenPipeError, OSError):  # already gone: joined below
                self._conn.send(("stop",))
            self._proc.join(timeout=2.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(timeout=2.0)
        self._conn.close()
