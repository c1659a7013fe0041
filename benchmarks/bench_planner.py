"""Planning benchmark (issue 2): map loading, inflation and planning over the authors'
step_20.png at the authors' step of 0.015 m, on one core; ``--all`` also plans over all 31
of the authors' maps and reports plans per second and each outcome.

Target: the plan over step_20.png in <= 0.2 s (the authors' Python planner: ~225 s here).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from shared.contact import warm_up  # noqa: E402
from shared.elevation import ElevationMap  # noqa: E402
from shared.inflation import inflate_map  # noqa: E402
from shared.maps import authors_run_end, load_authors_png, shared_data_dir  # noqa: E402
from shared.planner import Planner  # noqa: E402
from shared.planner_config import PlannerConfig  # noqa: E402
from shared.robot import RobotModel, load_robot  # noqa: E402

TARGET_PLAN_S = 0.2
REPEATS = 7


def plan_one(name: str, cfg: PlannerConfig) -> tuple[float, float, float, str]:
    robot = load_robot()
    folder = shared_data_dir() / "star-center-maps"
    t0 = time.perf_counter()
    emap = load_authors_png(folder / f"{name}.png")
    t1 = time.perf_counter()
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    t2 = time.perf_counter()
    plan, outcome = time_plan(inflated, robot, name, cfg)
    return t1 - t0, t2 - t1, plan, outcome


def time_plan(
    inflated: ElevationMap, robot: RobotModel, name: str, cfg: PlannerConfig
) -> tuple[float, str]:
    """Seconds to plan over map ``name`` (inflated), with a fresh planner, and the outcome."""
    t0 = time.perf_counter()
    result = Planner(inflated, robot, cfg).plan((0.0, 0.0), (authors_run_end(name), 0.0))
    t1 = time.perf_counter()
    outcome = (
        "plan" if result.ok else f"refused ({result.refusal.check} at s={result.refusal.s:.3f})"
    )
    return t1 - t0, outcome


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--all", action="store_true", help="also plan over all 31 maps")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    if not (shared_data_dir() / "star-center-maps").is_dir():
        print(f"no maps at {shared_data_dir()}", file=sys.stderr)
        return 2
    cfg = PlannerConfig(step=0.015)
    # numba compiles the kernels on first use (cached in __pycache__ afterwards): reported
    # apart, as the planner service does it before it says it is ready
    warm = warm_up()
    load, infl, plan, outcome = plan_one("step_20", cfg)
    # the first plan in the process, then the median of REPEATS more (the host drifts by
    # 5-10 % over minutes): the verdict is on the median
    robot = load_robot()
    inflated = inflate_map(
        load_authors_png(shared_data_dir() / "star-center-maps" / "step_20.png"),
        robot.geometry.wheel_radius,
    )
    again = sorted(time_plan(inflated, robot, "step_20", cfg)[0] for _ in range(REPEATS))
    median = again[REPEATS // 2]
    verdict = "PASS" if median <= TARGET_PLAN_S else "MISS"
    print("| what | measured | target |")
    print("|---|---|---|")
    print(f"| compile or load the planner's kernels (once per process) | {warm:.2f} s | - |")
    print(f"| load step_20.png | {load * 1e3:.1f} ms | - |")
    print(f"| inflate 800x800 @ 3 mm | {infl * 1e3:.1f} ms | <= 40 ms |")
    print(
        f"| plan step_20 (step 0.015 m): {outcome} | first {plan:.3f} s, median of "
        f"{REPEATS} more {median:.3f} s (min {again[0]:.3f}, max {again[-1]:.3f}) "
        f"| <= {TARGET_PLAN_S} s {verdict} ({median / TARGET_PLAN_S:.2f}x) |"
    )
    if args.all:
        names = sorted(p.stem for p in (shared_data_dir() / "star-center-maps").glob("*.png"))
        total = 0.0
        for name in names:
            _, _, t, out = plan_one(name, cfg)
            total += t
            print(f"| {name} | {t:.1f} s | {out} |")
        print(f"| plans per second over {len(names)} maps | {len(names) / total:.3f} | - |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
