"""The world stepped in its own process (``services.sim.world_process.ProcessWorld``) is the
same world as in process, raises what it raises, and never outlives its parent."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from services.sim.world import World, WorldError
from services.sim.world_process import ProcessWorld, WorldProcessError, make_world, sim_map
from shared.deployment import SimConfig
from shared.robot import load_robot

SPEED = 0.3  # m/s: off the map's far edge in a few hundred steps


def _commands(n: int, seed: int = 7) -> list[tuple[float, float, float, np.ndarray | None]]:
    rng = np.random.default_rng(seed)
    out: list[tuple[float, float, float, np.ndarray | None]] = []
    for k in range(n):
        fl = None if k % 5 == 0 else rng.uniform(-0.6, 0.6, 4)
        out.append((float(rng.uniform(0.005, 0.05)), SPEED, SPEED * rng.uniform(0.8, 1.0), fl))
    return out


def _run(
    world: World, cmds: list[tuple[float, float, float, np.ndarray | None]]
) -> list[tuple[object, ...]]:
    """The states after each step, and the step at which the world ended (or None)."""
    states: list[tuple[object, ...]] = []
    for k, (dt, left, right, fl) in enumerate(cmds):
        try:
            world.step(dt, left, right, fl)
        except WorldError as exc:
            return states + [("ended", k, str(exc))]
        pos, quat = world.mocap()
        js = world.joint_state()
        states.append(
            (world.q.copy(), world.flippers.copy(), pos, quat, js.track_speeds, js.flippers)
        )
    return states


def test_the_same_steps_give_the_same_world_and_the_same_end() -> None:
    sc = SimConfig(map="step:angle=20")
    here = make_world(sc, sim_map(sc), load_robot(sc.robot))
    there = ProcessWorld(sc)
    try:
        np.testing.assert_array_equal(there.q, here.q)
        cmds = _commands(400)
        a, b = _run(here, cmds), _run(there, cmds)
        assert a[-1][0] == "ended", "the commands should drive the robot off the map"
        assert len(a) == len(b) and a[-1] == b[-1]
        for sa, sb in zip(a[:-1], b[:-1], strict=True):
            for xa, xb in zip(sa, sb, strict=True):
                np.testing.assert_array_equal(xa, xb)
    finally:
        there.close()
    assert not there._proc.is_alive()


def test_a_world_that_cannot_be_built_is_a_clear_error() -> None:
    sc = SimConfig(map="step:angle=20,bogus=1")
    with pytest.raises(WorldProcessError, match="could not build the world: .*bogus"):
        ProcessWorld(sc)


def test_a_dead_world_process_is_an_error_not_a_hang() -> None:
    w = ProcessWorld(SimConfig(map="flat"))
    try:
        assert w.pid is not None
        os.kill(w.pid, signal.SIGKILL)
        with pytest.raises(WorldProcessError, match="died"):
            for _ in range(3):  # the pipe may take one request before it breaks
                w.step(0.01, 0.0, 0.0)
    finally:
        w.close()


def test_the_world_process_ends_with_its_parent() -> None:
    code = (
        "import os, sys\n"
        "from services.sim.world_process import ProcessWorld\n"
        "from shared.deployment import SimConfig\n"
        "w = ProcessWorld(SimConfig(map='flat'))\n"
        "print(w.pid, flush=True)\n"
        "os._exit(0)\n"  # no close(), no atexit: as if killed
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    pid = int(out.stdout.split()[0])
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    os.kill(pid, signal.SIGKILL)
    pytest.fail("the world's process outlived its parent")
