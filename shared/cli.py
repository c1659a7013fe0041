"""The ``flipper`` command line (console script ``flipper = shared.cli:main``).

Sub-commands:

``flipper plan MAP [--start X Y] [--goal X Y] [--robot robot.toml] [--step M]
[--config planner.toml] --out plan.json [--figure plan.png] [-v]``
    Plan a path over MAP (an ``.npz`` map, one of the authors' ``.png`` maps or a scenario
    spec such as ``step:angle=20``) from S_middle,2 at the start to the goal's projection on
    the heading, and write the plan (``docs/plan-format.md``) and optionally a figure.

Exit codes: 0 success; 1 internal error (a bug; ``-v`` shows the traceback); 2 bad input
(including usage errors), nothing written; 3 no valid path (refusal): the plan is not written,
the figure (if asked) shows the partial path and the failure point.

Every output file is written atomically (temporary file in the same directory, then
``os.replace``), so a failed or interrupted run leaves no partial file behind.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import secrets
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from shared.elevation import ElevationMap, MapError
from shared.inflation import inflate_map
from shared.maps import DEFAULT_GOAL, DEFAULT_START, load_map
from shared.plan_io import (
    PlanFileError,
    configurations_to_dicts,
    plan_to_dict,
    refusal_to_dict,
    write_json_atomic,
)
from shared.planner import PlanInputError, Planner, PlanResult
from shared.planner_config import PlannerConfig
from shared.robot import RobotFileError, RobotModel, load_robot
from shared.toml_file import read_toml

log = logging.getLogger(__name__)

PROG = "flipper"
EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_BAD_INPUT = 2
EXIT_NO_PATH = 3


class BadInputError(ValueError):
    """Bad input found by the CLI itself (arguments, paths, config file)."""


_BAD_INPUT: tuple[type[BaseException], ...] = (
    BadInputError,
    MapError,
    RobotFileError,
    PlanFileError,
    ValidationError,
    OSError,
    PlanInputError,
)


# ---------------------------------------------------------------------------------------------
# logging


class _StderrHandler(logging.Handler):
    """Writes to the *current* ``sys.stderr`` (so redirection and capture see it)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
        except Exception:  # pragma: no cover - logging must never raise
            self.handleError(record)


def _setup_logging(verbosity: int) -> None:
    logger = logging.getLogger("shared")
    for h in list(logger.handlers):
        if isinstance(h, _StderrHandler):
            logger.removeHandler(h)
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logger.addHandler(handler)
    logger.propagate = False  # one line per record, even where a service set up the root's
    logger.setLevel(logging.DEBUG if verbosity > 0 else logging.WARNING)


# ---------------------------------------------------------------------------------------------
# argument parsing


def add_start_goal_options(p: argparse.ArgumentParser) -> None:
    """``--start X Y`` and ``--goal X Y`` (m), as ``flipper plan`` and ``flipper demo`` take
    them (defaults: ``shared.maps.DEFAULT_START``, ``DEFAULT_GOAL``)."""
    p.add_argument(
        "--start",
        nargs=2,
        type=float,
        metavar=("X", "Y"),
        default=list(DEFAULT_START),
        help="start of S_middle,2 in the world frame (m); default: %(default)s",
    )
    p.add_argument(
        "--goal",
        nargs=2,
        type=float,
        metavar=("X", "Y"),
        default=list(DEFAULT_GOAL),
        help="goal (m); the plan ends at its projection on the heading; default: %(default)s",
    )


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Configuration-space flipper planning on 3D terrain for tracked robots "
        "with four flippers.",
        epilog="exit codes: 0 ok, 1 internal error (operator commands: no answer), 2 bad input,"
        " 3 no valid path (operator commands: refused), 4 the run stopped or did not succeed"
        " (execute --wait, demo)",
    )
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, dest="verbose_main", help="debug logging"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    p = sub.add_parser(
        "plan",
        help="plan a path over a map and write it as JSON",
        description="Plan a path of configurations over MAP from S_middle,2 at the start to "
        "the goal's projection on the heading (start -> goal). Writes the plan "
        "(docs/plan-format.md) to --out and, if asked, a figure to --figure.",
        epilog="MAP: an .npz map (heights, resolution, origin[, layout]), one of the authors' "
        "PNG maps (step_*.png, ramp_*.png, iramp_*.png, con_ramp.png) or a scenario spec: "
        "flat, step[:angle=,height=,distance=,size=], ramp/iramp[:angle=,high=,low=,distance=,"
        "size=], stairs[:rise=,run=,steps=]; every scenario also takes resolution= (m). "
        "Exit codes: 0 plan written, 1 internal error, 2 bad input (nothing written), "
        "3 no valid path (no plan written; the figure shows the partial path).",
    )
    p.add_argument("map", metavar="MAP", help="map file (.npz, authors' .png) or scenario spec")
    add_start_goal_options(p)
    p.add_argument("--robot", type=Path, help="robot TOML file (default: the built-in robot)")
    p.add_argument("--step", type=float, help="advance per step (m; overrides the config)")
    p.add_argument(
        "--config", type=Path, help="TOML file of planner settings (PlannerConfig fields)"
    )
    p.add_argument("--out", type=Path, required=True, help="where to write the plan (JSON)")
    p.add_argument("--figure", type=Path, help="where to write a figure of the plan (PNG)")
    p.add_argument("-v", "--verbose", action="count", default=0, help="debug logging")
    p.set_defaults(func=_cmd_plan)
    from shared.operator_cli import add_operator_commands

    add_operator_commands(sub)
    from shared.demo import add_demo_command

    add_demo_command(sub)
    from shared.calibrate import add_calibrate_command

    add_calibrate_command(sub)
    from shared.security import add_security_command

    add_security_command(sub)
    from shared.report_cli import add_report_command

    add_report_command(sub)
    from shared.experiment import add_experiment_command

    add_experiment_command(sub)
    return parser


# ---------------------------------------------------------------------------------------------
# input checks


def _point(values: Sequence[float], name: str) -> tuple[float, float]:
    x, y = float(values[0]), float(values[1])
    if not (math.isfinite(x) and math.isfinite(y)):
        raise BadInputError(f"--{name} must be two finite numbers (m), got {x} {y}")
    return x, y


def _output_path(path: Path, option: str) -> Path:
    """``path`` if a file can be written there: its directory exists and is writable."""
    if str(path) == "" or path.name in ("", ".", ".."):
        raise BadInputError(f"{option} {path}: not a file name")
    parent = path.parent
    if not parent.exists():
        raise BadInputError(f"{option} {path}: directory {parent} does not exist")
    if not parent.is_dir():
        raise BadInputError(f"{option} {path}: {parent} is not a directory")
    if path.is_dir():
        raise BadInputError(f"{option} {path}: is a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise BadInputError(f"{option} {path}: directory {parent} is not writable")
    return path


def _format_validation(exc: ValidationError) -> str:
    return "; ".join(
        f"{'.'.join(str(x) for x in err['loc']) or '(file)'}: {err['msg']}" for err in exc.errors()
    )


def load_planner_config(path: Path | None) -> PlannerConfig:
    """Planner settings from a TOML file of PlannerConfig fields (top level, or in a
    ``[planner]`` table); the defaults when ``path`` is None. BadInputError for any problem."""
    if path is None:
        return PlannerConfig.model_validate({})
    data = read_toml(path, "config file", BadInputError)
    if set(data) == {"planner"} and isinstance(data["planner"], dict):
        data = data["planner"]
    try:
        return PlannerConfig.model_validate(data)
    except ValidationError as exc:
        raise BadInputError(f"config file {path}: {_format_validation(exc)}") from None


def _with_step(cfg: PlannerConfig, step: float | None) -> PlannerConfig:
    if step is None:
        return cfg
    if not math.isfinite(step) or step <= 0.0:
        raise BadInputError(f"--step must be a positive number of metres, got {step:g}")
    try:
        return PlannerConfig.model_validate({**cfg.model_dump(), "step": step})
    except ValidationError as exc:
        raise BadInputError(f"--step {step:g}: {_format_validation(exc)}") from None


# ---------------------------------------------------------------------------------------------
# plan


@dataclass(frozen=True)
class _Job:
    start: tuple[float, float]
    goal: tuple[float, float]
    out: Path
    figure: Path | None
    cfg: PlannerConfig
    robot: RobotModel
    emap: ElevationMap
    inflated: ElevationMap


def _prepare(args: argparse.Namespace) -> _Job:
    """Every check that needs no planning, cheapest first; raises one of _BAD_INPUT."""
    start = _point(args.start, "start")
    goal = _point(args.goal, "goal")
    out = _output_path(args.out, "--out")
    figure = _output_path(args.figure, "--figure") if args.figure is not None else None
    if figure is not None and figure.resolve() == out.resolve():
        raise BadInputError(f"--out and --figure are the same file ({out})")
    if figure is not None:
        try:
            import shared.figures  # noqa: F401  (lazy: matplotlib only when a figure is asked)
        except ImportError as exc:
            raise BadInputError(f"--figure: the figure module is not available ({exc})") from None
    cfg = _with_step(load_planner_config(args.config), args.step)
    robot = load_robot(args.robot)
    log.debug("robot %s: %s", robot.name, robot.geometry)
    emap = load_map(args.map, start, goal)
    log.debug("map %s: shape %s, %g m/cell", emap.source, emap.shape, emap.resolution)
    t0 = time.perf_counter()
    try:
        inflated = inflate_map(emap, robot.geometry.wheel_radius)
    except MapError:
        raise
    except ValueError as exc:
        raise BadInputError(f"{emap.source}: cannot inflate the map: {exc}") from None
    log.debug("inflated in %.3f s", time.perf_counter() - t0)
    return _Job(start, goal, out, figure, cfg, robot, emap, inflated)


def _title(job: _Job) -> str:
    (sx, sy), (gx, gy) = job.start, job.goal
    return (
        f"flipper plan {job.emap.source}: start ({sx:g}, {sy:g}) -> goal ({gx:g}, {gy:g}), "
        f"step {job.cfg.step:g} m"
    )


def _write_figure(
    job: _Job, configurations: list[dict[str, Any]], refusal: dict[str, Any] | None
) -> None:
    """The figure, atomically (rendered to a temporary file, then renamed)."""
    from shared.figures import plot_plan

    assert job.figure is not None
    target = job.figure
    tmp = target.parent / f".{target.name}.{secrets.token_hex(6)}.tmp.png"
    try:
        plot_plan(tmp, job.inflated, job.robot, configurations, title=_title(job), refusal=refusal)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _run_planner(job: _Job) -> PlanResult:
    log.debug("planning with %s", job.cfg)
    return Planner(job.inflated, job.robot, job.cfg).plan(job.start, job.goal)


def _err(prog: str, message: str) -> None:
    one_line = " ".join(str(message).split())
    sys.stderr.write(f"{prog}: error: {one_line}\n")


def _cmd_plan(args: argparse.Namespace) -> int:
    prog = f"{PROG} plan"
    try:
        job = _prepare(args)
        result = _run_planner(job)
    except _BAD_INPUT as exc:
        if isinstance(exc, ValidationError):
            _err(prog, _format_validation(exc))
        elif isinstance(exc, OSError) and not str(exc):
            _err(prog, f"{type(exc).__name__}")
        else:
            _err(prog, str(exc))
        return EXIT_BAD_INPUT

    if result.refusal is not None:
        return _refused(prog, job, result)

    doc = plan_to_dict(
        result,
        emap=job.emap,
        inflated=job.inflated,
        robot=job.robot,
        start=job.start,
        goal=job.goal,
        step=job.cfg.step,
        cfg=job.cfg,
    )
    try:
        write_json_atomic(job.out, doc)
    except OSError as exc:
        _err(prog, f"--out {job.out}: cannot write the plan ({exc})")
        return EXIT_BAD_INPUT
    configurations = doc["configurations"]
    where = f"plan {job.out}"
    if job.figure is not None:
        try:
            _write_figure(job, configurations, None)
        except Exception as exc:
            log.debug("figure failed", exc_info=True)
            _err(prog, f"the plan was written to {job.out}, but the figure failed: {exc}")
            return EXIT_INTERNAL
        where += f", figure {job.figure}"
    length = configurations[-1]["s"] - configurations[0]["s"] if configurations else 0.0
    sys.stdout.write(
        f"{prog}: wrote {where} ({len(configurations)} configurations over {length:.3f} m, "
        f"planning time {doc['planning_time']:.2f} s)\n"
    )
    return EXIT_OK


def _refused(prog: str, job: _Job, result: PlanResult) -> int:
    assert result.refusal is not None
    ref = refusal_to_dict(result.refusal)
    x, y = ref["position"]
    message = " ".join(ref["message"].split())
    sys.stderr.write(
        f"{prog}: no path: s={ref['s']:.3f} m position=({x:.3f}, {y:.3f}) "
        f"check={ref['check']}: {message}\n"
    )
    if job.figure is not None:
        try:
            _write_figure(job, configurations_to_dicts(result, job.robot), ref)
        except Exception as exc:
            log.debug("figure failed", exc_info=True)
            _err(prog, f"the figure of the partial path failed: {exc}")
        else:
            sys.stdout.write(
                f"{prog}: figure of the partial path ({result.configurations.shape[0]} "
                f"configurations) and the failure point: {job.figure}\n"
            )
    return EXIT_NO_PATH


# ---------------------------------------------------------------------------------------------
# entry point


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``flipper`` command line; returns the exit code (see the module docstring)."""
    parser = _build_parser()
    try:
        args = parser.parse_args(list(argv) if argv is not None else None)
    except SystemExit as exc:  # usage errors (2) and --help (0)
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else EXIT_BAD_INPUT)
    _setup_logging(int(args.verbose_main) + int(getattr(args, "verbose", 0)))
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        sys.stderr.write(f"{PROG}: interrupted\n")
        return 130
    except Exception as exc:
        log.debug("internal error", exc_info=True)
        _err(
            f"{PROG} {args.command}",
            f"internal error: {type(exc).__name__}: {exc} (run with -v for the traceback)",
        )
        return EXIT_INTERNAL


if __name__ == "__main__":
    raise SystemExit(main())
