"""``flipper experiment --engine stack``: the experiment's runs made by the whole stack of
services on the MuJoCo world's clock (``[time] source = "sim"``, twice real time), beside the
lockstep engine's runs of the same case (issue 5)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from shared.experiment import Settings, parse_cases, run_experiment

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.xdist_group("realtime")]

SPEED = 10.0  # at most: the world waits for the services' answers (lockstep)
FRICTION = 1.0  # where the planned run crosses step:angle=0 (README: 3/3 lockstep runs)


def test_the_stack_engine_runs_a_case_as_the_lockstep_engine_does(tmp_path: Path) -> None:
    cases = parse_cases("step:angle=0")
    results = {}
    for engine in ("lockstep", "stack"):
        settings = Settings(starts=1, max_time=40.0, engine=engine, speed=SPEED)
        out = tmp_path / engine
        seen: list[str] = []
        rows = run_experiment(cases, [FRICTION], settings, out, jobs=1, progress=seen.append)
        assert len(rows) == 2, rows  # planned and baseline
        for r in rows:
            assert r["engine"] == engine
            assert r["success"] == all(r["checks"].values())
        results[engine] = {r["variant"]: r for r in rows}
        assert (out / "results.md").is_file() and (out / "cases" / "step_angle_0").is_dir()
        print(
            engine,
            [
                (v, r["outcome"], r["final_s"], r["real_time_factor"])
                for v, r in results[engine].items()
            ],
        )
    lock, stack = results["lockstep"], results["stack"]
    # the planned run climbs the 9.5 cm step in both engines; both engines agree on each run
    assert lock["planned"]["success"], lock["planned"]
    for variant in ("planned", "baseline"):
        a, b = lock[variant], stack[variant]
        assert (a["success"], a["outcome"]) == (b["success"], b["outcome"]), (a, b)
        assert abs(a["final_s"] - b["final_s"]) < 0.01, (variant, a["final_s"], b["final_s"])
    # the stack ran on the world's clock: no faster than SPEED
    rtf = stack["planned"]["real_time_factor"]
    assert 0.5 < rtf <= 1.05 * SPEED, rtf
    logs = list((tmp_path / "stack" / "runs").rglob("*-logs/follower.log"))
    assert logs, "the stack's service logs are kept beside each run"
    assert "timers on the simulated world's clock" in logs[0].read_text(encoding="utf-8")
    doc = json.loads((tmp_path / "stack" / "settings.json").read_text(encoding="utf-8"))
    assert doc["engine"] == "stack" and doc["speed"] == SPEED
