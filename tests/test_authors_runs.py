"""The authors' real runs (ROS 1 bags) as run reports, and runs side by side (issue 6).

The pure conversions are checked against slow loops and synthetic data with known answers;
the bags themselves against what ``../shared/data/README.md`` says of them (where each run
ends, which one stopped) and against what a fit can be trusted with.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from shared.authors_runs import (
    FLIPPER_SERVOS,
    TICKS_PER_RAD,
    authors_configurations,
    authors_plan_document,
    bag_report_inputs,
    fit_position_map,
    hold,
    nearest_configuration,
    plan_pixels,
    read_bag_streams,
)
from shared.kinematics import OX, OY, OZ, PITCH, ROLL, YAW
from shared.maps import shared_data_dir
from shared.robot import load_robot

DATA = shared_data_dir()
RUNS = DATA / "star-center-runs"
pytestmark = pytest.mark.skipif(
    not RUNS.is_dir(), reason=f"the authors' runs are not at {RUNS} (shared/data/README.md)"
)


def test_hold_is_the_latest_value_at_or_before_each_time() -> None:
    rng = np.random.default_rng(3)
    src = np.sort(rng.uniform(0, 10, 40))
    src[5] = src[4]  # a repeated time: the later one wins
    vals = rng.normal(size=(40, 2))
    t = np.concatenate([rng.uniform(-1, 11, 200), src[:10]])
    got, ok = hold(t, src, vals)
    for i, ti in enumerate(t):
        before = np.flatnonzero(src <= ti)
        assert ok[i] == (before.size > 0)
        if before.size:
            assert np.array_equal(got[i], vals[before[-1]])


def test_nearest_configuration_matches_a_loop() -> None:
    rng = np.random.default_rng(4)
    plan = rng.integers(300, 600, size=(30, 4)).astype(float)
    inner = np.zeros((50, 17))
    inner[:, :4] = plan[rng.integers(0, 30, 50)] + rng.normal(0, 0.4, (50, 4))
    idx, dist = nearest_configuration(inner, plan)
    for k in range(50):
        d = [math.dist(inner[k, :4], plan[j]) for j in range(30)]
        assert idx[k] == int(np.argmin(d)) and dist[k] == pytest.approx(min(d))


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_the_position_map_fit_recovers_a_known_servo(direction: float) -> None:
    rng = np.random.default_rng(5)
    angle = np.cumsum(rng.normal(0, 0.02, 500))
    zero = 1733.5
    goal = zero + direction * TICKS_PER_RAD * angle + rng.normal(0, 3, 500)
    goal[::50] += 80  # a few lagging samples: the median offset ignores them
    d, z, rms = fit_position_map(goal, angle)
    assert d == direction
    assert z == pytest.approx(zero, abs=1.0)
    assert rms < 20
    with pytest.raises(ValueError, match="equal"):
        fit_position_map(goal[:3], angle[:4])


@pytest.mark.slow
def test_the_servo_map_is_what_each_bag_fits() -> None:
    """FLIPPER_SERVOS is the authors' robot's: in every bag where the left and right (or
    front and rear) commands differ enough to tell the servos apart, each servo's own fit
    picks the same flipper, direction and zero (within 2 ticks)."""
    from shared.kinematics import FLIPPER_NAMES

    checked = 0
    for bag in sorted(RUNS.glob("*.bag")):
        st = read_bag_streams(bag)
        cmd = st.inner[:, 13:17]
        for topic, (col, direction, zero) in FLIPPER_SERVOS.items():
            s = st.servos[topic]
            held, ok = hold(s.t, st.inner_t, cmd)
            fits = [fit_position_map(s.goal[ok], held[ok, j]) for j in range(4)]
            rms = [f[2] for f in fits]
            best = int(np.argmin(rms))
            others = sorted(rms)[1]
            if others < 2 * rms[best]:
                continue  # two commands alike (e.g. step_0's left and right): not telling
            assert (best, fits[best][0]) == (col, direction), (bag.stem, topic, FLIPPER_NAMES[best])
            assert abs(fits[best][1] - zero) <= 2.0, (bag.stem, topic, fits[best][1])
            checked += 1
    assert checked >= 60  # of 92: most bags tell every servo apart


def test_the_authors_plan_reads_into_method_conventions() -> None:
    """step_20: starts at rest at the origin facing +x, S_l2 to S_r2 is 0.15 m, the last
    configuration is on the step 0.66 m ahead, and most configurations rest on the inflated
    map (README); yaw and pitch are negated (nose up climbing = negative pitch)."""
    robot = load_robot(None)
    q = authors_configurations(DATA / "star-center-plans" / "step_20.mat", "step_20")
    assert q.shape == (46, 10)
    assert np.allclose(q[0], 0.0, atol=1e-12) is False  # z is the inflated floor
    assert q[0, OX] == pytest.approx(0.0) and q[0, OY] == pytest.approx(0.0)
    px = plan_pixels(DATA / "star-center-plans" / "step_20.mat")
    across = np.hypot(px[:, 1] - px[:, 0], px[:, 3] - px[:, 2])
    assert across[0] == 50.0 and across.max() == 50.0  # 0.15 m at rest; a roll shortens it
    assert q[-1, OX] == pytest.approx((579 - 359) * 0.003)
    assert q[:, PITCH].min() < -0.5  # climbing the step: nose up
    assert np.abs(q[:, YAW]).max() < 0.2
    doc = authors_plan_document("step_20", robot, DATA)
    clearance = np.array([c["clearance"] for c in doc["configurations"]])
    assert np.mean(np.abs(clearance) < 0.005) > 0.5
    assert doc["planner"]["planning_time_recorded"] is False


def test_a_completed_run_reports_its_end_and_its_servos() -> None:
    from shared.run_report import run_summary

    r = bag_report_inputs(RUNS / "step_20.bag")
    s = run_summary(r.plan, r.log, r.robot, follower_states=False)
    assert s["success"] and s["checks"]["reached_done"] is None
    assert s["final_position_error"] < 0.03
    # the README: completed runs end 0.678 to 0.692 m ahead
    assert 0.675 < s["final_s"] < 0.695
    assert sorted(r.extra["flipper_servos"].values()) == ["alpha_l", "alpha_r", "beta_l", "beta_r"]
    assert max(r.extra["flipper_map_rms_ticks"].values()) < 30  # ~2.6 deg: lag, not a bad map
    assert r.extra["target_match_max_pixels"] == 0.0  # each target is one of the plan's
    assert r.extra["orientation_flips_dropped"] > 0
    # the measured flippers follow the commands (the fit is on goal, this is on present)
    assert s["max_flipper_lag"] < math.radians(20)
    assert np.isnan(r.log.command_track_left).all()  # not in SI in the bags
    assert np.nanmax(np.abs(r.log.state_track_left)) > 0.05  # m/s, driving


def test_the_run_that_stopped_early_fails() -> None:
    """step_35 stopped at about 0.40 m (README): FAILED on the final position."""
    from shared.run_report import run_summary

    r = bag_report_inputs(RUNS / "step_35.bag")
    s = run_summary(r.plan, r.log, r.robot, follower_states=False)
    assert not s["success"] and s["checks"]["final_position"] is False
    assert 0.35 < s["final_s"] < 0.45


@pytest.mark.slow
def test_every_authors_run_converts() -> None:
    """All 23 bags: each becomes a report's inputs; the 21 completed ones end where the
    README says, ramp_30 and step_35 at about 0.40 m."""
    from shared.run_report import run_summary

    bags = sorted(RUNS.glob("*.bag"))
    assert len(bags) == 23
    for bag in bags:
        r = bag_report_inputs(bag)
        s = run_summary(r.plan, r.log, r.robot, follower_states=False)
        early = bag.stem in ("ramp_30", "step_35")
        if early:
            assert 0.35 < s["final_s"] < 0.45, bag.stem
        else:
            assert 0.675 < s["final_s"] < 0.695, (bag.stem, s["final_s"])
        assert max(r.extra["flipper_map_rms_ticks"].values()) < 60, bag.stem


def test_flipper_report_puts_a_bag_beside_a_recording(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A recording of a run that followed the authors' step_20 plan exactly, beside their
    real run: one report each and the comparison; a bad file among them writes nothing."""
    from shared.cli import main
    from shared.codec import encode
    from shared.messages import FollowerStatus, Pose, RunPlan
    from shared.plan_io import dicts_to_configurations
    from shared.pose import rigid_body_pose
    from shared.recording import RunFileWriter

    robot = load_robot(None)
    plan = authors_plan_document("step_20", robot, DATA)
    rec = tmp_path / "ours.mcap"
    w = RunFileWriter(rec, {"run_id": "ours"}, "{}")
    s_ns = 1_000_000_000
    w.add("follower/plan", 0, 0, encode(RunPlan(run_id="ours", plan=plan)))
    q = dicts_to_configurations(plan["configurations"])
    positions, quaternions = rigid_body_pose(
        q[:, OX : OZ + 1], q[:, YAW], q[:, PITCH], q[:, ROLL], robot
    )
    for i in range(q.shape[0]):
        pose = Pose(
            position=tuple(float(v) for v in positions[i]),
            orientation=tuple(float(v) for v in quaternions[i]),
            source_stamp=float(i),
        )
        w.add("tracker/pose", (i + 1) * s_ns // 10, (i + 1) * s_ns // 10, encode(pose))
    done = FollowerStatus(state="done", run_id="ours", target_index=45, progress=1.0)
    w.add("follower/status", 5 * s_ns, 5 * s_ns, encode(done))
    w.close({"written": 48, "dropped": 0})
    out = tmp_path / "side"
    bad = tmp_path / "step_20.bag"
    bad.write_bytes(b"not a bag")
    assert main(["report", str(RUNS / "step_20.bag"), str(bad), "--out", str(out)]) == 2
    assert "step_20.bag" in capsys.readouterr().err and not out.exists()
    misnamed = tmp_path / "lab_run.bag"
    misnamed.write_bytes((RUNS / "step_20.bag").read_bytes())
    assert main(["report", str(misnamed), "--out", str(out)]) == 2
    assert "one of the authors' maps" in capsys.readouterr().err and not out.exists()
    assert main(["report", str(RUNS / "step_20.bag"), str(rec), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "authors:step_20: SUCCESS" in text and "comparison.png" in text
    for name in ("step_20", "ours"):
        assert (out / name / "flippers.png").is_file()
    rows = json.loads((out / "comparison.json").read_text(encoding="utf-8"))["runs"]
    assert [r["run"] for r in rows] == ["step_20", "ours"]
    assert rows[1]["max_lateral_error"] < 1e-9 and rows[0]["max_lateral_error"] > 0.005
    assert (out / "comparison.png").stat().st_size > 20_000
