"""Benchmark of the NatNet codec: NAT_FRAMEOFDATA frames decoded per second, on one core.

Run: ``python benchmarks/bench_natnet.py``. The frame is a realistic one for the bridge: one
rigid body, its marker set of 4 markers and Motive's ``all`` set, 4 labeled markers, no
skeletons, assets, force plates or devices. Each NatNet version (3.1, 4.1) is timed for
``decode_frame`` alone and for ``decode_frame`` plus ``frame_to_pose`` (Y-up to world).
Motive streams at 120 to 360 Hz, so anything above about 10,000 frames/s is more than enough.
"""

from __future__ import annotations

import os

if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {0})

import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.tracker_bridge.natnet_protocol import (  # noqa: E402
    NATNET_3_1,
    NATNET_4_1,
    Frame,
    LabeledMarker,
    MarkerSet,
    RigidBody,
    Version,
    decode_frame,
    encode_frame,
)
from services.tracker_bridge.natnet_source import frame_to_pose  # noqa: E402


def realistic_frame() -> Frame:
    markers = ((0.55, 0.1, -0.2), (0.45, 0.1, -0.2), (0.5, 0.12, -0.15), (0.5, 0.1, -0.25))
    return Frame(
        frame_number=123456,
        rigid_bodies=(RigidBody(1, (0.5, 0.1, -0.2), (0.01, 0.38, -0.02, 0.92), 0.0003, 1),),
        marker_sets=(MarkerSet("robot", markers), MarkerSet("all", markers)),
        labeled_markers=tuple(
            LabeledMarker((1 << 16) | (k + 1), m, 0.014, 0x04, 0.0002)
            for k, m in enumerate(markers)
        ),
        timestamp=1234.5678,
        stamp_camera_mid_exposure=12_345_678_000,
        stamp_data_received=12_345_680_000,
        stamp_transmit=12_345_690_000,
    )


def rate(fn: Callable[[], object], n: int, repeats: int = 5) -> float:
    """Median calls per second of ``fn`` over ``repeats`` runs of ``n`` calls."""
    for _ in range(n // 10):
        fn()
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


def main() -> None:
    frame = realistic_frame()
    n = 20_000
    print(f"{'NatNet':<8}{'bytes':>7}{'decode /s':>14}{'decode+pose /s':>17}{'us/frame':>10}")
    for version in (NATNET_3_1, NATNET_4_1):
        packet = encode_frame(frame, version)
        decoded = decode_frame(packet, version)  # float32 on the wire: equal to ~1e-7
        assert decoded.frame_number == frame.frame_number
        assert decoded.rigid_bodies[0].id == 1 and len(decoded.labeled_markers) == 4
        v: Version = version

        def decode(packet: bytes = packet, v: Version = v) -> object:
            return decode_frame(packet, v)

        def decode_pose(packet: bytes = packet, v: Version = v) -> object:
            return frame_to_pose(decode_frame(packet, v), 1, "y")

        r_decode = rate(decode, n)
        r_pose = rate(decode_pose, n)
        print(
            f"{version.major}.{version.minor:<6}{len(packet):>7}{r_decode:>14,.0f}"
            f"{r_pose:>17,.0f}{1e6 / r_pose:>10.1f}"
        )


if __name__ == "__main__":
    main()
