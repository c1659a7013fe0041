"""Tracking lost (every pose ``valid: false``) does not silence the follower: its status goes
on at its idle rate, so an operator can tell a follower without a pose from a dead one.
(The follower used to skip the rest of its loop on each invalid pose, the status with it.)"""

from __future__ import annotations

import time

import pytest

from shared.codec import decode, encode
from shared.messages import FollowerStatus, Pose
from tests.system_harness import Collector, stack, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.xdist_group("realtime")]

LOST_FOR = 3.5  # s of invalid poses at 100 Hz


def test_the_status_goes_on_while_every_pose_is_invalid() -> None:
    with stack(("router", "follower")) as st:
        k = st.keys
        status = Collector(st.session, k.follower_status)
        try:
            wait_for(lambda: status.snapshot() or None, 20, "the follower's first status")
            pub = st.session.declare_publisher(k.tracker_pose, express=True)
            lost = encode(
                Pose(
                    position=(0.0, 0.0, 0.0),
                    orientation=(0.0, 0.0, 0.0, 1.0),
                    source_stamp=0.0,
                    valid=False,
                )
            )
            t0 = time.monotonic()
            k_tick = 0
            while time.monotonic() - t0 < LOST_FOR:
                k_tick += 1
                pub.put(lost)
                time.sleep(max(0.0, t0 + 0.01 * k_tick - time.monotonic()))
            t1 = time.monotonic()
            during = [decode(d, FollowerStatus) for t, d in status.snapshot() if t0 + 0.5 < t <= t1]
            # the idle status comes every second: 3 in the last 3 s (2 with a CI margin)
            assert len(during) >= 2, f"{len(during)} statuses in {t1 - t0 - 0.5:.1f} s"
            assert all(s.state == "idle" for s in during)
            assert st.alive("follower")
        finally:
            status.close()
