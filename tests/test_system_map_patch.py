"""A map patch that puts an obstacle on the path mid-run (issue 6): the follower stops
before it and asks the planner for a new plan from its current configuration.

Flat map, a run of 0.8 m; once the robot follows, a box is patched across the path 0.45 m
ahead of the start. A 25 cm box cannot be climbed: the robot stops before it and stays
stopped (the planner finds no path). A 2 cm plank can: the robot stops, the follower
replans from the configuration it passed last and the new run ends at the goal.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.codec import decode, encode
from shared.messages import FollowerStatus, MapMessage, MapPatch
from tests.system_harness import (
    Collector,
    Stack,
    assert_run_done,
    latest_status,
    rerun_if_host_froze,
    run_end,
    stack,
    start_run,
    wait_for,
)

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.xdist_group("realtime")]

# (the follower's pose_timeout is the harness's CI margin, CI_POSE_TIMEOUT)
SECTIONS = {
    "mapper": {"map": "flat"},
    "sim": {"map": "flat"},
    "follower": {"plan_timeout": 60.0},
}
BOX_AHEAD = (0.45, 0.55)  # m along +x from the run's start
BASE_LENGTH = 0.145  # m, the built-in robot's S2 -> S1


def _box_patch(st: Stack, x0: float, y0: float, height: float) -> MapPatch:
    replies = list(st.session.get(st.keys.map_elevation, timeout=5.0))
    m = decode(replies[0].ok.payload.to_bytes(), MapMessage)
    res, (ox, oy) = m.resolution, m.origin
    c0 = math.ceil((x0 + BOX_AHEAD[0] - ox) / res)
    c1 = math.floor((x0 + BOX_AHEAD[1] - ox) / res)
    r0 = math.ceil((y0 - 0.25 - oy) / res)
    r1 = math.floor((y0 + 0.25 - oy) / res)
    shape = (r1 - r0 + 1, c1 - c0 + 1)
    heights = np.full(shape, height, dtype="<f4").tobytes()
    return MapPatch(heights=heights, shape=shape, origin=(ox + c0 * res, oy + r0 * res))


def _run_into_a_box(st: Stack, height: float) -> tuple[str, FollowerStatus, float]:
    status = Collector(st.session, st.keys.follower_status)
    try:
        s0 = wait_for(lambda: (s := latest_status(status)) and s.position and s, 10, "a status")
        x0, y0 = s0.position[0], s0.position[1]
        run_id = start_run(st.session, st.keys, status, ahead=0.8, host=st.host)
        st.session.put(st.keys.map_patch, encode(_box_patch(st, x0, y0, height)))
        s = run_end(status, run_id, 30)
        assert s.state == "stopped" and s.reason and s.reason.startswith("path_blocked"), s
        stopped_at = s.position[0] if s.position else math.nan
        # it stopped before the box: the base's front (S1) has not reached it
        assert stopped_at + BASE_LENGTH < x0 + BOX_AHEAD[0], (stopped_at, x0)
        print(
            f"{height * 100:.0f} cm box: {s.reason}; stopped with S1 "
            f"{x0 + BOX_AHEAD[0] - stopped_at - BASE_LENGTH:.3f} m before the box"
        )
        return run_id, s, x0
    finally:
        status.close()


@rerun_if_host_froze
def test_a_box_too_high_stops_the_robot_before_it_and_it_stays_stopped() -> None:
    with stack(sections=SECTIONS) as st:
        run_id, s, _ = _run_into_a_box(st, 0.25)
        # the planner finds no way over it: the follower says so and nothing moves
        wait_for(
            lambda: "no new plan after the blocked path" in st.output.text(),
            60,
            "the follower's replan to be refused",
        )
        status = Collector(st.session, st.keys.follower_status)
        try:
            latest = wait_for(lambda: latest_status(status), 5, "a status")
            assert latest.run_id == run_id and latest.state == "stopped", latest
            assert latest.track_left == 0.0 and latest.track_right == 0.0
        finally:
            status.close()


@rerun_if_host_froze
def test_a_low_plank_is_replanned_over_and_the_new_run_reaches_the_goal() -> None:
    with stack(sections=SECTIONS) as st:
        status = Collector(st.session, st.keys.follower_status)
        try:
            run_id, s, x0 = _run_into_a_box(st, 0.02)

            def new_run() -> str | None:
                for _, d in status.snapshot():
                    m = decode(d, FollowerStatus)
                    if m.run_id and m.run_id != run_id:
                        return m.run_id
                return None

            run2 = wait_for(new_run, 90, "the replanned run")
            end = run_end(status, run2, 120)
            assert_run_done(st, status.snapshot(), run2)
            assert end.position is not None
            print(f"replanned as run {run2}: done at x = {end.position[0] - x0:.3f} m of 0.8")
            assert abs(end.position[0] - (x0 + 0.8)) < 0.03
        finally:
            status.close()
