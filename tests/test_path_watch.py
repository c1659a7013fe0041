"""The follower's check of its remaining path against a changed map (path_watch)."""

from __future__ import annotations

import re

import numpy as np

from services.follower.path_watch import first_blocked
from shared.elevation import ElevationMap
from shared.inflation import inflate_map
from shared.kinematics import OX
from shared.planner import Planner
from shared.planner_config import PlannerConfig
from shared.robot import load_robot

RES = 0.005


def _flat() -> ElevationMap:
    return ElevationMap(np.zeros((120, 300)), RES, (-0.5, -0.3), source="flat")


def _plan(emap: ElevationMap) -> np.ndarray:
    robot = load_robot()
    res = Planner(inflate_map(emap, robot.geometry.wheel_radius), robot, PlannerConfig()).plan(
        (0.0, 0.0), (0.6, 0.0)
    )
    assert res.ok
    return res.configurations


def test_the_unchanged_map_blocks_nothing() -> None:
    robot = load_robot()
    emap = _flat()
    q = _plan(emap)
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    assert first_blocked(q, 0, inflated, robot, PlannerConfig()) is None


def test_a_box_on_the_path_blocks_the_first_configuration_that_meets_it() -> None:
    robot = load_robot()
    emap = _flat()
    q = _plan(emap)
    h = emap.heights.copy()
    # a 10 cm box across the path, x in [0.40, 0.50]
    cols = np.arange(h.shape[1]) * RES + emap.origin[0]
    h[:, (cols >= 0.40) & (cols <= 0.50)] = 0.10
    boxed = ElevationMap(h, RES, emap.origin, source="boxed")
    inflated = inflate_map(boxed, robot.geometry.wheel_radius)
    b = first_blocked(q, 0, inflated, robot, PlannerConfig())
    assert b is not None and b.check == "clearance" and b.clearance < 0
    # brute force: the first configuration whose front reach (S_middle,2 + base + flipper,
    # plus the wheel radius of the inflation) gets to the box's inflated edge
    g = robot.geometry
    reach = q[:, OX] + g.base_length + g.front_flipper_length
    first_touch = int(np.flatnonzero(reach >= 0.40 - g.wheel_radius - 0.01)[0])
    assert b.index >= first_touch
    assert q[b.index, OX] < 0.40  # it is found before the robot is there
    # from a later start only the rest counts; past the box nothing is blocked
    later = first_blocked(q, b.index + 1, inflated, robot, PlannerConfig())
    assert later is not None and later.index >= b.index + 1  # the box is wider than a step
    assert first_blocked(q, q.shape[0], inflated, robot, PlannerConfig()) is None


def test_unknown_cells_on_the_path_block() -> None:
    robot = load_robot()
    emap = _flat()
    q = _plan(emap)
    h = emap.heights.copy()
    cols = np.arange(h.shape[1]) * RES + emap.origin[0]
    h[:, (cols >= 0.30) & (cols <= 0.32)] = np.nan
    inflated = inflate_map(ElevationMap(h, RES, emap.origin, source="hole"), 0.035)
    b = first_blocked(q, 0, inflated, robot, PlannerConfig())
    assert b is not None and b.check == "unknown_cell"


def test_the_path_is_checked_with_the_plan_s_own_settings() -> None:
    """check_settings reads the plan's planner entry; a looser clearance tolerance there
    decides a shallow patch the defaults would call blocking; a plan without valid settings
    gives the defaults and says so."""
    from services.follower.path_watch import check_settings

    robot = load_robot()
    emap = _flat()
    q = _plan(emap)
    loose = PlannerConfig(tol=0.02)
    cfg, why = check_settings({"planner": loose.model_dump(mode="json")})
    assert why is None and cfg == loose
    for doc, said in (
        ({}, "no planner settings"),
        ({"planner": {"name": "baseline"}}, "not valid planner settings .* name: Extra"),
        ({"planner": {"tol": -1.0}}, "not valid planner settings .* tol: Input should be"),
        ({"planner": "x"}, "not a table"),
    ):
        cfg, why = check_settings(doc)  # type: ignore[arg-type]
        assert why is not None and re.search(said, why), why
        assert cfg == PlannerConfig()
    h = emap.heights.copy()
    cols = np.arange(h.shape[1]) * RES + emap.origin[0]
    h[:, (cols >= 0.40) & (cols <= 0.50)] = 0.01  # 1 cm: within 2 cm, beyond the default
    inflated = inflate_map(
        ElevationMap(h, RES, emap.origin, source="shallow"), robot.geometry.wheel_radius
    )
    assert PlannerConfig().tol < 0.01
    assert first_blocked(q, 0, inflated, robot, PlannerConfig()) is not None
    assert first_blocked(q, 0, inflated, robot, loose) is None
