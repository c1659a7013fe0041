"""A recorded real run (the authors' step_20.bag) replayed into the follower's pose input."""

from __future__ import annotations

import numpy as np
import pytest

from services.tracker_bridge.replay import load_run
from shared.codec import decode
from shared.maps import shared_data_dir
from shared.messages import FollowerStatus, Pose
from tests.system_harness import Collector, stack, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.xdist_group("realtime")]


def _bag() -> str:
    d = shared_data_dir()
    bag = d / "star-center-runs" / "step_20.bag" if d is not None else None
    if bag is None or not bag.is_file():
        pytest.skip("../shared/data/star-center-runs/step_20.bag is not here")
    return str(bag)


def test_replay_reaches_the_follower_at_the_recorded_rate() -> None:
    bag = _bag()
    recorded = load_run(bag)
    with stack(
        ("router", "follower", "tracker_bridge"),
        env={"FLIPPER_TRACKER_BRIDGE__SOURCE": "replay", "FLIPPER_TRACKER_BRIDGE__REPLAY_BAG": bag},
    ) as st:
        poses = Collector(st.session, st.keys.tracker_pose)
        status = Collector(st.session, st.keys.follower_status)
        try:
            wait_for(lambda: len(poses.snapshot()) >= 600, 20, "600 replayed poses")
            rates = []

            def follower_rate() -> bool:
                for _, d in status.snapshot()[-3:]:
                    s = decode(d, FollowerStatus)
                    if s.pose_rate > 0:
                        rates.append(s.pose_rate)
                return bool(rates)

            wait_for(follower_rate, 5, "the follower's pose rate in its status")
        finally:
            poses.close()
            status.close()
        items = poses.snapshot()
        t = np.array([x[0] for x in items])
        msgs = [decode(x[1], Pose) for x in items]
        stamps = np.array([m.source_stamp for m in msgs])
        # the recorded rate (~120 Hz), at the receiver, within 5 %
        rate = (len(t) - 1) / (t[-1] - t[0])
        assert abs(rate - recorded.mean_rate) <= 0.05 * recorded.mean_rate, (
            rate,
            recorded.mean_rate,
        )
        # the follower sees them at that rate too (its own recent-window estimate)
        assert abs(rates[-1] - recorded.mean_rate) <= 0.1 * recorded.mean_rate, rates
        # source stamps are the bag's (2019), in order, and pace the wall clock
        assert np.all(np.diff(stamps) >= 0)
        assert 1.546e9 < stamps[0] < 1.578e9  # 2019
        assert (stamps[-1] - stamps[0]) == pytest.approx(t[-1] - t[0], abs=0.05)
        # aligned: the run starts at the origin facing +x (the first valid pose's S_middle,2)
        first = next(m for m in msgs if m.valid)
        assert abs(first.position[1]) < 0.02 and first.position[0] > 0
