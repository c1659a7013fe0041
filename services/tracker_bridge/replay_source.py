"""The tracker bridge's ``replay`` source: a recorded OptiTrack run, published in real time.

Frames are published at the recorded rate (``ReplaySchedule``), transformed to the world
(``[tracker_bridge] replay_align`` or ``mocap_to_world``), with ``source_stamp`` the bag's own
time (shifted by whole passes when looping). Frames whose quaternion is bad, and the mocap's
180-degree orientation flips (``orientation_jumps``, see ``replay.py``), are published with
``valid: false``: consumers ignore their values, as they would a real tracking loss.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from services.tracker_bridge.replay import (
    ReplaySchedule,
    apply,
    dropouts,
    frame_validity,
    load_run,
    orientation_jumps,
    world_transform,
)
from shared.deployment import DeploymentConfig
from shared.messages import Pose
from shared.robot import load_robot
from shared.service import ServiceContext

log = logging.getLogger("flipper.tracker_bridge")


class ReplaySource:
    """Loads and aligns the bag at construction (errors early), publishes in ``run``."""

    def __init__(self, cfg: DeploymentConfig) -> None:
        tc = cfg.tracker_bridge
        if tc.replay_bag is None:
            raise ValueError("tracker_bridge.replay_bag is not set")
        robot = load_robot(cfg.follower.robot)
        self.run_data = load_run(tc.replay_bag)
        tf = world_transform(
            self.run_data, robot, align=tc.replay_align, mocap_to_world=tc.mocap_to_world
        )
        self.position, self.quaternion = apply(tf, self.run_data.position, self.run_data.quaternion)
        self.valid = frame_validity(self.run_data) & ~orientation_jumps(self.run_data.quaternion)
        self.loop = tc.replay_loop
        self.schedule = ReplaySchedule(self.run_data.source_stamp, loop=tc.replay_loop)
        gaps = dropouts(self.run_data.source_stamp, tc.dropout_timeout)
        log.info(
            "replay %s: %d frames over %.2f s (%.1f Hz), %d flagged invalid, %d dropouts > %.0f ms",
            tc.replay_bag,
            len(self.run_data),
            self.run_data.duration,
            self.run_data.mean_rate,
            int(np.count_nonzero(~self.valid)),
            gaps.size,
            1e3 * tc.dropout_timeout,
        )

    def run(self, ctx: ServiceContext, publish: Callable[[Pose], None]) -> None:
        t0 = time.monotonic()
        stamps = self.run_data.source_stamp
        span = self.schedule.period if self.loop else 0.0
        for delay, i, loop in self.schedule:
            wait = t0 + delay - time.monotonic()
            if wait > 0 and ctx.stop.wait(wait):
                return
            if ctx.stop.is_set():
                return
            p, q = self.position[i], self.quaternion[i]
            publish(
                Pose(
                    position=(float(p[0]), float(p[1]), float(p[2])),
                    orientation=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                    source_stamp=float(stamps[i]) + loop * span,
                    valid=bool(self.valid[i]),
                )
            )
        ctx.log.info("replay finished (%d frames)", len(self.run_data))
        ctx.stop.wait()
