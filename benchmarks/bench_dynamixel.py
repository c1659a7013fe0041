"""Benchmark of the Dynamixel backend's bus cycle over a pty, against the 10 ms budget.

Run: ``python benchmarks/bench_dynamixel.py [--in-process] [--seconds S]``.

One cycle is what ``DynamixelBackend.read`` does at each driver tick: a GroupSyncWrite of the
two tracks' Goal Velocity, a GroupSyncWrite of the four flippers' Goal Position and a
GroupSyncRead of the six servos' current, velocity and position (10 bytes each), plus the
2 Hz slow read (voltage, temperature, errors, watchdog) when it is due. The six XM430s are the
emulator (``services.servo_driver.xm430_emulator``), by default in a child process so that it
does not share this process's interpreter lock (on the robot the servos are hardware).

Prints cycles/s back to back, then the mean / p99 / max cycle time back to back and paced at
100 Hz, against the 10 ms budget. A pty has no baud rate, no USB latency timer and no Return
Delay Time: on the robot add the bytes' time at 4 Mbit/s (~0.5 ms), 0.5 ms per status packet
with the factory Return Delay Time, and the adapter's latency timer (set it to 1 ms).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import tempfile
import time
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.servo_driver.core import Targets  # noqa: E402
from services.servo_driver.dxl_config import DynamixelConfig  # noqa: E402
from services.servo_driver.dynamixel_backend import DynamixelBackend  # noqa: E402
from services.servo_driver.xm430_emulator import XM430Bus  # noqa: E402
from shared.robot import RobotModel  # noqa: E402

BUDGET = 0.010  # s, one driver tick at 100 Hz


def _emulator_process(link: str, conn: Connection) -> None:
    with XM430Bus(link=link):
        conn.send("ready")
        conn.recv()  # until the parent is done


def _stats(name: str, times: np.ndarray) -> None:
    ms = times * 1e3
    over = int(np.sum(times > BUDGET))
    print(
        f"{name:<24} {len(ms):6d} cycles  mean {ms.mean():6.3f} ms  p99 "
        f"{np.percentile(ms, 99):6.3f} ms  max {ms.max():6.3f} ms  over 10 ms: {over}"
        f"  ({'within' if np.percentile(ms, 99) < 1e3 * BUDGET else 'OVER'} budget at p99)"
    )


def _run(port: str, seconds: float) -> None:
    lim = RobotModel().limits
    be = DynamixelBackend(DynamixelConfig(port=port), 0.035, (lim.flipper_min, lim.flipper_max))
    be.connect()
    try:
        rng = np.random.default_rng(0)
        t_end = time.perf_counter() + seconds
        n = 0
        t0 = time.perf_counter()
        be.stats.cycle_times.clear()
        while time.perf_counter() < t_end:
            f = rng.uniform(-0.5, 0.5, 4)
            be.send(Targets(0.1, -0.1, f, watchdog=False))
            st = be.read(time.monotonic())
            n += 1
        elapsed = time.perf_counter() - t0
        assert st is not None and st.error is None and st.errors == (None,) * 6, st
        print(f"back to back: {n / elapsed:8.0f} cycles/s")
        _stats("back to back", np.array(be.stats.cycle_times))

        be.stats.cycle_times.clear()
        period = BUDGET
        next_t = time.monotonic()
        t_end = next_t + seconds
        while next_t < t_end:
            f = rng.uniform(-0.5, 0.5, 4)
            be.send(Targets(0.1, -0.1, f, watchdog=False))
            be.read(time.monotonic())
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        _stats("paced at 100 Hz", np.array(be.stats.cycle_times))
        print(f"slow reads: {be.stats.slow_reads}, watchdog re-arms: {be.stats.watchdog_rearms}")
    finally:
        be.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--in-process", action="store_true", help="run the emulator in a thread")
    p.add_argument("--seconds", type=float, default=3.0, help="per measurement (default 3)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        link = str(Path(tmp) / "ttyDXL")
        if args.in_process:
            print("emulator: a thread in this process")
            with XM430Bus(link=link):
                _run(link, args.seconds)
            return
        print("emulator: a child process")
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_emulator_process, args=(link, child), daemon=True)
        proc.start()
        try:
            if not parent.poll(30.0):
                raise SystemExit("the emulator process did not start")
            parent.recv()
            _run(link, args.seconds)
        finally:
            parent.send("stop")
            proc.join(5.0)


if __name__ == "__main__":
    main()
