"""``flipper report RUN.mcap --out DIR``: the main job's run report, rebuilt from a recording.

The recording (``flipper-recorder``, ``shared.recording``) holds the run's plan, its pose,
command, servo-state and status streams with their receive times, and the deployment; the
report is the one ``flipper demo`` writes (``shared.run_report.write_run_report``), with the
recording's metadata (and whether it was cut short) in ``summary.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from shared.plan_io import PlanFileError
from shared.recording import RecordingError, read_recording, run_log_from_samples
from shared.robot import RobotFileError, robot_from_dict

EXIT_OK, EXIT_BAD_INPUT = 0, 2


def report_from_recording(path: Path, out: Path) -> dict[str, Any]:
    """Write the run report of the recording at ``path`` into ``out``; returns its summary.
    RecordingError when the file is not a readable run recording."""
    from shared.run_report import write_run_report

    rec = read_recording(path)
    rp = rec.plan()
    try:
        robot = robot_from_dict(dict(rp.plan["robot"]), "the recorded plan's robot")
    except (KeyError, TypeError, RobotFileError) as exc:
        raise RecordingError(f"{path}: the recorded plan has no valid robot: {exc}") from None
    log = run_log_from_samples(rec.samples, rec.t0)
    extra = {
        "recording": str(path),
        "run_id": rp.run_id,
        "recording_truncated": rec.truncated,
        "recorder": rec.metadata.get("recorder"),
        "recorded_keys": {k: len(v) for k, v in sorted(rec.samples.items())},
    }
    try:
        return write_run_report(rp.plan, log, robot, out, extra=extra)
    except PlanFileError as exc:
        raise RecordingError(f"{path}: the recorded plan is not valid: {exc}") from None


def _cmd_report(args: argparse.Namespace) -> int:
    try:
        summary = report_from_recording(args.recording, args.out)
    except RecordingError as exc:
        sys.stderr.write(f"flipper report: {exc}\n")
        return EXIT_BAD_INPUT
    verdict = "SUCCESS" if summary.get("success") else "FAILED"
    cut = " (the recording was cut short)" if summary.get("recording_truncated") else ""
    sys.stdout.write(
        f"flipper report: run {summary['run_id']}: {verdict}{cut}; report in {args.out}/\n"
    )
    return EXIT_OK


def add_report_command(sub: Any) -> None:
    p = sub.add_parser(
        "report",
        help="rebuild a run's report from its MCAP recording",
        description="Rebuild the main job's run report (summary.json and the figures) from a "
        "recording made by flipper-recorder. Exit codes: 0 written, 2 not a readable recording.",
    )
    p.add_argument("recording", type=Path, metavar="RUN.mcap", help="the run's recording")
    p.add_argument("--out", type=Path, required=True, help="directory for the report")
    p.set_defaults(func=_cmd_report)
