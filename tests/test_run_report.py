"""Tests of the run report (shared.run_report): the metrics against slow obvious references,
the summary's verdict on synthetic runs of a short straight plan, the log's npz round trip and
the files the report writes."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from shared.inflation import inflate_map
from shared.kinematics import FLIPPERS, NQ, OX, OY, OZ, PITCH, ROLL, YAW
from shared.maps import load_map
from shared.plan_io import dicts_to_configurations, load_plan, plan_to_dict
from shared.planner import Planner
from shared.planner_config import PlannerConfig
from shared.pose import base_from_rigid_body, rigid_body_pose
from shared.robot import RobotModel, load_robot
from shared.run_report import (
    REPORT_FILES,
    RunLog,
    arc_length,
    lateral_errors,
    period_stats,
    run_summary,
    sample_and_hold,
    target_indices,
    write_run_report,
)

FLAT = "flat:resolution=0.01"
START, GOAL = (0.0, 0.0), (0.3, 0.0)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return load_robot()


@pytest.fixture(scope="module")
def plan_doc(robot: RobotModel) -> dict[str, Any]:
    """A real plan: 0.3 m straight along +x over flat ground (a reduced search, ~1 s)."""
    emap = load_map(FLAT, START, GOAL)
    inflated = inflate_map(emap, robot.geometry.wheel_radius)
    cfg = PlannerConfig(
        beam_width=4,
        height_samples=2,
        height_offsets=(-0.01, 0.0, 0.01),
        pitch_offsets=(0.0, 0.0873, 0.1745),
    )
    result = Planner(inflated, robot, cfg).plan(START, GOAL)
    assert result.ok, result.refusal
    return plan_to_dict(
        result,
        emap=emap,
        inflated=inflated,
        robot=robot,
        start=START,
        goal=GOAL,
        step=cfg.step,
        cfg=cfg,
    )


def synthetic_log(
    doc: dict[str, Any],
    robot: RobotModel,
    *,
    seed: int = 0,
    end_s: float | None = None,
    final_state: str = "done",
    reason: str | None = None,
    lateral: float = 0.0,
    rate: float = 100.0,
    speed: float = 0.05,
) -> RunLog:
    """A run along the plan: 0.5 s still at the start, driving at ``speed`` up to ``end_s``
    (default: the plan's end), 0.5 s still; O offset ``lateral`` m to the left throughout.
    Poses, commands and servo states at ``rate`` with +-1 ms of jitter, statuses at 10 Hz."""
    rng = np.random.default_rng(seed)
    q_plan = dicts_to_configurations(doc["configurations"])
    s_plan = np.array([c["s"] for c in doc["configurations"]])
    s_end = float(s_plan[-1]) if end_s is None else end_s
    drive = (s_end - s_plan[0]) / speed
    n = int((drive + 1.0) * rate)
    t = np.arange(n) / rate + rng.uniform(-1e-3, 1e-3, n) + 0.002
    t = np.maximum.accumulate(t)
    s = np.clip(s_plan[0] + (t - 0.5) * speed, s_plan[0], s_end)
    q = np.stack([np.interp(s, s_plan, q_plan[:, j]) for j in range(NQ)], axis=1)
    heading = doc["heading"]
    q[:, OX] += -math.sin(heading) * lateral
    q[:, OY] += math.cos(heading) * lateral
    position, quaternion = rigid_body_pose(
        q[:, OX : OZ + 1], q[:, YAW], q[:, PITCH], q[:, ROLL], robot
    )
    moving = ((t > 0.5) & (s < s_end)).astype(float)
    flippers = q[:, list(FLIPPERS)]
    t_status = np.arange(0.0, t[-1], 0.1)
    s_status = np.interp(t_status, t, s)
    states = ["following" if ts < 0.5 + drive else final_state for ts in t_status]
    target = np.minimum(np.searchsorted(s_plan, s_status + 1e-9), s_plan.size - 1)
    return RunLog(
        pose_t=t,
        pose_position=position,
        pose_quaternion=quaternion,
        pose_valid=np.ones(n, bool),
        command_t=t + 1e-4,
        command_track_left=speed * moving,
        command_track_right=speed * moving,
        command_flippers=flippers,
        state_t=t + 5e-3,
        state_track_left=speed * np.r_[0.0, moving[:-1]],
        state_track_right=speed * np.r_[0.0, moving[:-1]],
        state_flippers=np.vstack([flippers[:1], flippers[:-1]]),
        status_t=t_status,
        status_state=tuple(states),
        status_target_index=target,
        status_progress=s_status / s_plan[-1],
        status_reason=tuple(reason if st == "stopped" else None for st in states),
    )


def _strict_json(text: str) -> Any:
    def no_constant(name: str) -> Any:
        raise AssertionError(f"non-finite number {name} in JSON")

    return json.loads(text, parse_constant=no_constant)


# ---------------------------------------------------------------------------------------------
# pure metrics against slow references


def _segment_distance(p: tuple[float, float], a: np.ndarray, b: np.ndarray, lo: float, hi: float):
    """(distance, cross) of p to the segment a-b with its parameter clipped to [lo, hi]."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    rx, ry = p[0] - a[0], p[1] - a[1]
    u = (rx * dx + ry * dy) / (dx * dx + dy * dy)
    u = min(max(u, lo), hi)
    fx, fy = a[0] + u * dx, a[1] + u * dy
    return math.hypot(p[0] - fx, p[1] - fy), dx * ry - dy * rx


def _brute_lateral(points: np.ndarray, line: np.ndarray, extend: bool) -> np.ndarray:
    out = []
    m = line.shape[0] - 1
    for p in points:
        best, best_cross = math.inf, 0.0
        for g in range(m):
            lo = -math.inf if (extend and g == 0) else 0.0
            hi = math.inf if (extend and g == m - 1) else 1.0
            dist, cross = _segment_distance((p[0], p[1]), line[g], line[g + 1], lo, hi)
            if dist < best:
                best, best_cross = dist, cross
        out.append(best if best_cross >= 0 else -best)
    return np.array(out)


def _random_polyline(rng: np.random.Generator, m: int) -> np.ndarray:
    """A random walk turning less than 80 deg per vertex (the side of a point nearest to a
    vertex is then the same for both of its segments)."""
    angle = rng.uniform(-math.pi, math.pi)
    pts = [np.zeros(2)]
    for _ in range(m - 1):
        length = rng.uniform(0.05, 0.4)
        pts.append(pts[-1] + length * np.array([math.cos(angle), math.sin(angle)]))
        angle += rng.uniform(-math.radians(80), math.radians(80))
    return np.array(pts)


@pytest.mark.parametrize("extend", [False, True])
def test_lateral_errors_against_brute_force(extend: bool) -> None:
    rng = np.random.default_rng(7)
    for m in (2, 3, 6, 12):
        line = _random_polyline(rng, m)
        lo, hi = line.min(axis=0) - 0.3, line.max(axis=0) + 0.3
        points = rng.uniform(lo, hi, size=(400, 2))
        got = lateral_errors(points, line, extend_ends=extend)
        want = _brute_lateral(points, line, extend)
        assert got.shape == (400,)
        np.testing.assert_allclose(np.abs(got), np.abs(want), rtol=0, atol=1e-12)
        away = np.abs(want) > 1e-9
        assert np.array_equal(np.sign(got[away]), np.sign(want[away]))


def test_lateral_errors_simple_cases() -> None:
    line = np.array([[0.0, 0.0], [1.0, 0.0]])
    pts = np.array([[0.5, 0.2], [0.5, -0.3], [-1.0, 0.1], [2.0, -0.1], [0.3, 0.0]])
    np.testing.assert_allclose(
        lateral_errors(pts, line), [0.2, -0.3, math.hypot(1.0, 0.1), -math.hypot(1.0, 0.1), 0.0]
    )
    np.testing.assert_allclose(
        lateral_errors(pts, line, extend_ends=True), [0.2, -0.3, 0.1, -0.1, 0.0]
    )
    # heading +y: left is -x; duplicate vertices do not matter
    up = np.array([[0.0, 0.0], [0.0, 0.5], [0.0, 0.5], [0.0, 1.0]])
    np.testing.assert_allclose(lateral_errors([[-0.1, 0.7], [0.2, 0.2]], up), [0.1, -0.2])
    assert lateral_errors([[3.0, 4.0]], [[0.0, 0.0]]) == pytest.approx([5.0])
    assert np.isnan(lateral_errors([[np.nan, 0.0]], line)[0])
    assert lateral_errors(np.zeros((0, 2)), line).shape == (0,)


def test_arc_length() -> None:
    h = math.radians(30)
    c, sn = math.cos(h), math.sin(h)
    pts = np.array([[1.0, 1.0], [1.0 + c, 1.0 + sn], [1.0 - sn, 1.0 + c], [2.0, 1.0]])
    np.testing.assert_allclose(arc_length(pts, (1.0, 1.0), h), [0.0, 1.0, 0.0, c], atol=1e-12)


def _reference_percentile(values: list[float], q: float) -> float:
    v = sorted(values)
    rank = q / 100.0 * (len(v) - 1)
    i = int(math.floor(rank))
    j = min(i + 1, len(v) - 1)
    return v[i] + (rank - i) * (v[j] - v[i])


def test_period_stats_known_jitter() -> None:
    # 101 times 10 ms apart, each moved by +-1 ms alternately: periods 8 and 12 ms, 50 each
    k = np.arange(101)
    t = 0.01 * k + 0.001 * (-1.0) ** k
    st = period_stats(t)
    assert st["count"] == 101
    assert st["rate_hz"] == pytest.approx(100.0)
    assert st["period_mean_ms"] == pytest.approx(10.0)
    assert st["period_p50_ms"] == pytest.approx(10.0)
    assert st["period_p99_ms"] == pytest.approx(12.0)
    assert st["period_max_ms"] == pytest.approx(12.0)
    assert st["period_std_ms"] == pytest.approx(2.0)


def test_period_stats_against_reference() -> None:
    rng = np.random.default_rng(3)
    periods = rng.gamma(20.0, 0.0005, size=500)  # ~10 ms with a tail
    periods[[50, 300]] = [0.045, 0.08]  # two hiccups
    t = 12.0 + np.cumsum(periods)
    st = period_stats(rng.permutation(t))  # order does not matter
    dt = [1e3 * (b - a) for a, b in zip(sorted(t)[:-1], sorted(t)[1:], strict=True)]
    mean = sum(dt) / len(dt)
    assert st["count"] == 500
    assert st["rate_hz"] == pytest.approx(499 / (max(t) - min(t)))
    assert st["period_mean_ms"] == pytest.approx(mean)
    assert st["period_p50_ms"] == pytest.approx(_reference_percentile(dt, 50))
    assert st["period_p99_ms"] == pytest.approx(_reference_percentile(dt, 99))
    assert st["period_max_ms"] == pytest.approx(80.0)
    assert st["period_std_ms"] == pytest.approx(math.sqrt(sum((d - mean) ** 2 for d in dt) / 499))


def test_period_stats_degenerate() -> None:
    for t in ([], [1.0], [np.nan, 2.0]):
        st = period_stats(t)
        assert st["count"] == len([x for x in t if np.isfinite(x)])
        assert all(st[k] is None for k in st if k != "count")
    same = period_stats([1.0, 1.0, 1.0])
    assert same["rate_hz"] is None and same["period_max_ms"] == 0.0


def test_target_indices_step_hold() -> None:
    rng = np.random.default_rng(11)
    status_t = np.sort(rng.uniform(0.0, 10.0, 40))
    status_idx = rng.integers(-2, 25, 40)
    t = np.concatenate([rng.uniform(-1.0, 11.0, 300), status_t])  # ties at status times too
    got = target_indices(t, status_t, status_idx, 20)
    for tq, g in zip(t, got, strict=True):
        latest = [i for i, ts in enumerate(status_t) if ts <= tq]
        want = 0 if not latest else min(max(int(status_idx[latest[-1]]), 0), 19)
        assert g == want
    assert np.array_equal(target_indices([1.0, 2.0], [], [], 5), [0, 0])
    # unsorted status times are sorted first
    assert list(target_indices([1.5, 2.5], [2.0, 1.0], [7, 3], 10)) == [3, 7]


def test_sample_and_hold() -> None:
    held = sample_and_hold([0.5, 1.0, 1.7, 3.0], [1.0, 2.0], [[1.0, 10.0], [2.0, 20.0]])
    assert np.isnan(held[0]).all()
    np.testing.assert_array_equal(held[1:], [[1.0, 10.0], [1.0, 10.0], [2.0, 20.0]])


# ---------------------------------------------------------------------------------------------
# the summary's verdict


def test_perfect_run_succeeds(plan_doc: dict[str, Any], robot: RobotModel) -> None:
    log = synthetic_log(plan_doc, robot, seed=1)
    s = run_summary(plan_doc, log, robot)
    assert s["success"] is True, s["checks"]
    assert all(s["checks"].values())
    assert s["final_state"] == "done" and s["stop_reasons"] == []
    assert s["final_position_error"] == pytest.approx(0.0, abs=1e-9)
    assert s["max_lateral_error"] == pytest.approx(0.0, abs=1e-9)
    assert s["rms_lateral_error"] == pytest.approx(0.0, abs=1e-9)
    for key in ("max_pitch_error", "max_roll_error", "max_yaw_error"):
        assert s[key] == pytest.approx(0.0, abs=1e-9)
    assert s["final_s"] == pytest.approx(0.3)
    assert s["final_target_index"] == len(plan_doc["configurations"]) - 1
    assert s["poses"] == s["valid_poses"] == log.pose_t.size
    assert s["pose_rate_hz"] == pytest.approx(100.0, rel=0.01)
    assert s["command_rate_hz"] == pytest.approx(100.0, rel=0.01)
    assert s["command_period_p50_ms"] == pytest.approx(10.0, abs=1.0)
    assert s["command_period_max_ms"] <= 12.0 + 1e-6
    assert s["duration"] == pytest.approx(7.0, abs=0.05)
    assert s["drive_duration"] == pytest.approx(6.0, abs=0.15)
    assert s["max_flipper_lag"] == pytest.approx(0.0, abs=1e-9)


def test_attitude_beyond_the_limits_and_far_off_the_plan_is_warned_about(
    plan_doc: dict[str, Any], robot: RobotModel, tmp_path: Path
) -> None:
    good = synthetic_log(plan_doc, robot, seed=3)
    s = run_summary(plan_doc, good, robot)
    assert s["attitude_outside_limits_s"] == 0.0 and s["attitude_error_over_warn_s"] == 0.0
    assert s["min_pitch"] == pytest.approx(0.0, abs=1e-9)
    # nose up past pitch_min for the poses in [2, 2.5) s: the robot tipping back
    lim = robot.limits
    t = good.pose_t
    bad = (t >= 2.0) & (t < 2.5)
    o, yaw, pitch, roll = base_from_rigid_body(good.pose_position, good.pose_quaternion, robot)
    pitch = np.where(bad, lim.pitch_min - math.radians(8.0), pitch)
    pos, quat = rigid_body_pose(o, yaw, pitch, roll, robot)
    log = replace(good, pose_position=pos, pose_quaternion=quat)
    s = run_summary(plan_doc, log, robot)
    assert s["min_pitch"] == pytest.approx(lim.pitch_min - math.radians(8.0), abs=1e-9)
    # the flagged poses count until the next pose: 0.5 s within a pose's jitter
    assert s["attitude_outside_limits_s"] == pytest.approx(0.5, abs=0.012)
    assert s["attitude_error_over_warn_s"] == pytest.approx(0.5, abs=0.012)
    assert s["success"] is True  # the paper's criteria only: the attitude is warned about
    summary = write_run_report(plan_doc, log, robot, tmp_path)
    assert len(summary["warnings"]) == 2, summary["warnings"]
    assert "beyond the robot's limits for 0.5" in summary["warnings"][0]
    assert "more than 15 deg off the plan's" in summary["warnings"][1]


def test_run_ending_short_fails(plan_doc: dict[str, Any], robot: RobotModel) -> None:
    log = synthetic_log(plan_doc, robot, seed=2, end_s=0.2)  # says "done", 10 cm short
    s = run_summary(plan_doc, log, robot)
    assert s["success"] is False
    assert s["checks"] == {
        "reached_done": True,
        "never_stopped": True,
        "final_position": False,
        "corridor": True,
    }
    assert s["final_position_error"] == pytest.approx(0.1, abs=1e-9)
    assert s["final_s"] == pytest.approx(0.2)
    assert s["final_target_index"] < len(plan_doc["configurations"]) - 1
    # within the tolerance it is a success
    near = run_summary(plan_doc, synthetic_log(plan_doc, robot, end_s=0.28), robot)
    assert near["success"] is True and near["final_position_error"] == pytest.approx(0.02)
    assert run_summary(plan_doc, log, robot, final_tolerance=0.15)["success"] is True


def test_stopped_run_fails(plan_doc: dict[str, Any], robot: RobotModel) -> None:
    log = synthetic_log(plan_doc, robot, seed=3, final_state="stopped", reason="flipper_stuck")
    s = run_summary(plan_doc, log, robot)
    assert s["success"] is False
    assert s["checks"]["never_stopped"] is False and s["checks"]["reached_done"] is False
    assert s["checks"]["final_position"] is True
    assert s["final_state"] == "stopped"
    assert s["stop_reasons"] == ["flipper_stuck"]


def test_lateral_offset_sign_and_corridor(plan_doc: dict[str, Any], robot: RobotModel) -> None:
    left = run_summary(plan_doc, synthetic_log(plan_doc, robot, lateral=0.02), robot)
    assert left["success"] is True
    assert left["final_lateral_error"] == pytest.approx(0.02)
    assert left["max_lateral_error"] == pytest.approx(0.02)
    assert left["rms_lateral_error"] == pytest.approx(0.02)
    right = run_summary(plan_doc, synthetic_log(plan_doc, robot, lateral=-0.06), robot)
    assert right["final_lateral_error"] == pytest.approx(-0.06)
    assert right["checks"]["corridor"] is False and right["success"] is False


def test_invalid_poses_are_not_used(plan_doc: dict[str, Any], robot: RobotModel) -> None:
    good = synthetic_log(plan_doc, robot, seed=4)
    position = good.pose_position.copy()
    quaternion = good.pose_quaternion.copy()
    valid = good.pose_valid.copy()
    position[10:20] += 5.0  # far away, flagged invalid
    valid[10:20] = False
    quaternion[30] = np.nan  # flagged valid, but not a pose
    quaternion[31] *= 2.0  # not a unit quaternion
    position[32] = np.inf
    log = RunLog(
        **{
            **{f: getattr(good, f) for f in good.__dataclass_fields__},
            "pose_position": position,
            "pose_quaternion": quaternion,
            "pose_valid": valid,
        }
    )
    s = run_summary(plan_doc, log, robot)
    assert s["poses"] == good.pose_t.size
    assert s["valid_poses"] == good.pose_t.size - 13
    assert s["success"] is True and s["max_lateral_error"] == pytest.approx(0.0, abs=1e-9)


def test_empty_log(plan_doc: dict[str, Any], robot: RobotModel) -> None:
    s = run_summary(plan_doc, RunLog.empty(), robot)
    assert s["success"] is False
    assert s["final_state"] is None and s["duration"] is None
    assert s["final_position_error"] is None and s["pose_rate_hz"] is None
    assert s["poses"] == 0 and s["stop_reasons"] == []


# ---------------------------------------------------------------------------------------------
# the log


def _assert_logs_equal(a: RunLog, b: RunLog) -> None:
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, tuple):
            assert x == y, name
        else:
            assert x.dtype == y.dtype and x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=name)


def test_npz_round_trip(plan_doc: dict[str, Any], robot: RobotModel, tmp_path: Path) -> None:
    log = synthetic_log(plan_doc, robot, seed=5, final_state="stopped", reason="off_corridor")
    assert None in log.status_reason and "off_corridor" in log.status_reason
    path = tmp_path / "run.npz"
    log.to_npz(path)
    back = RunLog.from_npz(path)
    _assert_logs_equal(log, back)
    assert back.status_reason[0] is None
    empty = tmp_path / "empty.npz"
    RunLog.empty().to_npz(empty)
    _assert_logs_equal(RunLog.empty(), RunLog.from_npz(empty))
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a run log"):
        RunLog.from_npz(tmp_path / "other.npz")
    assert list(tmp_path.glob(".*tmp*")) == []


def test_log_shapes_are_checked() -> None:
    empty = RunLog.empty()
    fields = {f: getattr(empty, f) for f in empty.__dataclass_fields__}
    with pytest.raises(ValueError, match="pose_position"):
        RunLog(**{**fields, "pose_t": [0.0], "pose_position": [[0.0, 0.0]]})
    with pytest.raises(ValueError, match="command_flippers"):
        RunLog(**{**fields, "command_flippers": np.zeros((3, 3))})
    with pytest.raises(ValueError, match="command_track_left: 0 entries, but command_t has 2"):
        RunLog(**{**fields, "command_t": [0.0, 1.0]})


# ---------------------------------------------------------------------------------------------
# the files


def _assert_png(path: Path) -> None:
    assert path.is_file() and path.stat().st_size > 5_000, path
    assert path.read_bytes()[:8] == PNG_MAGIC, path


def test_report_files(plan_doc: dict[str, Any], robot: RobotModel, tmp_path: Path) -> None:
    out = tmp_path / "report" / "run1"  # created
    log = synthetic_log(plan_doc, robot, seed=6, lateral=0.01)
    extra = {"scenario": FLAT, "seed": np.int64(6), "nothing": float("nan"), "v": [1.0, np.inf]}
    summary = write_run_report(plan_doc, log, robot, out, extra=extra, save_log=True)
    for name in REPORT_FILES:
        assert (out / name).is_file(), name
    for name in REPORT_FILES:
        if name.endswith(".png"):
            _assert_png(out / name)
    assert load_plan(out / "plan.json") == plan_doc
    on_disk = _strict_json((out / "summary.json").read_text())
    assert on_disk == summary
    assert on_disk["success"] is True
    assert on_disk["scenario"] == FLAT and on_disk["seed"] == 6
    assert on_disk["nothing"] is None and on_disk["v"] == [1.0, None]
    assert on_disk["figures"] == [n for n in REPORT_FILES if n.endswith(".png")]
    assert on_disk["warnings"] == []
    _assert_logs_equal(log, RunLog.from_npz(out / "run_log.npz"))
    assert list(out.glob(".*tmp*")) == []


def test_report_of_a_failed_run(
    plan_doc: dict[str, Any], robot: RobotModel, tmp_path: Path
) -> None:
    """A stopped run and an empty log still give every file, with nulls in the summary."""
    log = synthetic_log(plan_doc, robot, end_s=0.1, final_state="stopped", reason="pose_stale")
    summary = write_run_report(plan_doc, log, robot, tmp_path / "stopped")
    assert summary["success"] is False and summary["stop_reasons"] == ["pose_stale"]
    summary = write_run_report(plan_doc, RunLog.empty(), robot, tmp_path / "empty")
    on_disk = _strict_json((tmp_path / "empty" / "summary.json").read_text())
    assert on_disk == summary and on_disk["max_lateral_error"] is None
    for name in ("position.png", "orientation.png", "flippers.png", "tracks.png"):
        _assert_png(tmp_path / "empty" / name)


def test_extra_may_not_replace_a_metric(
    plan_doc: dict[str, Any], robot: RobotModel, tmp_path: Path
) -> None:
    log = synthetic_log(plan_doc, robot)
    with pytest.raises(ValueError, match="success"):
        write_run_report(plan_doc, log, robot, tmp_path / "r", extra={"success": True})
    assert not (tmp_path / "r" / "summary.json").exists()
