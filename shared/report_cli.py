"""``flipper report RUN [RUN ...] --out DIR``: the main job's run report, rebuilt from runs.

A run is a recording (``flipper-recorder``, ``shared.recording``: the run's plan, its pose,
command, servo-state and status streams with their receive times, and the deployment) or
one of the authors' real runs, a ROS 1 bag named like its map (``step_20.bag``,
``shared.authors_runs``). The report is the one ``flipper demo`` writes
(``shared.run_report.write_run_report``), with the run's source in ``summary.json``.

With one run the report goes into DIR; with several, each into ``DIR/<name>/`` (the file's
stem, numbered when two share one) and ``DIR/comparison.png`` and ``comparison.json`` put
them side by side (``shared.report_compare``). Every run is read before anything is
written: one bad file writes nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from shared.authors_runs import AuthorsRunError, ReportInputs, bag_report_inputs
from shared.plan_io import PlanFileError
from shared.recording import RecordingError, read_recording, run_log_from_samples
from shared.robot import RobotFileError, robot_from_dict

EXIT_OK, EXIT_BAD_INPUT = 0, 2


class RunFileError(ValueError):
    """A run file that cannot be reported; the message names it."""


def recording_report_inputs(path: Path) -> ReportInputs:
    """The report's inputs of the recording at ``path``; RecordingError when it is not a
    readable run recording."""
    rec = read_recording(path)
    rp = rec.plan()
    try:
        robot = robot_from_dict(dict(rp.plan["robot"]), "the recorded plan's robot")
    except (KeyError, TypeError, RobotFileError) as exc:
        raise RecordingError(f"{path}: the recorded plan has no valid robot: {exc}") from None
    extra = {
        "recording": str(path),
        "run_id": rp.run_id,
        "recording_truncated": rec.truncated,
        "recorder": rec.metadata.get("recorder"),
        "recorded_keys": {k: len(v) for k, v in sorted(rec.samples.items())},
    }
    log = run_log_from_samples(rec.samples, rec.t0, rp.run_id)
    return ReportInputs(dict(rp.plan), log, robot, extra)


def report_inputs(path: Path) -> ReportInputs:
    """A bag (``.bag``: the authors') or a recording; RunFileError naming the file."""
    try:
        if path.suffix == ".bag":
            return bag_report_inputs(path)
        return recording_report_inputs(path)
    except (RecordingError, AuthorsRunError) as exc:
        raise RunFileError(str(exc)) from None


def write_report(r: ReportInputs, out: Path) -> dict[str, Any]:
    from shared.run_report import write_run_report

    try:
        return write_run_report(
            r.plan, r.log, r.robot, out, extra=r.extra, follower_states=r.follower_states
        )
    except PlanFileError as exc:
        raise RunFileError(
            f"{r.extra.get('recording')}: the run's plan is not valid: {exc}"
        ) from None


def report_from_recording(path: Path, out: Path) -> dict[str, Any]:
    """Write the run report of the run file at ``path`` into ``out``; returns its summary."""
    return write_report(report_inputs(path), out)


def _labels(paths: list[Path]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for p in paths:
        n = seen.get(p.stem, 0)
        seen[p.stem] = n + 1
        out.append(p.stem if n == 0 else f"{p.stem}-{n + 1}")
    return out


def report_runs(paths: list[Path], out: Path) -> list[tuple[str, dict[str, Any]]]:
    """The reports of ``paths`` (one: into ``out``; several: ``out/<label>/`` and the
    comparison); (label, summary) per run. Every file is read before anything is written."""
    from shared.report_compare import ComparedRun, write_comparison
    from shared.run_report import analyse_run

    inputs = [report_inputs(p) for p in paths]
    labels = _labels(paths)
    if len(paths) == 1:
        return [(labels[0], write_report(inputs[0], out))]
    summaries = [write_report(r, out / label) for r, label in zip(inputs, labels, strict=True)]
    runs = [
        ComparedRun(label, analyse_run(r.plan, r.log, r.robot), r.log)
        for r, label in zip(inputs, labels, strict=True)
    ]
    write_comparison(runs, summaries, out)
    return list(zip(labels, summaries, strict=True))


def _cmd_report(args: argparse.Namespace) -> int:
    try:
        results = report_runs(list(args.runs), args.out)
    except RunFileError as exc:
        sys.stderr.write(f"flipper report: error: {exc}\n")
        return EXIT_BAD_INPUT
    for label, summary in results:
        verdict = "SUCCESS" if summary.get("success") else "FAILED"
        cut = " (the recording was cut short)" if summary.get("recording_truncated") else ""
        where = args.out if len(results) == 1 else args.out / label
        for w in summary.get("warnings", []):
            sys.stdout.write(f"flipper report: run {summary['run_id']}: warning: {w}\n")
        sys.stdout.write(
            f"flipper report: run {summary['run_id']}: {verdict}{cut}; report in {where}/\n"
        )
    if len(results) > 1:
        sys.stdout.write(f"flipper report: side by side in {args.out}/comparison.png\n")
    return EXIT_OK


def add_report_command(sub: Any) -> None:
    p = sub.add_parser(
        "report",
        help="rebuild run reports from MCAP recordings or the authors' bags",
        description="Rebuild the main job's run report (summary.json and the figures) from a "
        "recording made by flipper-recorder, or from one of the authors' real runs (a ROS 1 "
        "bag named like its map, e.g. step_20.bag). Several runs: one report each in "
        "OUT/<name>/ and comparison.png side by side. Exit codes: 0 written, 2 a file that "
        "is not a readable run (nothing written).",
    )
    p.add_argument(
        "runs", type=Path, nargs="+", metavar="RUN", help="RUN.mcap recordings or RUN.bag files"
    )
    p.add_argument("--out", type=Path, required=True, help="directory for the report")
    p.set_defaults(func=_cmd_report)
