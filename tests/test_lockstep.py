"""The closed loop in one process on the world's clock (services.sim.lockstep), against the
distributed system's behaviour and the physics' own verdicts (issue 5)."""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pytest

from services.sim.lockstep import (
    OUTCOME_DONE,
    OUTCOME_STALLED,
    OUTCOME_STOPPED,
    run_lockstep,
)
from shared.deployment import FollowerConfig, SimConfig
from shared.kinematics import FLIPPER_NAMES
from shared.robot import load_robot
from shared.run_report import run_summary


def _plan(spec: str, goal: float) -> tuple[dict[str, Any], Any]:
    from shared.contact import warm_up
    from shared.inflation import inflate_map
    from shared.maps import load_map
    from shared.plan_io import plan_to_dict
    from shared.planner import Planner
    from shared.planner_config import PlannerConfig

    warm_up()
    robot = load_robot(None)
    emap = load_map(spec, (0.0, 0.0), (goal, 0.0))
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    cfg = PlannerConfig()
    res = Planner(inflated, robot, cfg).plan((0.0, 0.0), (goal, 0.0))
    assert res.ok, res.refusal
    doc = plan_to_dict(
        res,
        emap=emap,
        inflated=inflated,
        robot=robot,
        start=(0.0, 0.0),
        goal=(goal, 0.0),
        step=cfg.step,
        cfg=cfg,
    )
    return doc, emap


def _flippers(doc: dict[str, Any]) -> np.ndarray:
    return np.array([doc["configurations"][0][n] for n in FLIPPER_NAMES])


@pytest.mark.slow
def test_the_quasi_static_crossing_matches_the_distributed_stack() -> None:
    """step:angle=20 in the quasi-static world: done within a few mm, as the demo's stack
    (0.9 to 1.2 mm final error there), and deterministic: the same run twice is the same."""
    from services.sim.world import QuasiStaticWorld
    from shared.inflation import inflate_map

    robot = load_robot(None)
    doc, emap = _plan("step:angle=20", 1.5)
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    runs = []
    for _ in range(2):
        world = QuasiStaticWorld(inflated, robot, SimConfig(), 0.0, 0.0, 0.0, _flippers(doc))
        runs.append(run_lockstep(doc, world, robot, FollowerConfig(), max_time=60))
    r = runs[0]
    assert r.outcome == OUTCOME_DONE and r.reason is None
    s = run_summary(doc, r.log, robot)
    assert s["success"] and s["final_position_error"] < 0.005, s
    assert np.isnan(r.peak_torques).all()  # a world without torques says so
    assert np.array_equal(runs[0].log.pose_position, runs[1].log.pose_position)
    assert r.real_time_factor > 1.0


def test_the_follower_s_own_checks_stop_a_lockstep_run() -> None:
    """A plan whose path bends off where the robot goes: the follower's corridor check stops
    it, as in the stack (the law is the follower's, not a copy)."""
    from services.sim.world import QuasiStaticWorld
    from shared.inflation import inflate_map
    from shared.maps import load_map

    robot = load_robot(None)
    doc, emap = _plan("flat", 0.4)
    bent = copy.deepcopy(doc)
    for c in bent["configurations"][10:]:
        c["s_l2"][1] += 0.08
        c["s_r2"][1] += 0.08
    inflated = inflate_map(load_map("flat", (0, 0), (0.4, 0)), robot.geometry.wheel_radius)
    world = QuasiStaticWorld(inflated, robot, SimConfig(), 0.0, 0.0, 0.0, _flippers(bent))
    r = run_lockstep(bent, world, robot, FollowerConfig(), max_time=30)
    assert r.outcome == OUTCOME_STOPPED and r.reason and r.reason.startswith("corridor"), r.reason
    assert r.log.status_state[-1] == "stopped"


@pytest.mark.slow
def test_physics_can_say_no_and_yes_on_the_step() -> None:
    """step:angle=0 in MuJoCo. The planned crossing at friction 1.0 succeeds (done, on the
    step). With the flippers held flat at friction 0.5, the step is not climbed: the robot
    stalls at its face (the front flipper tips 0.28 m ahead of O meet it at 0.54 m)."""
    from services.sim.mjcf import physics_settings
    from services.sim.mujoco_world import MujocoWorld

    robot = load_robot(None)
    doc, emap = _plan("step:angle=0", 0.687)
    sc = SimConfig(physics="mujoco", friction=1.0)
    world = MujocoWorld(emap, robot, sc, physics_settings(sc), 0.0, 0.0, 0.0, _flippers(doc))
    r = run_lockstep(doc, world, robot, FollowerConfig(), max_time=60)
    assert r.outcome == OUTCOME_DONE, (r.outcome, r.reason, r.final_q)
    s = run_summary(doc, r.log, robot)
    assert s["success"], s
    assert r.final_q[2] > 0.12  # O on the step's top (0.095 + r)
    assert r.peak_pitch > math.radians(30) and np.all(r.peak_torques > 0)
    flat = copy.deepcopy(doc)
    for c in flat["configurations"]:
        for n in FLIPPER_NAMES:
            c[n] = 0.0
    sc = SimConfig(physics="mujoco", friction=0.5)
    world = MujocoWorld(emap, robot, sc, physics_settings(sc), 0.0, 0.0, 0.0, np.zeros(4))
    r = run_lockstep(flat, world, robot, FollowerConfig(), max_time=60, stall_time=5.0)
    assert r.outcome == OUTCOME_STALLED, r.outcome
    assert 0.2 < r.final_q[0] < 0.26 and r.final_q[2] < 0.05, r.final_q
