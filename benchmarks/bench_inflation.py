"""Benchmark of shared.inflation against scipy.ndimage.grey_dilation, on one core.

Run: ``python benchmarks/bench_inflation.py``. Prints a table with the median time of several
runs for

1. the authors' 800 x 800 map ``step_20.png`` at 3 mm (429-offset hemisphere, r = 35 mm),
   target <= 40 ms;
2. a noisy 1000 x 1000 map at 1 cm (37 offsets), target: no slower than scipy;
3. the in-place update of a 50 x 50 patch of that 1 cm map, target <= 2 ms;

and checks that our results equal scipy's (and the update a full re-inflation).
The data directory is ``<repo>/../shared/data`` unless ``FLIPPER_SHARED_DATA`` is set.
"""

from __future__ import annotations

import os

# One core and single-threaded libraries, set before numpy is imported.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {0})

import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402
from scipy import ndimage  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shared.inflation import inflate, structuring_element, update_inflated  # noqa: E402

RADIUS = 0.035  # m, the star_center wheel radius
PIXEL_TO_M = 0.095 / 100.0  # step_20.png: pixel 0 -> 0 m, 100 -> 0.095 m


def data_dir() -> Path:
    env = os.environ.get("FLIPPER_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1].parent / "shared" / "data"


def median_ms(fn: Callable[[], object], runs: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def scipy_inflate(h: np.ndarray, resolution: float, radius: float) -> np.ndarray:
    """grey_dilation with the same footprint and structure (symmetric, so mirroring is moot)."""
    di, dj, c = structuring_element(resolution, radius)
    R = int(np.abs(di).max())
    footprint = np.zeros((2 * R + 1, 2 * R + 1), dtype=bool)
    structure = np.zeros((2 * R + 1, 2 * R + 1))
    footprint[di + R, dj + R] = True
    structure[di + R, dj + R] = c
    return ndimage.grey_dilation(
        h, footprint=footprint, structure=structure, mode="constant", cval=-np.inf
    )


def noisy_map(shape: tuple[int, int] = (1000, 1000), seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    h = rng.normal(0.0, 0.01, shape)
    h[100:300, 200:500] += 0.08
    h[600:900, 600:700] += 0.05
    h[450:520, 50:400] -= 0.04
    return h


def main() -> int:
    rows: list[tuple[str, str, str, str, str, str]] = []
    checks: list[str] = []

    # 1. step_20.png at 3 mm
    path = data_dir() / "star-center-maps" / "step_20.png"
    if not path.is_file():
        print(f"map not found: {path} (set FLIPPER_SHARED_DATA to the data directory)")
        return 2
    h3 = np.array(Image.open(path)).astype(np.float64) * PIXEL_TO_M
    res3 = 0.003
    ours3 = median_ms(lambda: inflate(h3, res3, RADIUS), runs=21)
    sp3 = median_ms(lambda: scipy_inflate(h3, res3, RADIUS), runs=5)
    diff3 = float(np.max(np.abs(inflate(h3, res3, RADIUS) - scipy_inflate(h3, res3, RADIUS))))
    rows.append(
        (
            f"step_20.png {h3.shape[0]}x{h3.shape[1]} @3 mm (429 offsets)",
            f"{ours3:.2f}",
            f"{sp3:.1f}",
            f"{sp3 / ours3:.1f}x",
            "<= 40 ms",
            "PASS" if ours3 <= 40.0 else "MISS",
        )
    )
    checks.append(f"step_20 @3 mm: max |ours - scipy| = {diff3:.3g}")

    # 2. noisy 1000 x 1000 at 1 cm
    h1 = noisy_map()
    res1 = 0.01
    ours1 = median_ms(lambda: inflate(h1, res1, RADIUS), runs=11)
    sp1 = median_ms(lambda: scipy_inflate(h1, res1, RADIUS), runs=7)
    infl1 = inflate(h1, res1, RADIUS)
    diff1 = float(np.max(np.abs(infl1 - scipy_inflate(h1, res1, RADIUS))))
    rows.append(
        (
            "noisy 1000x1000 @1 cm (37 offsets)",
            f"{ours1:.2f}",
            f"{sp1:.1f}",
            f"{sp1 / ours1:.1f}x",
            "<= scipy",
            "PASS" if ours1 <= sp1 else "MISS",
        )
    )
    checks.append(f"noisy @1 cm: max |ours - scipy| = {diff1:.3g}")

    # 3. 50 x 50 patch update on the 1 cm map
    rng = np.random.default_rng(1)
    heights = h1.copy()
    inflated = infl1.copy()
    corners = rng.integers(0, 950, size=(60, 2))
    times = []
    for k, (i0, j0) in enumerate(corners):
        rs, cs = slice(int(i0), int(i0) + 50), slice(int(j0), int(j0) + 50)
        heights[rs, cs] += rng.normal(0.0, 0.005, (50, 50))
        t0 = time.perf_counter()
        update_inflated(heights, inflated, res1, RADIUS, rs, cs)
        if k >= 5:  # warm-up
            times.append(time.perf_counter() - t0)
    upd = 1e3 * float(np.median(times))
    rows.append(
        (
            "update 50x50 patch on the 1 cm map",
            f"{upd:.3f}",
            "-",
            "-",
            "<= 2 ms",
            "PASS" if upd <= 2.0 else "MISS",
        )
    )
    same = np.array_equal(inflated, inflate(heights, res1, RADIUS))
    checks.append(f"update: equal to a full re-inflation after 60 patches: {same}")

    header = ("case", "ours ms", "scipy ms", "speed-up", "target", "result")
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(len(header))]
    line = "  ".join("-" * w for w in widths)
    print("  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)))
    print(line)
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)))
    print(line)
    for c in checks:
        print(c)
    ok = all(r[-1] == "PASS" for r in rows) and same and max(diff1, diff3) <= 1e-12
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
