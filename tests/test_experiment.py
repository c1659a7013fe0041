"""``flipper experiment`` (shared.experiment): its pure parts, and a reduced experiment that
runs end to end in the MuJoCo world and writes its tables (issue 5)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from shared.experiment import (
    ANGLES,
    PAPER_TABLE,
    Case,
    ExperimentError,
    Settings,
    baseline_doc,
    paper_cases,
    parse_cases,
    perturbations,
    run_experiment,
    table_markdown,
)
from shared.kinematics import ALPHA_L, OX, OY
from shared.plan_io import dicts_to_configurations, validate_plan


def test_cases_and_starts() -> None:
    cases = paper_cases()
    assert len(cases) == 30 and cases[0] == Case("step:angle=0", "step", 0)
    assert {c.kind for c in cases} == {"step", "ramp", "iramp"}
    got = parse_cases("step:angle=20; ramp:angle=5,high=0.15 ;flat")
    assert [(c.kind, c.angle) for c in got] == [("step", 20), (None, None), (None, None)]
    with pytest.raises(ExperimentError, match="no case"):
        parse_cases(" ; ")
    with pytest.raises(ExperimentError, match="same name"):
        parse_cases("flat;flat")
    p = perturbations(500, 7, 0.01, 2.0)
    assert p.shape == (500, 2)
    assert np.abs(p[:, 0]).max() <= 0.01 and np.abs(p[:, 1]).max() <= np.radians(2.0)
    assert p[:, 0].std() > 0.004  # spread over the range, not a constant
    assert np.array_equal(p, perturbations(500, 7, 0.01, 2.0))
    assert not np.array_equal(p, perturbations(500, 8, 0.01, 2.0))


def test_the_baseline_is_a_straight_path_with_the_flippers_held() -> None:
    s = Settings(baseline_posture=(0.3, 0.3, -0.2, -0.2))
    doc = baseline_doc("step:angle=0", s)
    validate_plan(doc)
    q = dicts_to_configurations(doc["configurations"])
    assert q[0, OX] == 0.0 and q[-1, OX] == pytest.approx(s.goal)
    assert np.all(np.diff(q[:, OX]) > 0) and np.all(q[:, OY] == 0.0)
    assert np.all(q[:, ALPHA_L:] == np.array(s.baseline_posture))
    assert "no planning" in doc["planner"]["name"] or "held" in doc["planner"]["name"]


def test_the_table_counts_each_case_s_successes() -> None:
    """Synthetic results: each cell is successes / runs of its case, variant and friction,
    the paper's table is METHOD's, and other maps get their own rows."""
    runs = []
    for k, ok in enumerate([True, False, True]):
        runs.append(
            {
                "case": "step:angle=20",
                "variant": "planned",
                "friction": 0.7,
                "start": k,
                "success": ok,
            }
        )
    runs.append(
        {
            "case": "step:angle=20",
            "variant": "baseline",
            "friction": 0.7,
            "start": 0,
            "success": False,
        }
    )
    runs.append(
        {"case": "flat", "variant": "planned", "friction": 0.7, "start": 0, "success": True}
    )
    md = table_markdown(runs, [Case("step:angle=20", "step", 20), Case("flat")], [0.7])
    planned, baseline, paper = md.split("**")[2], md.split("**")[4], md.split("**")[6]
    step_row = [ln for ln in planned.splitlines() if ln.startswith("| step |")][0]
    cells = [c.strip() for c in step_row.strip("|").split("|")][1:]
    assert cells[ANGLES.index(20)] == "2/3" and cells.count("") == len(ANGLES) - 1
    assert "| step |" in baseline and "0/1" in baseline
    paper_step = [ln for ln in paper.splitlines() if ln.startswith("| step |")][0]
    assert paper_step.split("|")[2 + ANGLES.index(35)].strip() == str(PAPER_TABLE["step"][35])
    assert "| flat | planned | 0.7 | 1/1 |" in md


@pytest.mark.slow
def test_a_reduced_experiment_runs_and_is_resumable(tmp_path: Path) -> None:
    """Three cases, two starts each, planned and baseline, in MuJoCo: every run has its file
    and its verdict, the tables are written, the flat case succeeds, and a second call runs
    nothing again; other settings in the same folder are refused."""
    cases = parse_cases("flat;step:angle=0;iramp:angle=0")
    settings = Settings(starts=2, max_time=40.0)
    out = tmp_path / "exp"
    seen: list[str] = []
    results = run_experiment(cases, [0.7], settings, out, jobs=1, progress=seen.append)
    assert len(results) == 3 * 2 * 2
    assert len(list((out / "runs").rglob("*.json"))) == 12
    flat = [r for r in results if r["case"] == "flat"]
    assert all(r["success"] for r in flat), [(r["variant"], r["outcome"]) for r in flat]
    for r in results:
        assert r["outcome"] in ("done", "stopped", "stalled", "rollover", "timeout", "world_error")
        assert r["success"] == all(r["checks"].values())
        assert set(r["peak_flipper_torque"]) == {"alpha_l", "alpha_r", "beta_l", "beta_r"}
    md = (out / "results.md").read_text(encoding="utf-8")
    assert "The paper's real robot" in md and "| flat | planned | 0.7 | 2/2 |" in md
    assert (out / "results.png").stat().st_size > 10_000
    assert (out / "cases" / "step_angle_0" / "position.png").is_file()
    assert any(s.startswith("[12/12]") for s in seen)
    rows = json.loads((out / "results.json").read_text(encoding="utf-8"))["runs"]
    assert len(rows) == 12
    t0 = time.monotonic()
    seen.clear()
    again = run_experiment(cases, [0.7], settings, out, jobs=1, progress=seen.append)
    assert time.monotonic() - t0 < 20 and "12 runs already done, 0 to run" in " ".join(seen)
    assert sorted(json.dumps(r, sort_keys=True) for r in again) == sorted(
        json.dumps(r, sort_keys=True) for r in results
    )
    with pytest.raises(ExperimentError, match="other settings"):
        run_experiment(cases, [0.7], Settings(starts=3), out, jobs=1)


def test_each_disagreement_with_the_paper_gets_a_sentence() -> None:
    """A case the paper's robot crossed but the simulation did not (or the other way) gets
    one sentence saying what the simulated runs did; agreeing cases get none."""
    from shared.experiment import disagreements

    def run(case: str, ok: bool, outcome: str, s: float, reason: str | None = None) -> dict:
        return {
            "case": case,
            "variant": "planned",
            "friction": 0.7,
            "success": ok,
            "outcome": outcome,
            "reason": reason,
            "final_s": s,
            "checks": {},
            "peak_pitch": 0.5,
            "peak_roll": 0.1,
        }

    runs = [run("step:angle=0", False, "stalled", 0.445) for _ in range(3)]
    runs += [run("step:angle=5", True, "done", 0.688) for _ in range(3)]  # agrees (1)
    runs += [run("step:angle=35", True, "done", 0.688) for _ in range(2)]
    runs += [run("step:angle=35", False, "stopped", 0.5, "corridor: 5.1 cm to the right")]
    runs += [run("iramp:angle=35", False, "stopped", 0.4, "corridor: 5.0 cm")]  # agrees (0)
    why = disagreements(runs, 0.7)
    assert len(why) == 2, why
    assert why[0].startswith("step 0 deg (the paper's robot succeeded, here 0/3)")
    assert "3 of 3 runs stalled at s = 0.445 m" in why[0]
    assert why[1].startswith("step 35 deg (the paper's robot failed, here 2/3)")
    assert "2 of 3 simulated runs crossed (peak pitch 29 deg, roll 6 deg)" in why[1]


def test_the_stack_engine_runs_one_stack_at_a_time(tmp_path: Path) -> None:
    with pytest.raises(ExperimentError, match="one stack at a time"):
        run_experiment(parse_cases("flat"), [0.7], Settings(engine="stack"), tmp_path / "x", jobs=2)
    with pytest.raises(ExperimentError, match="engine"):
        Settings(engine="warp")
    with pytest.raises(ExperimentError, match="speed"):
        Settings(engine="stack", speed=0.0)
