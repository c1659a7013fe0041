"""The JSON plan file ``flipper.plan/1`` (documented in ``docs/plan-format.md``).

- :func:`plan_to_dict` turns a :class:`~shared.planner.PlanResult` into the plan document;
  :func:`configurations_to_dicts` gives its per-configuration dicts (also for the partial path
  of a refusal, e.g. for the figure); :func:`refusal_to_dict` the refusal.
- :func:`load_plan` reads and validates a plan file, :func:`dicts_to_configurations` turns the
  per-configuration dicts back into configuration vectors (M, NQ) (``shared.kinematics``).
- :func:`write_json_atomic` writes any JSON document so that a reader never sees half a file.

Every problem with a plan file is a :class:`PlanFileError` whose message names the file, the
field and what is wrong with it.
"""

from __future__ import annotations

import json
import math
import os
import re
import secrets
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from shared.elevation import LAYOUT, ElevationMap
from shared.kinematics import FLIPPER_NAMES, NQ, OX, OZ, skeleton
from shared.planner_config import PlannerConfig
from shared.robot import RobotFileError, RobotModel, robot_from_dict

if TYPE_CHECKING:  # the planner is imported for its types only
    from shared.planner import PlanResult, Refusal

__all__ = [
    "ANGLE_FIELDS",
    "CONFIGURATION_FIELDS",
    "FRAME",
    "PlanFileError",
    "SCHEMA",
    "configurations_to_dicts",
    "dicts_to_configurations",
    "dumps",
    "load_plan",
    "plan_to_dict",
    "refusal_to_dict",
    "validate_plan",
    "write_json_atomic",
]

SCHEMA = "flipper.plan/1"
FRAME = "world"

ANGLE_FIELDS = ("yaw", "pitch", "roll", *FLIPPER_NAMES)
"""The angles of a configuration dict, in the order of the configuration vector (rad)."""

CONFIGURATION_FIELDS = (
    "s_l2",
    "s_r2",
    *ANGLE_FIELDS,
    "s",
    "cost",
    "clearance",
    "stability_margin",
    "support",
)
"""Every field of a configuration dict."""

_TOP_FIELDS = (
    "schema",
    "frame",
    "map",
    "radius",
    "start",
    "goal",
    "step",
    "heading",
    "robot",
    "planner",
    "planning_time",
    "configurations",
)
_MAP_FIELDS = ("source", "sha256", "resolution", "shape", "origin", "layout")
_SHA256 = re.compile(r"[0-9a-f]{64}\Z")

FloatArray = NDArray[np.float64]


class PlanFileError(ValueError):
    """A plan (file or document) that cannot be used, with a message naming the problem."""


# ---------------------------------------------------------------------------------------------
# result -> document


def _f(v: Any) -> float:
    """A Python float, with -0.0 written as 0.0."""
    return float(v) + 0.0


def _xy(p: Sequence[float]) -> list[float]:
    return [_f(p[0]), _f(p[1])]


def configurations_to_dicts(result: PlanResult, robot: RobotModel) -> list[dict[str, Any]]:
    """The per-configuration dicts of a result's path (complete, or partial for a refusal).

    ``s_l2`` and ``s_r2`` are the rear axle points S_l2, S_r2 in the world frame (m); the
    angles are in radians (METHOD section 1); ``s`` is the arc length along the heading from
    the start (m); ``cost``, ``clearance`` (m), ``stability_margin`` (m) and ``support`` come
    from the planner's assessment of each configuration.
    """
    q = np.asarray(result.configurations, dtype=np.float64).reshape(-1, NQ)
    if q.shape[0] == 0:
        return []
    a = result.assessment
    sk = skeleton(q, robot)
    s = np.asarray(result.s, dtype=np.float64).reshape(-1)
    out: list[dict[str, Any]] = []
    for i in range(q.shape[0]):
        c: dict[str, Any] = {
            "s_l2": [_f(v) for v in sk.l2[i]],
            "s_r2": [_f(v) for v in sk.r2[i]],
        }
        for j, name in enumerate(ANGLE_FIELDS):
            c[name] = _f(q[i, OZ + 1 + j])
        c["s"] = _f(s[i])
        c["cost"] = _f(a.cost[i])
        c["clearance"] = _f(a.clearance[i])
        c["stability_margin"] = _f(a.stability_margin[i])
        c["support"] = {"left": bool(a.support_left[i]), "right": bool(a.support_right[i])}
        out.append(c)
    return out


def refusal_to_dict(refusal: Refusal) -> dict[str, Any]:
    """``{check, s, position, message}`` of a refusal (s in m, position [x, y] in m)."""
    return {
        "check": str(refusal.check),
        "s": float(refusal.s),
        "position": _xy(refusal.position),
        "message": str(refusal.message),
    }


def map_entry(emap: ElevationMap, sha256: str | None = None) -> dict[str, Any]:
    """A plan's ``map`` entry: the raw map's source, identity (``sha256``, default the map's
    own), resolution, shape, origin and layout."""
    rows, cols = emap.shape
    return {
        "source": emap.source,
        "sha256": sha256 if sha256 is not None else emap.sha256(),
        "resolution": float(emap.resolution),
        "shape": [int(rows), int(cols)],
        "origin": _xy(emap.origin),
        "layout": LAYOUT,
    }


def plan_to_dict(
    result: PlanResult,
    *,
    emap: ElevationMap,
    inflated: ElevationMap,
    robot: RobotModel,
    start: tuple[float, float],
    goal: tuple[float, float],
    step: float,
    cfg: PlannerConfig,
    map_sha256: str | None = None,
) -> dict[str, Any]:
    """The plan document of a valid result (see ``docs/plan-format.md``).

    ``map_sha256`` gives the raw map's identity when ``emap`` is only known by it (the
    planner service receives the inflated map and the raw map's sha256).

    ``emap`` is the raw elevation map (its identity goes into the plan), ``inflated`` the map
    the planner searched (it must lie on the same grid). Raises ValueError for a refusal or
    mismatched maps: only valid paths become plans.
    """
    if result.refusal is not None:
        raise ValueError(f"a refusal is not a plan: {result.refusal.message}")
    if inflated.shape != emap.shape or inflated.resolution != emap.resolution:
        raise ValueError(
            f"the inflated map ({inflated.shape}, {inflated.resolution} m) is not on the grid "
            f"of the elevation map ({emap.shape}, {emap.resolution} m)"
        )
    if inflated.origin != emap.origin:
        raise ValueError(
            f"the inflated map's origin {inflated.origin} differs from the map's {emap.origin}"
        )
    return {
        "schema": SCHEMA,
        "frame": FRAME,
        "map": map_entry(emap, map_sha256),
        "radius": float(robot.geometry.wheel_radius),
        "start": _xy(start),
        "goal": _xy(goal),
        "step": float(step),
        "heading": float(result.heading),
        "robot": robot.model_dump(mode="json"),
        "planner": cfg.model_dump(mode="json"),
        "planning_time": float(result.stats.get("planning_time", math.nan)),
        "configurations": configurations_to_dicts(result, robot),
    }


# ---------------------------------------------------------------------------------------------
# document -> arrays, validation


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _number(v: Any, where: str, *, positive: bool = False, non_negative: bool = False) -> float:
    if not _is_number(v):
        raise PlanFileError(f"{where}: must be a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise PlanFileError(f"{where}: must be a finite number, got {v!r}")
    if positive and x <= 0.0:
        raise PlanFileError(f"{where}: must be > 0, got {x:g}")
    if non_negative and x < 0.0:
        raise PlanFileError(f"{where}: must be >= 0, got {x:g}")
    return x


def _vector(v: Any, n: int, where: str) -> list[float]:
    if not isinstance(v, list | tuple) or len(v) != n:
        raise PlanFileError(f"{where}: must be a list of {n} numbers, got {v!r}")
    return [_number(x, f"{where}[{i}]") for i, x in enumerate(v)]


def _support(v: Any, where: str) -> None:
    if not isinstance(v, Mapping):
        raise PlanFileError(f"{where}: must be an object {{left, right}}, got {v!r}")
    for side in ("left", "right"):
        if side not in v:
            raise PlanFileError(f"{where}: missing field {side!r}")
        if not isinstance(v[side], bool):
            raise PlanFileError(f"{where}.{side}: must be true or false, got {v[side]!r}")


def dicts_to_configurations(configurations: Sequence[Mapping[str, Any]]) -> FloatArray:
    """Configuration vectors (M, NQ) of per-configuration dicts (the inverse of
    :func:`configurations_to_dicts`): O = S_middle,2 = the midpoint of ``s_l2`` and ``s_r2``.

    Checks that every entry has the pose and angle fields as finite numbers; PlanFileError
    otherwise (naming the entry and the field).
    """
    if isinstance(configurations, str | bytes) or not isinstance(configurations, Sequence):
        raise PlanFileError(f"configurations: must be a list, got {type(configurations).__name__}")
    q = np.empty((len(configurations), NQ), dtype=np.float64)
    for i, c in enumerate(configurations):
        where = f"configurations[{i}]"
        if not isinstance(c, Mapping):
            raise PlanFileError(f"{where}: must be an object, got {type(c).__name__}")
        try:
            l2 = _vector(c["s_l2"], 3, f"{where}.s_l2")
            r2 = _vector(c["s_r2"], 3, f"{where}.s_r2")
            angles = [_number(c[name], f"{where}.{name}") for name in ANGLE_FIELDS]
        except KeyError as exc:
            raise PlanFileError(f"{where}: missing field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            if isinstance(exc, PlanFileError):
                raise
            raise PlanFileError(f"{where}: {exc}") from None
        q[i, OX : OZ + 1] = 0.5 * (np.asarray(l2) + np.asarray(r2))
        q[i, OZ + 1 :] = angles
    return q


def _check_configuration_extras(configurations: Sequence[Mapping[str, Any]]) -> None:
    for i, c in enumerate(configurations):
        where = f"configurations[{i}]"
        for name in ("s", "cost", "clearance", "stability_margin"):
            if name not in c:
                raise PlanFileError(f"{where}: missing field {name!r}")
            _number(c[name], f"{where}.{name}")
        if "support" not in c:
            raise PlanFileError(f"{where}: missing field 'support'")
        _support(c["support"], f"{where}.support")


def _check_map(m: Any) -> None:
    if not isinstance(m, Mapping):
        raise PlanFileError(f"map: must be an object, got {m!r}")
    for name in _MAP_FIELDS:
        if name not in m:
            raise PlanFileError(f"map: missing field {name!r}")
    if not isinstance(m["source"], str):
        raise PlanFileError(f"map.source: must be a string, got {m['source']!r}")
    if not isinstance(m["sha256"], str) or not _SHA256.match(m["sha256"]):
        raise PlanFileError(f"map.sha256: must be 64 lower-case hex digits, got {m['sha256']!r}")
    _number(m["resolution"], "map.resolution", positive=True)
    shape = m["shape"]
    if (
        not isinstance(shape, list)
        or len(shape) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in shape)
    ):
        raise PlanFileError(
            f"map.shape: must be [rows, cols], two positive integers, got {shape!r}"
        )
    _vector(m["origin"], 2, "map.origin")
    if m["layout"] != LAYOUT:
        raise PlanFileError(f"map.layout: must be {LAYOUT!r}, got {m['layout']!r}")


def validate_plan(doc: Any) -> dict[str, Any]:
    """The plan document ``doc`` if it is a valid ``flipper.plan/1`` plan; PlanFileError
    otherwise."""
    if not isinstance(doc, dict):
        raise PlanFileError(f"a plan must be a JSON object, got {type(doc).__name__}")
    schema = doc.get("schema")
    if schema != SCHEMA:
        raise PlanFileError(f"schema: expected {SCHEMA!r}, got {schema!r}")
    for name in _TOP_FIELDS:
        if name not in doc:
            raise PlanFileError(f"missing field {name!r}")
    if doc["frame"] != FRAME:
        raise PlanFileError(f"frame: expected {FRAME!r}, got {doc['frame']!r}")
    _check_map(doc["map"])
    _number(doc["radius"], "radius", positive=True)
    start = _vector(doc["start"], 2, "start")
    goal = _vector(doc["goal"], 2, "goal")
    if start == goal:
        raise PlanFileError("goal: equals the start")
    _number(doc["step"], "step", positive=True)
    _number(doc["heading"], "heading")
    _number(doc["planning_time"], "planning_time", non_negative=True)
    if not isinstance(doc["robot"], dict):
        raise PlanFileError(f"robot: must be an object, got {doc['robot']!r}")
    try:
        robot_from_dict(doc["robot"], "robot")
    except RobotFileError as exc:
        raise PlanFileError(str(exc)) from None
    if not isinstance(doc["planner"], dict):
        raise PlanFileError(f"planner: must be an object, got {doc['planner']!r}")
    configurations = doc["configurations"]
    if not isinstance(configurations, list):
        raise PlanFileError(f"configurations: must be a list, got {type(configurations).__name__}")
    if not configurations:
        raise PlanFileError("configurations: the plan holds no configuration")
    dicts_to_configurations(configurations)
    _check_configuration_extras(configurations)
    return doc


def _reject_constant(name: str) -> Any:
    raise PlanFileError(f"non-finite number {name} (JSON has no NaN or Infinity)")


def load_plan(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and validate a plan file; PlanFileError (naming the file) for any problem."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PlanFileError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise PlanFileError(f"{p}: is a directory, not a plan file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PlanFileError(f"{p}: cannot read the plan ({exc})") from None
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except PlanFileError as exc:
        raise PlanFileError(f"{p}: {exc}") from None
    except (json.JSONDecodeError, RecursionError) as exc:
        raise PlanFileError(f"{p}: not valid JSON ({exc})") from None
    try:
        return validate_plan(doc)
    except PlanFileError as exc:
        raise PlanFileError(f"{p}: {exc}") from None


# ---------------------------------------------------------------------------------------------
# writing


def dumps(obj: Any, indent: int = 2) -> str:
    """JSON text of ``obj``: objects indented, lists of scalars (points, angles) on one line.

    Raises ValueError for NaN or infinity (JSON has neither) and TypeError for other types.
    """

    def scalar(v: Any) -> bool:
        return v is None or isinstance(v, str | int | float | bool)

    def fmt(v: Any, level: int) -> str:
        if scalar(v):
            return json.dumps(v, allow_nan=False)
        pad, inner = " " * (indent * level), " " * (indent * (level + 1))
        if isinstance(v, Mapping):
            if not v:
                return "{}"
            items = []
            for k, x in v.items():
                if not isinstance(k, str):
                    raise TypeError(f"JSON object keys must be strings, got {k!r}")
                items.append(f"{inner}{json.dumps(k)}: {fmt(x, level + 1)}")
            return "{\n" + ",\n".join(items) + "\n" + pad + "}"
        if isinstance(v, list | tuple):
            if all(scalar(x) for x in v):
                return "[" + ", ".join(fmt(x, level + 1) for x in v) + "]"
            return "[\n" + ",\n".join(inner + fmt(x, level + 1) for x in v) + "\n" + pad + "]"
        raise TypeError(f"not JSON serialisable: {type(v).__name__}")

    return fmt(obj, 0)


def write_json_atomic(path: str | os.PathLike[str], obj: Any) -> None:
    """Write ``obj`` as JSON (UTF-8, indented, no NaN or Infinity) to ``path`` atomically.

    The text goes to a temporary file in the same directory, is flushed to disk and then
    replaces ``path`` (``os.replace``): readers see the old file or the new one, never a part.
    Raises ValueError (nothing written) for a non-finite number, OSError for I/O problems.
    """
    target = Path(path)
    text = dumps(obj) + "\n"
    tmp = target.parent / f".{target.name}.{secrets.token_hex(6)}.tmp"
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
