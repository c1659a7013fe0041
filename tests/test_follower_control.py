"""The follower's control law (services/follower/control.py) against a kinematic simulation.

The simulated robot is a unicycle at O = S_middle,2 driven by the two track speeds
(v = (v_l + v_r) / 2, yaw rate (v_r - v_l) / w), with flippers that follow their command at
the motors' 4.8 rad/s, and optionally a pitch set by the terrain under the real S2 whose changes
roll the rear wheel (S2 moves by r * delta_pitch along the heading). Poses go through the
tracked rigid body (shared.pose.rigid_body_pose) and back, with seeded noise.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pytest

from services.follower.control import (
    DONE,
    EVENT_ADVANCED,
    EVENT_DONE,
    EVENT_FOLLOWING,
    EVENT_STOPPED,
    FOLLOWING,
    PREPARING,
    STOP_CODES,
    STOPPED,
    Command,
    FollowerState,
    FollowPlan,
    PathLine,
    PoseSample,
    ServoSample,
    StepOutput,
    check_start,
    check_timeouts,
    control_step,
    follow_plan_from_doc,
    hold_command,
    initial_state,
    lateral_offset,
    pose_sample,
    progress,
    rate_limit,
    reason_code,
    stop,
    track_speeds,
)
from shared.deployment import FollowerConfig
from shared.elevation import LAYOUT
from shared.kinematics import NQ, OX, OY, OZ, PITCH, YAW, skeleton
from shared.plan_io import ANGLE_FIELDS, FRAME, SCHEMA, validate_plan
from shared.pose import rigid_body_pose
from shared.robot import Geometry, RobotModel

ROBOT = RobotModel()
CFG = FollowerConfig()
R = ROBOT.geometry.wheel_radius
W = ROBOT.geometry.track_separation
DT = 0.01  # 100 Hz pose stream, as in simulation
STEP = 0.015


# --------------------------------------------------------------------------------------------
# plans


def make_doc(q: np.ndarray, s: np.ndarray, heading: float, start: tuple[float, float]) -> dict:
    """A complete, valid flipper.plan/1 document of configurations ``q`` (M, NQ)."""
    sk = skeleton(q, ROBOT)
    confs: list[dict[str, Any]] = []
    for i in range(q.shape[0]):
        c: dict[str, Any] = {"s_l2": sk.l2[i].tolist(), "s_r2": sk.r2[i].tolist()}
        for j, name in enumerate(ANGLE_FIELDS):
            c[name] = float(q[i, OZ + 1 + j])
        c.update(
            s=float(s[i]),
            cost=0.0,
            clearance=0.01,
            stability_margin=0.05,
            support={"left": True, "right": True},
        )
        confs.append(c)
    d = np.array([math.cos(heading), math.sin(heading)])
    goal = np.asarray(start) + float(s[-1]) * d
    doc = {
        "schema": SCHEMA,
        "frame": FRAME,
        "map": {
            "source": "flat",
            "sha256": "0" * 64,
            "resolution": 0.01,
            "shape": [10, 10],
            "origin": [0.0, 0.0],
            "layout": LAYOUT,
        },
        "radius": R,
        "start": [float(start[0]), float(start[1])],
        "goal": goal.tolist(),
        "step": STEP,
        "heading": float(heading),
        "robot": ROBOT.model_dump(mode="json"),
        "planner": {},
        "planning_time": 0.0,
        "configurations": confs,
    }
    return validate_plan(doc)


def plan_along(
    s: np.ndarray,
    heading: float,
    start: tuple[float, float],
    lateral: np.ndarray | None = None,
    yaw: np.ndarray | None = None,
    pitch: np.ndarray | None = None,
    flippers: np.ndarray | None = None,
) -> FollowPlan:
    m = s.size
    d = np.array([math.cos(heading), math.sin(heading)])
    n = np.array([-d[1], d[0]])
    q = np.zeros((m, NQ))
    lat = np.zeros(m) if lateral is None else lateral
    q[:, OX : OY + 1] = np.asarray(start) + s[:, None] * d + lat[:, None] * n
    q[:, OZ] = R
    q[:, YAW] = heading if yaw is None else yaw
    q[:, PITCH] = 0.0 if pitch is None else pitch
    if flippers is not None:
        q[:, 6:10] = flippers
    return follow_plan_from_doc(make_doc(q, s, heading, start))


def s_values(length: float) -> np.ndarray:
    return np.append(np.arange(0.0, length - 1e-9, STEP), length)


HEADING = 0.3
START = (0.2, -0.1)
F0 = np.array([0.3, 0.3, -0.2, -0.2])


def straight_plan(length: float = 0.3) -> FollowPlan:
    s = s_values(length)
    return plan_along(s, HEADING, START, flippers=np.tile(F0, (s.size, 1)))


def curvy_path(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Yaw swinging +-8 deg about the heading and the lateral offset that goes with it."""
    yaw_rel = math.radians(8.0) * np.sin(2 * np.pi * s / 0.3)
    fine = np.linspace(0.0, s[-1], 4001)
    slope = np.tan(math.radians(8.0) * np.sin(2 * np.pi * fine / 0.3))
    lat_fine = np.concatenate([[0.0], np.cumsum(0.5 * (slope[1:] + slope[:-1]) * np.diff(fine))])
    return HEADING + yaw_rel, np.interp(s, fine, lat_fine)


def curvy_plan() -> tuple[FollowPlan, np.ndarray]:
    s = s_values(0.45)
    yaw, lat = curvy_path(s)
    phase = 2 * np.pi * s / 0.2
    flippers = np.column_stack(
        [
            0.3 + 0.3 * np.sin(phase),
            0.3 + 0.25 * np.sin(phase + 0.5),
            -0.2 + 0.2 * np.cos(phase),
            -0.2 + 0.15 * np.cos(phase + 0.3),
        ]
    )
    fine = np.linspace(0.0, 0.45, 4001)
    _, lat_fine = curvy_path(fine)
    d = np.array([math.cos(HEADING), math.sin(HEADING)])
    n = np.array([-d[1], d[0]])
    dense = np.asarray(START) + fine[:, None] * d + lat_fine[:, None] * n
    return plan_along(s, HEADING, START, lateral=lat, yaw=yaw, flippers=flippers), dense


# --------------------------------------------------------------------------------------------
# the simulated robot


@dataclass
class Sim:
    plan: FollowPlan
    rng: np.random.Generator
    xy: np.ndarray = field(default_factory=lambda: np.zeros(2))
    yaw: float = 0.0
    flippers: np.ndarray = field(default_factory=lambda: np.zeros(4))
    pitch: float = 0.0
    pitch_of_along: Callable[[float], float] | None = None
    noise_position: float = 0.0
    noise_angle: float = 0.0
    flipper_speed: float = 4.8

    @classmethod
    def at_start(cls, plan: FollowPlan, rng: np.random.Generator, **kw: Any) -> Sim:
        q0 = plan.configurations[0]
        return cls(plan=plan, rng=rng, xy=q0[OX : OY + 1].copy(), yaw=float(q0[YAW]), **kw)

    @property
    def along(self) -> float:
        return float((self.xy - self.plan.start) @ self.plan.direction)

    def move(self, cmd: Command, dt: float) -> None:
        vl, vr = cmd.tracks
        v, w = 0.5 * (vl + vr), (vr - vl) / W
        mid = self.yaw + 0.5 * w * dt
        self.xy = self.xy + v * dt * np.array([math.cos(mid), math.sin(mid)])
        self.yaw += w * dt
        if cmd.flippers is not None:
            self.flippers = rate_limit(self.flippers, cmd.flippers, self.flipper_speed * dt)
        if self.pitch_of_along is not None:
            new = self.pitch_of_along(self.along)
            # the rear wheel rolls: S2 moves by r * delta_pitch along the heading
            self.xy = self.xy + R * (new - self.pitch) * np.array(
                [math.cos(self.yaw), math.sin(self.yaw)]
            )
            self.pitch = new

    def pose(self, t: float) -> PoseSample:
        o = np.array([self.xy[0], self.xy[1], R])
        ang = np.array([self.yaw, self.pitch, 0.0]) + self.rng.normal(0, self.noise_angle, 3)
        pos, quat = rigid_body_pose(o, ang[0], ang[1], ang[2], ROBOT)
        pos = pos + self.rng.normal(0.0, self.noise_position, 3)
        return pose_sample(t, pos, quat, True, ROBOT)

    def servo(self, t: float) -> ServoSample:
        return ServoSample(t=t, flippers=self.flippers.copy())


@dataclass
class Record:
    t: float
    out: StepOutput
    along: float  # the simulated robot's true S2 along the heading
    xy: np.ndarray


def run(
    plan: FollowPlan, sim: Sim, cfg: FollowerConfig = CFG, t_max: float = 40.0, **kw: Any
) -> tuple[FollowerState, list[Record]]:
    state = initial_state(0.0)
    log: list[Record] = []
    for k in range(1, int(t_max / DT)):
        t = k * DT
        out = control_step(plan, state, sim.pose(t), sim.servo(t), cfg, ROBOT, **kw)
        log.append(Record(t, out, sim.along, sim.xy.copy()))
        state = out.state
        if state.phase in (DONE, STOPPED):
            break
        sim.move(out.command, DT)
    return state, log


def following_state(plan: FollowPlan, t: float, index: int = 0) -> FollowerState:
    """A state just switched to following at time t (flippers at configuration 0)."""
    return replace(
        initial_state(t - 1.0),
        phase=FOLLOWING,
        target_index=index,
        last_t=t,
        command_flippers=plan.flippers[0].copy(),
        pitch_ref=0.0,
    )


def pose_at(
    plan: FollowPlan, t: float, along: float, lateral: float = 0.0, dyaw: float = 0.0
) -> PoseSample:
    d = plan.direction
    n = np.array([-d[1], d[0]])
    xy = plan.start + along * d + lateral * n
    return PoseSample(
        t=t, origin=np.array([xy[0], xy[1], R]), yaw=plan.heading + dyaw, pitch=0.0, roll=0.0
    )


def servo_at(plan: FollowPlan, t: float, index: int = 0, error: str | None = None) -> ServoSample:
    return ServoSample(t=t, flippers=plan.flippers[index].copy(), error=error)


def assert_reason(out: StepOutput | FollowerState, code: str) -> None:
    state = out.state if isinstance(out, StepOutput) else out
    assert state.phase == STOPPED, f"expected a stop with {code}, got phase {state.phase}"
    assert state.stop_reason is not None
    assert reason_code(state.stop_reason) == code, state.stop_reason
    assert code in STOP_CODES


# --------------------------------------------------------------------------------------------
# plans and samples


def test_follow_plan_from_doc() -> None:
    plan = straight_plan()
    assert plan.size == s_values(0.3).size
    assert plan.configurations.shape == (plan.size, NQ)
    assert plan.heading == pytest.approx(HEADING)
    assert np.allclose(plan.start, START)
    along = (plan.path_xy - plan.start) @ plan.direction
    assert np.allclose(along, plan.s, atol=1e-12)
    assert np.allclose(plan.flippers, F0)
    assert plan.robot is not None and plan.robot.matches(ROBOT)
    with pytest.raises(ValueError, match="non-decreasing"):
        FollowPlan(plan.configurations, plan.heading, plan.s[::-1].copy(), plan.start)
    with pytest.raises(ValueError, match="shape"):
        FollowPlan(plan.configurations[:, :9], plan.heading, plan.s, plan.start)


def test_plan_whose_s_steps_back_advances_on_the_running_maximum() -> None:
    # real plans (ramp:angle=10) have a configuration 3 mm behind its predecessor
    s = np.array([0.0, 0.015, 0.030, 0.027, 0.045])
    q = np.zeros((5, NQ))
    q[:, OX] = s
    q[:, OZ] = R
    plan = follow_plan_from_doc(make_doc(q, s, 0.0, (0.0, 0.0)))
    assert np.array_equal(plan.s, [0.0, 0.015, 0.030, 0.030, 0.045])


def test_pose_sample_inverts_the_rigid_body() -> None:
    o = np.array([0.3, -0.2, 0.05])
    pos, quat = rigid_body_pose(o, 0.4, -0.3, 0.1, ROBOT)
    p = pose_sample(2.0, pos, quat, True, ROBOT)
    assert p.valid and p.t == 2.0
    assert np.allclose(p.origin, o, atol=1e-12)
    assert (p.yaw, p.pitch, p.roll) == pytest.approx((0.4, -0.3, 0.1), abs=1e-12)
    assert not pose_sample(2.0, pos, quat, False, ROBOT).valid
    assert not pose_sample(2.0, pos, [0.0, 0.0, 0.0, 2.0], True, ROBOT).valid
    assert not pose_sample(2.0, [np.nan, 0, 0], quat, True, ROBOT).valid


def test_lateral_offset_sign_and_extension() -> None:
    path = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]])
    assert lateral_offset(path, [0.5, 0.02], 0.0) == pytest.approx(0.02)
    assert lateral_offset(path, [0.5, -0.03], 0.0) == pytest.approx(-0.03)
    assert lateral_offset(path, [-0.2, 0.01], 0.0) == pytest.approx(0.01)  # before the start
    assert lateral_offset(path, [3.0, 1.0], 0.0) == pytest.approx(-math.sqrt(0.5))  # past the end
    assert lateral_offset(path[:1], [5.0, 0.04], 0.0) == pytest.approx(0.04)


def _lateral_reference(path: list[tuple[float, float]], p: tuple[float, float]) -> float:
    """Plain-float reference of ``lateral_offset``: the nearest point over every segment
    (repeated points dropped; the first extended backwards, the last forwards), its sign from
    the segment's cross product."""
    pts = [path[0]] + [b for a, b in zip(path, path[1:], strict=False) if b != a]
    best, sign = math.inf, 0.0
    for k, (a, b) in enumerate(zip(pts, pts[1:], strict=False)):
        sx, sy = b[0] - a[0], b[1] - a[1]
        rx, ry = p[0] - a[0], p[1] - a[1]
        t = (rx * sx + ry * sy) / (sx * sx + sy * sy)
        if k > 0:
            t = max(t, 0.0)
        if k < len(pts) - 2:
            t = min(t, 1.0)
        dist = math.hypot(rx - t * sx, ry - t * sy)
        if dist < best:
            best, cross = dist, sx * ry - sy * rx
            sign = 0.0 if cross == 0.0 else math.copysign(1.0, cross)
    return sign * best


@pytest.mark.parametrize("seed", range(5))
def test_path_line_offset_equals_reference(seed: int) -> None:
    """``PathLine`` (what ``FollowPlan.line`` holds for the loop) against a plain-float
    nearest-segment search, on seeded random polylines with repeated points."""
    rng = np.random.default_rng(300 + seed)
    m = int(rng.integers(2, 40))
    steps = np.cumsum(rng.normal(0.0, 0.05, (m, 2)) + [0.03, 0.0], axis=0)
    # consecutive repeats (a robot pitching or turning on the spot), first and last included
    path = steps[np.sort(np.concatenate([np.arange(m), rng.integers(0, m, m // 2 + 1)]))]
    assert np.unique(path, axis=0).shape[0] >= 2
    line = PathLine.of(path, 0.3)
    for p in rng.uniform(path.min(0) - 0.1, path.max(0) + 0.1, (60, 2)):
        want = _lateral_reference([tuple(x) for x in path], (float(p[0]), float(p[1])))
        assert line.offset(p) == pytest.approx(want, abs=1e-12)


# --------------------------------------------------------------------------------------------
# whole runs


def _check_run(plan: FollowPlan, log: list[Record], state: FollowerState) -> None:
    """Every target in order, each advance at the configuration's s, done with tracks 0."""
    assert state.phase == DONE, state.stop_reason
    assert log[-1].out.event == EVENT_DONE
    assert np.all(log[-1].out.command.tracks == 0.0)
    assert progress(plan, state) == 1.0
    indices = [r.out.state.target_index for r in log]
    assert np.all(np.diff(indices) >= 0)
    assert np.all(np.diff(indices) <= 1)
    assert set(indices) == set(range(plan.size))
    following = [r for r in log if r.out.state.phase in (FOLLOWING, DONE) and r.out.event]
    prev_along = -np.inf
    prev_index = 0
    for r in log:
        if r.out.state.phase != FOLLOWING and r.out.event != EVENT_DONE:
            continue
        i = r.out.state.target_index
        if i > prev_index:  # advanced past configuration prev_index at this step
            assert r.out.along >= plan.s[prev_index]
            assert not prev_along >= plan.s[prev_index]  # NaN before the first estimate
        prev_index, prev_along = i, r.out.along
    assert following


def test_straight_plan_is_followed() -> None:
    rng = np.random.default_rng(7)
    plan = straight_plan()
    sim = Sim.at_start(plan, rng, noise_position=0.0003, noise_angle=math.radians(0.1))
    sim.yaw += math.radians(3.0)  # within the start tolerance
    state, log = run(plan, sim)
    _check_run(plan, log, state)
    lateral = [
        abs(
            float(
                plan.direction[0] * (r.xy[1] - START[1]) - plan.direction[1] * (r.xy[0] - START[0])
            )
        )
        for r in log
    ]
    assert max(lateral) < 0.01
    # the robot prepared first: tracks 0 until the flippers were at configuration 0
    started = next(i for i, r in enumerate(log) if r.out.event == EVENT_FOLLOWING)
    assert started > 5
    assert all(np.all(r.out.command.tracks == 0.0) for r in log[: started + 1])
    first = log[started].out.command.flippers
    assert first is not None and np.allclose(first, F0)
    assert log[-1].along == pytest.approx(plan.s[-1], abs=0.002)


def test_curvy_plan_with_moving_flippers_is_followed() -> None:
    rng = np.random.default_rng(11)
    plan, dense = curvy_plan()
    sim = Sim.at_start(plan, rng, noise_position=0.0002, noise_angle=math.radians(0.05))
    state, log = run(plan, sim)
    _check_run(plan, log, state)
    dist = [float(np.min(np.hypot(*(dense - r.xy).T))) for r in log]
    assert max(dist) < 0.01
    # the flipper command never moves faster than the rate limit, and follows the targets
    cmds = np.array([r.out.command.flippers for r in log])
    assert np.max(np.abs(np.diff(cmds, axis=0))) <= CFG.flipper_rate * DT + 1e-12
    lag = [
        np.max(np.abs(r.out.command.flippers - plan.flippers[r.out.state.target_index]))
        for r in log
        if r.out.state.phase == FOLLOWING
    ]
    assert np.median(lag) < 0.01
    # the yaw was kept: the error to the target's yaw (one step ahead, the yaw swinging by
    # +-8 deg) stays within the P-controller's lag, about yaw rate * (1 / yaw_gain + step time)
    errs = [abs(r.out.yaw_error) for r in log if math.isfinite(r.out.yaw_error)]
    assert max(errs) < math.radians(4.5)


def test_lateral_correction_steers_back_to_the_path() -> None:
    plan = straight_plan(0.45)
    finals = {}
    for gain in (0.0, 5.0):
        sim = Sim.at_start(plan, np.random.default_rng(3))
        n = np.array([-plan.direction[1], plan.direction[0]])
        sim.xy = sim.xy + 0.02 * n  # 2 cm to the left, inside the start tolerance
        state, log = run(plan, sim, lateral_gain=gain)
        assert state.phase == DONE, state.stop_reason
        finals[gain] = log[-1].out.lateral
    assert finals[0.0] == pytest.approx(0.02, abs=0.001)  # yaw keeping alone does not
    assert abs(finals[5.0]) < 0.005


# --------------------------------------------------------------------------------------------
# pitch compensation


def test_pitch_compensation_makes_progress_the_real_s2() -> None:
    """The terrain pitches the robot nose up by 0.5 rad between s = 0.1 and 0.2 m; the rear
    wheel rolls back 1.75 cm. The plan's s are where the real S2 must be: with compensation
    the follower's along is the real S2 and it advances at each s; without, it credits the
    rolled distance and comes up short."""
    s = s_values(0.3)

    def pitch_of(a: float | np.ndarray) -> Any:
        return -0.5 * np.clip((np.asarray(a) - 0.1) / 0.1, 0.0, 1.0)

    plan = plan_along(s, HEADING, START, pitch=pitch_of(s), flippers=np.zeros((s.size, 4)))
    results = {}
    for on in (True, False):
        cfg = FollowerConfig(pitch_compensation=on)
        sim = Sim.at_start(
            plan, np.random.default_rng(5), pitch_of_along=lambda a: float(pitch_of(a))
        )
        state, log = run(plan, sim, cfg)
        assert state.phase == DONE, state.stop_reason
        follow = [r for r in log if math.isfinite(r.out.along)]
        err = np.array([r.out.along - r.along for r in follow])
        results[on] = (err, log[-1].along)
        if on:
            _check_run(plan, log, state)
    err_on, end_on = results[True]
    err_off, end_off = results[False]
    assert np.max(np.abs(err_on)) < 1e-9
    assert end_on == pytest.approx(plan.s[-1], abs=0.001)
    rolled = 0.5 * R * math.cos(0.5)  # the uncompensated estimate credits this much
    assert err_off[-1] == pytest.approx(rolled, rel=0.05)
    assert end_off < plan.s[-1] - 0.9 * rolled


# --------------------------------------------------------------------------------------------
# track speeds and flippers


def test_yaw_error_sign_and_size() -> None:
    plan = straight_plan()
    t = 5.0
    for dyaw in (math.radians(-4.0), math.radians(4.0)):
        out = control_step(
            plan,
            following_state(plan, t),
            pose_at(plan, t + DT, 0.05, dyaw=dyaw),
            servo_at(plan, t + DT),
            CFG,
            ROBOT,
        )
        vl, vr = out.command.tracks
        err = -dyaw  # target yaw minus measured
        assert out.yaw_error == pytest.approx(err)
        dv = CFG.yaw_gain * err * W / 2
        assert vl == pytest.approx(CFG.forward_speed - dv)
        assert vr == pytest.approx(CFG.forward_speed + dv)
        if err > 0:  # target to the left: turn left, right track faster
            assert vr > vl
        else:
            assert vl > vr
    # across +-pi the error is wrapped: target pi - 0.05, measured -pi + 0.05 = 0.1 rad left
    back = plan_along(s_values(0.3), math.pi - 0.05, START)
    out = control_step(
        back,
        following_state(back, t),
        replace(pose_at(back, t + DT, 0.05), yaw=-math.pi + 0.05),
        servo_at(back, t + DT),
        CFG,
        ROBOT,
    )
    assert out.yaw_error == pytest.approx(-0.1)
    assert out.command.tracks[0] > out.command.tracks[1]


def test_track_speeds_are_clamped_keeping_the_turn() -> None:
    v = track_speeds(0.05, 1.5, 1 / 0.3, ROBOT)
    vmax = ROBOT.limits.track_speed_max
    assert np.max(np.abs(v)) == pytest.approx(vmax)
    dv = 1.5 / 0.3 * W / 2
    assert v[1] / v[0] == pytest.approx((0.05 + dv) / (0.05 - dv))
    assert np.all(
        track_speeds(0.05, 0.1, 1 / 0.3, ROBOT)
        == [0.05 - 0.1 / 0.3 * W / 2, 0.05 + 0.1 / 0.3 * W / 2]
    )


def test_flipper_rate_limit_is_exact() -> None:
    s = s_values(0.3)
    target = np.array([0.5, -0.3, 0.07, 0.0])
    plan = plan_along(s, HEADING, START, flippers=np.tile(target, (s.size, 1)))
    state = initial_state(0.0)
    commanded: list[np.ndarray] = []
    for k in range(1, 40):
        t = k * DT
        servo = ServoSample(t, np.zeros(4))  # measured stays at 0 (within the stuck time)
        out = control_step(plan, state, pose_at(plan, t, 0.0), servo, CFG, ROBOT)
        state = out.state
        assert out.command.flippers is not None
        commanded.append(out.command.flippers)
    cmds = np.array(commanded)
    assert np.all(cmds[0] == 0.0)  # the first command starts at the measured angles
    step = CFG.flipper_rate * DT
    expected = np.array([np.clip(step * k, 0, np.abs(target)) * np.sign(target) for k in range(39)])
    assert np.allclose(cmds, expected, atol=1e-15, rtol=0)
    assert np.all(cmds[-1] == target)  # reached exactly, no overshoot
    assert np.all(rate_limit([0.0, 1.0], [1.0, 0.0], 0.25) == [0.25, 0.75])


def test_preparing_waits_for_the_flippers_then_follows() -> None:
    plan = straight_plan()
    state = initial_state(0.0)
    off = math.radians(5.0)  # measured lag: outside the ready tolerance, inside the stuck angle
    t = 0.0
    for _ in range(200):
        t += DT
        out = control_step(plan, state, pose_at(plan, t, 0.0), ServoSample(t, F0 - off), CFG, ROBOT)
        state = out.state
        assert state.phase == PREPARING and out.event is None
        assert np.all(out.command.tracks == 0.0)
    assert np.all(state.command_flippers == F0)
    t += DT
    near = F0 - math.radians(2.9)
    out = control_step(plan, state, pose_at(plan, t, 0.0), ServoSample(t, near), CFG, ROBOT)
    assert out.event == EVENT_FOLLOWING and out.state.phase == FOLLOWING
    assert np.all(out.command.tracks == 0.0)
    assert out.state.pitch_ref == 0.0
    t += DT
    out = control_step(plan, out.state, pose_at(plan, t, 0.001), ServoSample(t, F0), CFG, ROBOT)
    assert np.all(out.command.tracks > 0.0)


def test_prepare_timeout() -> None:
    plan = straight_plan()
    cfg = FollowerConfig(prepare_timeout=1.0)
    state = initial_state(0.0)
    off = math.radians(5.0)
    t = 0.0
    while state.phase == PREPARING and t < 2.0:
        t += DT
        out = control_step(plan, state, pose_at(plan, t, 0.0), ServoSample(t, F0 - off), cfg, ROBOT)
        state = out.state
    assert_reason(state, "prepare_timeout")
    assert 1.0 < t <= 1.0 + 1.5 * DT
    assert "alpha_l" in (state.stop_reason or "")


def test_start_check_at_the_end_of_preparing() -> None:
    """The flippers moving to configuration 0 may roll the robot away from the start."""
    plan = straight_plan()
    state = initial_state(0.0)
    out = control_step(plan, state, pose_at(plan, DT, -0.031), ServoSample(DT, F0), CFG, ROBOT)
    assert_reason(out, "start_position")
    out = control_step(plan, state, pose_at(plan, DT, -0.029), ServoSample(DT, F0), CFG, ROBOT)
    assert out.state.phase == FOLLOWING


def test_skipping_several_targets_in_one_step() -> None:
    plan = straight_plan()
    t = 3.0
    state = following_state(plan, t)
    out = control_step(
        plan, state, pose_at(plan, t + DT, 0.001), servo_at(plan, t + DT), CFG, ROBOT
    )
    assert out.state.target_index == 1
    out = control_step(
        plan, out.state, pose_at(plan, t + 2 * DT, 0.046), servo_at(plan, t + 2 * DT), CFG, ROBOT
    )
    assert out.event == EVENT_ADVANCED
    assert out.state.target_index == 4  # s = 0, .015, .03, .045 passed
    assert progress(plan, out.state) == pytest.approx(0.046 / 0.3)


# --------------------------------------------------------------------------------------------
# stop conditions: each fires with its code, and not on good data


def _one_step(
    plan: FollowPlan,
    state: FollowerState,
    t: float,
    along: float,
    lateral: float = 0.0,
    servo: ServoSample | None = None,
) -> StepOutput:
    return control_step(
        plan, state, pose_at(plan, t, along, lateral), servo or servo_at(plan, t), CFG, ROBOT
    )


def test_pose_invalid_stops() -> None:
    plan = straight_plan()
    t = 2.0
    state = following_state(plan, t)
    bad = pose_sample(t + DT, [0, 0, 0], [0, 0, 0, 1], False, ROBOT)
    out = control_step(plan, state, bad, servo_at(plan, t + DT), CFG, ROBOT)
    assert_reason(out, "pose_invalid")
    assert out.event == EVENT_STOPPED
    assert np.all(out.command.tracks == 0.0)
    assert _one_step(plan, state, t + DT, 0.001).state.phase == FOLLOWING


@pytest.mark.parametrize("jump, stops", [(0.049, False), (0.051, True)])
def test_pose_jump(jump: float, stops: bool) -> None:
    plan = straight_plan()
    t = 2.0
    out = _one_step(plan, following_state(plan, t), t + DT, 0.001)
    out = _one_step(plan, out.state, t + 2 * DT, 0.001 + jump)
    if stops:
        assert_reason(out, "pose_jump")
        assert "5.1 cm" in (out.state.stop_reason or "")
    else:
        assert out.state.phase == FOLLOWING


def test_pose_jump_sideways_while_preparing() -> None:
    plan = straight_plan()
    state = initial_state(0.0)
    out = _one_step(plan, state, DT, 0.0, lateral=0.0, servo=ServoSample(DT, np.zeros(4)))
    out = _one_step(plan, out.state, 2 * DT, 0.0, lateral=0.051, servo=ServoSample(DT, np.zeros(4)))
    assert_reason(out, "pose_jump")


def test_pose_frozen_while_moving() -> None:
    plan = straight_plan()
    t = 2.0
    out = _one_step(plan, following_state(plan, t), t + DT, 0.001)
    frozen = pose_at(plan, 0.0, 0.002)
    stopped_at = None
    for k in range(2, 40):
        tk = t + k * DT
        out = control_step(plan, out.state, replace(frozen, t=tk), servo_at(plan, tk), CFG, ROBOT)
        if out.state.phase == STOPPED:
            stopped_at = tk
            break
    assert_reason(out, "pose_frozen")
    # the pose first appeared at t + 2 DT; identical for 0.2 s -> stop at t + 22 DT
    assert stopped_at == pytest.approx(t + 2 * DT + CFG.pose_frozen, abs=DT / 2)


def test_pose_not_frozen_when_still_while_preparing_or_changing() -> None:
    plan = straight_plan()
    state = initial_state(0.0)
    still = pose_at(plan, 0.0, 0.0)
    for k in range(1, 100):  # 1 s of identical poses, tracks at 0: fine
        out = control_step(
            plan,
            state,
            replace(still, t=k * DT),
            ServoSample(k * DT, np.zeros(4)),
            FollowerConfig(prepare_timeout=5.0, stuck_time=5.0),
            ROBOT,
        )
        state = out.state
        assert state.phase == PREPARING
    # moving, poses changing by 0.1 mm: fine
    t = 3.0
    out = _one_step(plan, following_state(plan, t), t + DT, 0.001)
    for k in range(2, 60):
        out = _one_step(plan, out.state, t + k * DT, 0.001 + 1e-4 * k)
        assert out.state.phase == FOLLOWING


def test_servo_error_stops() -> None:
    plan = straight_plan()
    t = 2.0
    state = following_state(plan, t)
    out = _one_step(
        plan, state, t + DT, 0.001, servo=servo_at(plan, t + DT, error="beta_l overload")
    )
    assert_reason(out, "servo_error")
    assert "beta_l overload" in (out.state.stop_reason or "")
    # the held flippers are the last commanded ones
    assert np.all(out.command.flippers == plan.flippers[0])
    assert _one_step(plan, state, t + DT, 0.001).state.phase == FOLLOWING


@pytest.mark.parametrize("age, stops", [(0.09, False), (0.11, True)])
def test_servo_state_too_old_at_a_pose(age: float, stops: bool) -> None:
    plan = straight_plan()
    t = 2.0
    out = _one_step(
        plan, following_state(plan, t), t + DT, 0.001, servo=servo_at(plan, t + DT - age)
    )
    if stops:
        assert_reason(out, "servo_stale")
    else:
        assert out.state.phase == FOLLOWING


def test_flipper_stuck() -> None:
    """Measured flippers stay at 0 while the command rises at 2 rad/s to 0.5 rad: the lag
    passes 10 deg at 0.087 s, so the stop comes 0.5 s later, holding the measured angles."""
    s = s_values(0.3)
    plan = plan_along(s, HEADING, START, flippers=np.tile([0.5, 0.0, 0.0, 0.0], (s.size, 1)))
    state = initial_state(0.0)
    t = 0.0
    while state.phase == PREPARING and t < 2.0:
        t += DT
        out = control_step(
            plan, state, pose_at(plan, t, 0.0), ServoSample(t, np.zeros(4)), CFG, ROBOT
        )
        state = out.state
    assert_reason(state, "flipper_stuck")
    assert "alpha_l" in (state.stop_reason or "")
    first_lag = math.ceil(CFG.stuck_angle / (CFG.flipper_rate * DT)) * DT  # command > 10 deg
    assert t == pytest.approx(DT + first_lag + CFG.stuck_time, abs=1.5 * DT)
    assert np.all(out.command.flippers == 0.0)


def test_flipper_lag_that_recovers_or_stays_small_does_not_stop() -> None:
    s = s_values(0.3)
    plan = plan_along(s, HEADING, START, flippers=np.tile([0.5, 0.0, 0.0, 0.0], (s.size, 1)))
    cfg = FollowerConfig(prepare_timeout=5.0)
    # lags 9.9 deg for 3 s: never stuck
    state = initial_state(0.0)
    for k in range(1, 300):
        t = k * DT
        cmd = state.command_flippers if state.command_flippers is not None else np.zeros(4)
        meas = cmd - np.array([math.radians(9.9), 0, 0, 0]) * (cmd[0] > math.radians(9.9))
        if state.phase != PREPARING:
            break
        out = control_step(plan, state, pose_at(plan, t, 0.0), ServoSample(t, meas), cfg, ROBOT)
        state = out.state
        assert state.phase != STOPPED, state.stop_reason
    # lags 20 deg for 0.4 s, 5 deg for 0.2 s, 20 deg for 0.4 s again: the timer resets
    state = initial_state(0.0)
    lagging = [(0.45, 20.0), (0.65, 5.0), (1.05, 20.0), (1.3, 5.0)]
    for k in range(1, 130):
        t = k * DT
        cmd = state.command_flippers if state.command_flippers is not None else np.zeros(4)
        lag = next(deg for until, deg in lagging if t < until)
        meas = cmd - np.array([math.radians(lag), 0, 0, 0])
        out = control_step(plan, state, pose_at(plan, t, 0.0), ServoSample(t, meas), cfg, ROBOT)
        state = out.state
        assert state.phase == PREPARING, state.stop_reason


@pytest.mark.parametrize(
    "lateral, stops", [(0.049, False), (-0.049, False), (0.051, True), (-0.051, True)]
)
def test_corridor(lateral: float, stops: bool) -> None:
    plan = straight_plan()
    t = 2.0
    out = _one_step(plan, following_state(plan, t), t + DT, 0.1, lateral=lateral)
    if stops:
        assert_reason(out, "corridor")
        side = "left" if lateral > 0 else "right"
        assert side in (out.state.stop_reason or "")
    else:
        assert out.state.phase == FOLLOWING
        assert out.lateral == pytest.approx(lateral)


def test_check_timeouts() -> None:
    state = replace(initial_state(0.0), phase=FOLLOWING)
    assert check_timeouts(state, 10.0, 10.0 - 0.049, 10.0 - 0.099, CFG) is None
    r = check_timeouts(state, 10.0, 10.0 - 0.051, 10.0, CFG)
    assert r is not None and reason_code(r) == "pose_stale"
    r = check_timeouts(state, 10.0, 10.0, 10.0 - 0.101, CFG)
    assert r is not None and reason_code(r) == "servo_stale"
    # nothing received yet: counted from the start of the run
    fresh = initial_state(5.0)
    assert check_timeouts(fresh, 5.04, None, None, CFG) is None
    r = check_timeouts(fresh, 5.06, None, None, CFG)
    assert r is not None and reason_code(r) == "pose_stale"
    for phase in (DONE, STOPPED):
        assert check_timeouts(replace(state, phase=phase), 100.0, 0.0, 0.0, CFG) is None
    stopped = stop(state, r)
    assert_reason(stopped, "pose_stale")


def test_start_checks() -> None:
    plan = straight_plan()
    d = plan.direction
    n = np.array([-d[1], d[0]])
    rng = np.random.default_rng(2)
    for dist, ok in ((0.029, True), (0.031, False)):
        a = rng.uniform(0, 2 * np.pi)
        off = dist * (math.cos(a) * d + math.sin(a) * n)
        p = pose_at(plan, 0.0, float(off @ d), float(off @ n))
        r = check_start(plan, p, ROBOT, CFG)
        assert (r is None) == ok, r
        if not ok:
            assert r is not None and reason_code(r) == "start_position" and "3.1 cm" in r
    for deg, ok in ((4.9, True), (-4.9, True), (5.1, False), (-5.1, False)):
        r = check_start(plan, pose_at(plan, 0.0, 0.0, dyaw=math.radians(deg)), ROBOT, CFG)
        assert (r is None) == ok, r
        if not ok:
            assert r is not None and reason_code(r) == "start_yaw"
    other = RobotModel(geometry=Geometry(track_separation=0.15))
    r = check_start(plan, pose_at(plan, 0.0, 0.0), other, CFG)
    assert r is not None and reason_code(r) == "robot_mismatch"
    r = check_start(plan, pose_sample(0.0, [0, 0, 0], [0, 0, 0, 1], False, ROBOT), ROBOT, CFG)
    assert r is not None and reason_code(r) == "pose_invalid"


# --------------------------------------------------------------------------------------------
# stop, hold and the terminal phases


def test_stop_holds_and_keeps_the_first_reason() -> None:
    plan = straight_plan()
    state = replace(following_state(plan, 1.0), tracks=np.array([0.05, 0.05]))
    s1 = stop(state, "cancelled: operator")
    assert s1.phase == STOPPED and np.all(s1.tracks == 0.0)
    assert np.all(hold_command(s1).flippers == plan.flippers[0])
    assert np.all(hold_command(s1).tracks == 0.0)
    assert stop(s1, "pose_stale: later").stop_reason == "cancelled: operator"
    s2 = stop(state, "flipper_stuck: x", measured=[0.1, 0.2, 0.3, 0.4])
    assert np.all(s2.command_flippers == [0.1, 0.2, 0.3, 0.4])
    # a stopped state ignores further poses, tracks stay 0
    out = _one_step(plan, s1, 1.5, 0.2)
    assert out.state is s1 and out.event is None and np.all(out.command.tracks == 0.0)
    assert hold_command(initial_state(0.0)).flippers is None
    assert len(set(STOP_CODES)) == len(STOP_CODES)
    assert reason_code("pose_jump: 7.2 cm between consecutive poses") == "pose_jump"


def test_done_stays_done_with_tracks_zero() -> None:
    plan = straight_plan()
    t = 2.0
    out = _one_step(plan, following_state(plan, t, index=plan.size - 1), t + DT, 0.3005)
    assert out.event == EVENT_DONE and out.state.phase == DONE
    assert np.all(out.command.tracks == 0.0)
    out2 = _one_step(plan, out.state, t + 2 * DT, 0.31)
    assert out2.state.phase == DONE and out2.event is None
    assert np.all(out2.command.tracks == 0.0)
    assert check_timeouts(out2.state, t + 10, t, t, CFG) is None
