"""Real-time factor of the MuJoCo world (issue 5), one thread, on this machine (prints figures).

Drives the default robot 6 s at 0.15 m/s, world steps of 10 ms as the sim service makes them:
on ``flat`` and over ``step:angle=0`` (front flippers raised, open loop: a climb), at each
height-field resolution given. RTF = simulated time / wall time (>= 1 keeps up with the 100 Hz
clock; the sim service also publishes and serves the bus, so it needs some margin).

Usage: python benchmarks/bench_mujoco.py [--hfield 0.01 0.005]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from services.sim.mjcf import PhysicsSettings  # noqa: E402
from services.sim.mujoco_world import MujocoWorld  # noqa: E402
from shared.maps import load_map  # noqa: E402
from shared.robot import load_robot  # noqa: E402

DURATION = 6.0  # s simulated
DT = 0.01  # s per world step (the sim service's 100 Hz)
SPEED = 0.15  # m/s


def run(spec: str, hfield: float, flippers: list[float]) -> tuple[float, float, float, float]:
    robot = load_robot()
    emap = load_map(spec, (0.0, 0.0), (1.5, 0.0))
    t0 = time.perf_counter()
    world = MujocoWorld(
        emap, robot, settings=PhysicsSettings(hfield_resolution=hfield), flippers=flippers
    )
    build = time.perf_counter() - t0
    t0 = time.perf_counter()
    peak = 0.0
    for _ in range(int(round(DURATION / DT))):
        world.step(DT, SPEED, SPEED, flippers)
        peak = max(peak, abs(float(world.q[4])))
    wall = time.perf_counter() - t0
    return build, DURATION / wall, float(world.q[0]), math.degrees(peak)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--hfield", type=float, nargs="+", default=[0.01, 0.005])
    args = ap.parse_args()
    print(
        f"{'terrain':<16} {'hfield':>7} {'build s':>8} {'RTF':>6} {'x end m':>8} {'peak pitch':>10}"
    )
    for spec, fl in (("flat", [0.0] * 4), ("step:angle=0", [0.7, 0.7, 0.0, 0.0])):
        for h in args.hfield:
            build, rtf, x, pitch = run(spec, h, fl)
            print(f"{spec:<16} {h:>7.3f} {build:>8.2f} {rtf:>6.2f} {x:>8.3f} {pitch:>9.1f}°")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
