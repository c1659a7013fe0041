"""Several runs side by side: ``flipper report A.bag B.mcap ... --out DIR`` (``comparison.png``).

One figure, each run one colour, against the arc length s along its plan's heading (so runs
of different speeds line up on the terrain): the lateral deviation from the run's own plan,
the tracked pitch and roll (solid) with the plan's (dotted), and the measured front and
rear left flippers. It is meant for the authors' real runs beside ours on the same map.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

from shared.kinematics import ALPHA_L, BETA_L, PITCH, ROLL

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ComparedRun:
    """One run of the comparison: its label, its analysis against its plan and its log."""

    label: str
    analysis: Any  # shared.run_report.RunAnalysis
    log: Any  # shared.run_report.RunLog


def state_arc_length(pose_t: FloatArray, s: FloatArray, state_t: FloatArray) -> FloatArray:
    """s (J,) at the servo-state times ``state_t`` (J,), interpolated from the used poses'
    times ``pose_t`` (n,, ascending) and their s (n,); NaN outside the poses' time span."""
    out = np.full(state_t.shape, np.nan)
    if pose_t.size < 2:
        return out
    inside = (state_t >= pose_t[0]) & (state_t <= pose_t[-1])
    out[inside] = np.interp(state_t[inside], pose_t, s)
    return out


def comparison_figure(runs: Sequence[ComparedRun], title: str) -> Figure:
    """The side-by-side figure of ``runs`` (at least one)."""
    if not runs:
        raise ValueError("nothing to compare")
    fig = Figure(figsize=(13, 9), layout="constrained")
    fig.suptitle(title)
    axes = fig.subplots(2, 2, sharex=True)
    ax_lat, ax_fl = axes[0]
    ax_pitch, ax_roll = axes[1]
    colours = [f"C{i % 10}" for i in range(len(runs))]
    for run, c in zip(runs, colours, strict=True):
        a = run.analysis
        ax_lat.plot(a.s, 1e3 * a.lateral, color=c, lw=1.2, label=run.label)
        ax_pitch.plot(a.s, np.degrees(a.pitch), color=c, lw=1.2, label=run.label)
        ax_pitch.plot(a.plan_s, np.degrees(a.plan_q[:, PITCH]), color=c, lw=0.8, ls=":")
        ax_roll.plot(a.s, np.degrees(a.roll), color=c, lw=1.2, label=run.label)
        ax_roll.plot(a.plan_s, np.degrees(a.plan_q[:, ROLL]), color=c, lw=0.8, ls=":")
        ss = state_arc_length(a.pose_t, a.s, run.log.state_t)
        fl = run.log.state_flippers
        ax_fl.plot(ss, np.degrees(fl[:, 0]), color=c, lw=1.2, label=f"{run.label}: alpha_l")
        ax_fl.plot(ss, np.degrees(fl[:, 2]), color=c, lw=1.0, ls="--", label=f"{run.label}: beta_l")
        ax_fl.plot(a.plan_s, np.degrees(a.plan_q[:, ALPHA_L]), color=c, lw=0.6, ls=":")
        ax_fl.plot(a.plan_s, np.degrees(a.plan_q[:, BETA_L]), color=c, lw=0.6, ls=":")
    ax_lat.set_title("lateral deviation from each run's plan")
    ax_lat.set_ylabel("mm (left > 0)")
    ax_fl.set_title("measured left flippers (solid alpha_l, dashed beta_l; plans dotted)")
    ax_fl.set_ylabel("deg (tip up > 0)")
    ax_pitch.set_title("pitch (tracked solid, plan dotted; > 0 nose down)")
    ax_pitch.set_ylabel("deg")
    ax_roll.set_title("roll (tracked solid, plan dotted; > 0 left side up)")
    ax_roll.set_ylabel("deg")
    for ax in (ax_pitch, ax_roll):
        ax.set_xlabel("s along the plan's heading (m)")
    for ax in (ax_lat, ax_fl, ax_pitch, ax_roll):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    return fig


def comparison_rows(summaries: Sequence[tuple[str, dict[str, Any]]]) -> list[dict[str, Any]]:
    """One row per run of the figures a comparison table needs (JSON-ready)."""
    keys = (
        "success",
        "final_position_error",
        "max_lateral_error",
        "rms_lateral_error",
        "max_pitch_error",
        "max_roll_error",
        "max_flipper_lag",
        "drive_duration",
        "valid_poses",
    )
    return [{"run": label, **{k: s.get(k) for k in keys}} for label, s in summaries]


def write_comparison(
    runs: Sequence[ComparedRun], summaries: Sequence[dict[str, Any]], out: Path
) -> list[str]:
    """``out/comparison.png`` and ``out/comparison.json``; the file names written."""
    from shared.plan_io import write_json_atomic
    from shared.run_report import save_figure

    title = "runs side by side: " + ", ".join(r.label for r in runs)
    save_figure(comparison_figure(runs, title), out / "comparison.png")
    rows = comparison_rows([(r.label, s) for r, s in zip(runs, summaries, strict=True)])
    write_json_atomic(out / "comparison.json", {"runs": rows})
    return ["comparison.png", "comparison.json"]


__all__ = [
    "ComparedRun",
    "comparison_figure",
    "comparison_rows",
    "state_arc_length",
    "write_comparison",
]
