"""The follower's map watch checks a map that came while a run was accepted but not started:
it used to mark such a map seen and never look at it again, so the run drove on the stale
map unchecked."""

from __future__ import annotations

import dataclasses
import threading
import time
from types import SimpleNamespace

import numpy as np

from services.follower.control import FOLLOWING, follow_plan_from_doc, initial_state
from services.follower.main import Follower, Run
from shared.clock import MONOTONIC
from shared.codec import encode
from shared.deployment import load_deployment
from shared.elevation import ElevationMap
from shared.inflation import inflate_map
from shared.keys import Keys
from shared.map_wire import inflated_message
from shared.plan_io import plan_to_dict
from shared.planner import Planner
from shared.planner_config import PlannerConfig
from shared.robot import load_robot

RES = 0.005


class _Sample:
    def __init__(self, data: bytes) -> None:
        self.payload = SimpleNamespace(to_bytes=lambda: data)


def test_a_map_changed_before_the_run_started_is_still_checked() -> None:
    robot = load_robot()
    cfg = PlannerConfig()
    emap = ElevationMap(np.zeros((120, 300)), RES, (-0.5, -0.3), source="flat")
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    start, goal = (0.0, 0.0), (0.6, 0.0)
    res = Planner(inflated, robot, cfg).plan(start, goal)
    assert res.ok
    doc = plan_to_dict(
        res,
        emap=emap,
        inflated=inflated,
        robot=robot,
        start=start,
        goal=goal,
        step=cfg.step,
        cfg=cfg,
    )
    # the changed map: a 10 cm box across the path
    h = emap.heights.copy()
    cols = np.arange(h.shape[1]) * RES + emap.origin[0]
    h[:, (cols >= 0.40) & (cols <= 0.50)] = 0.10
    boxed = ElevationMap(h, RES, emap.origin, source="boxed")
    msg = inflated_message(
        inflate_map(boxed, robot.geometry.wheel_radius),
        radius=robot.geometry.wheel_radius,
        epoch="e",
        seq=2,
        sha256=boxed.sha256(),
    )
    # no replan here (it would ask the planner over Zenoh): the block alone is the point
    deployment = load_deployment(None, environ={"FLIPPER_FOLLOWER__REPLAN_ON_BLOCK": "false"})
    stop = threading.Event()
    ctx = SimpleNamespace(cfg=deployment, clock=MONOTONIC, stop=stop, keys=Keys("flipper"))
    f = Follower(ctx, robot)  # type: ignore[arg-type]
    watch = threading.Thread(target=f.watch_maps, daemon=True)
    watch.start()
    try:
        f.maps.callback(_Sample(encode(msg)))  # type: ignore[arg-type]
        time.sleep(0.3)  # the watch has seen it, with no run active
        assert f.block is None
        state = dataclasses.replace(initial_state(MONOTONIC.now()), phase=FOLLOWING)
        f.run = Run("r1", follow_plan_from_doc(doc), state, doc, cfg)
        deadline = time.monotonic() + 5.0
        while f.block is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert f.block is not None, "the map that came before the run started was passed over"
        assert f.block.run_id == "r1" and f.block.blocked.check == "clearance"
        assert f.block.seq == 2
    finally:
        stop.set()
        watch.join(timeout=2.0)
