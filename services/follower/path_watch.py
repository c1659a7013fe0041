"""Whether a run's remaining path still fits a changed map (issue 6: a map patch mid-run).

Pure functions, free of Zenoh: the follower's map-watch thread calls them when a new
``map/inflated`` arrives during a run; the control loop only reads the verdict.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from shared.checks import CHECKS, Checker
from shared.contact import Grid
from shared.elevation import ElevationMap
from shared.planner_config import PlannerConfig
from shared.robot import RobotModel

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Blocked:
    """The first configuration of the remaining path that the new map rules out."""

    index: int  # into the plan's configurations
    check: str  # outside_map, unknown_cell or clearance
    clearance: float  # m (negative: below the terrain)


def check_settings(plan_doc: dict[str, object]) -> tuple[PlannerConfig, str | None]:
    """The planner settings a plan's path was checked with (its ``planner`` entry, as the
    planner writes it) and None; for a plan from elsewhere (a baseline, an edited file)
    without them, or whose entry is not valid planner settings, the defaults and why, for
    the caller to say."""
    from pydantic import ValidationError

    planner = plan_doc.get("planner")
    if planner is None:
        return PlannerConfig(), "the plan has no planner settings"
    if not isinstance(planner, dict):
        return PlannerConfig(), f"the plan's planner entry is not a table ({planner!r:.40})"
    try:
        return PlannerConfig.model_validate(planner), None
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        return (
            PlannerConfig(),
            f"the plan's planner entry is not valid planner settings ({exc.error_count()}"
            f" errors; first: {where}: {first['msg']})",
        )


def first_blocked(
    configurations: FloatArray,
    start: int,
    inflated: ElevationMap,
    robot: RobotModel,
    cfg: PlannerConfig,
) -> Blocked | None:
    """The first of ``configurations[start:]`` (M, NQ) whose body is no longer clear of the
    inflated map (the planner's own clearance check and tolerance), or None when all are.

    Only clearance counts: support and stability were the plan's, and a patch that takes
    ground away shows up as the robot's own stop conditions, not here."""
    q = np.asarray(configurations, dtype=np.float64)
    start = max(0, min(int(start), q.shape[0]))
    rest = q[start:]
    if rest.shape[0] == 0:
        return None
    grid = Grid(np.asarray(inflated.heights), inflated.resolution, inflated.origin)
    clear, fail = Checker(grid, robot, cfg).clearance_only(rest)
    bad = np.flatnonzero(fail != 0)
    if bad.size == 0:
        return None
    i = int(bad[0])
    return Blocked(start + i, CHECKS[int(fail[i]) - 1], float(clear[i]))
