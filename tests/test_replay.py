"""The tracker bridge's replay source, pure part: bags, frame alignment, validity, timing.

Tests marked by the ``runs`` fixtures read the authors' bags from ``../shared/data`` and skip
when that folder is absent; the others craft their own input (small bags written here).
"""

from __future__ import annotations

import math
from itertools import islice
from pathlib import Path

import numpy as np
import pytest

from services.tracker_bridge.replay import (
    DEFAULT_TOPIC,
    STAR_CENTER_BODY_CORRECTION,
    RecordedRun,
    ReplayError,
    ReplaySchedule,
    ScheduledFrame,
    Transform,
    align_to_start,
    apply,
    dropouts,
    frame_validity,
    identity_transform,
    load_run,
    orientation_jumps,
    pose_validity,
    quaternion_multiply,
    transform_from_7,
    world_transform,
)
from shared.maps import shared_data_dir
from shared.pose import base_from_rigid_body, matrix_from_quaternion, quaternion_from_euler
from shared.robot import RobotModel

RUNS = shared_data_dir() / "star-center-runs"
ROBOT = RobotModel()
# the authors' maps: S_middle,2 starts at row 579 and the run ends at row 350, 0.003 m a pixel
RUN_END_X = (579 - 350) * 0.003  # 0.687 m


def _bag(name: str) -> Path:
    path = RUNS / name
    if not path.is_file():
        pytest.skip(f"shared data absent: {path} (the authors' runs, see shared/data/README.md)")
    return path


@pytest.fixture(scope="module")
def step_20() -> RecordedRun:
    return load_run(_bag("step_20.bag"))


@pytest.fixture(scope="module")
def step_20_world(step_20: RecordedRun) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World O (N, 3), yaw, pitch, roll (3, N) of step_20 aligned to its start, and the kept
    mask (N,) (valid and not an orientation flip)."""
    t = align_to_start(step_20, ROBOT)
    p, q = apply(t, step_20.position, step_20.quaternion)
    kept = frame_validity(step_20) & ~orientation_jumps(q)
    origin, yaw, pitch, roll = base_from_rigid_body(p, q, ROBOT)
    return origin, np.stack([yaw, pitch, roll]), kept


def _random_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _write_bag(path: Path, topics: dict[str, list[tuple[float, tuple[float, ...]]]]) -> None:
    """A ROS 1 bag with PoseStamped topics: topic -> [(stamp, (x, y, z, qx, qy, qz, qw))]."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    t = store.types
    with Writer(path) as writer:
        for topic, frames in topics.items():
            conn = writer.add_connection(topic, "geometry_msgs/msg/PoseStamped", typestore=store)
            for seq, (stamp, v) in enumerate(frames):
                sec = int(stamp)
                nsec = round((stamp - sec) * 1e9)
                msg = t["geometry_msgs/msg/PoseStamped"](
                    header=t["std_msgs/msg/Header"](
                        seq=seq,
                        stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                        frame_id="world",
                    ),
                    pose=t["geometry_msgs/msg/Pose"](
                        position=t["geometry_msgs/msg/Point"](x=v[0], y=v[1], z=v[2]),
                        orientation=t["geometry_msgs/msg/Quaternion"](
                            x=v[3], y=v[4], z=v[5], w=v[6]
                        ),
                    ),
                )
                data = store.serialize_ros1(msg, "geometry_msgs/msg/PoseStamped")
                writer.write(conn, sec * 10**9 + nsec + 200_000, data)


# ---------------------------------------------------------------------------------------------
# loading


def test_load_step_20(step_20: RecordedRun) -> None:
    n = len(step_20)
    assert 1100 <= n <= 1120  # measured: 1110
    assert step_20.position.shape == (n, 3) and step_20.quaternion.shape == (n, 4)
    assert step_20.receive_time.shape == (n,)
    assert 110.0 <= step_20.mean_rate <= 125.0  # measured: 120.0 Hz
    s = step_20.source_stamp
    assert np.all(np.diff(s) > 0)
    assert 1546300800 <= s[0] < 1577836800  # July 2019, Unix time
    # the recorder logged each message a fraction of a millisecond after its stamp
    lag = step_20.receive_time - s
    assert np.all((lag >= 0) & (lag < 0.01))
    assert step_20.topic == DEFAULT_TOPIC and step_20.frame_id == "world"
    assert np.all(frame_validity(step_20))
    assert not step_20.position.flags.writeable


def test_load_crafted_bag(tmp_path: Path) -> None:
    frames = [(1564127883.0 + 0.01 * i, (0.1 * i, 0.0, 0.04, 0.0, 0.0, 0.0, 1.0)) for i in range(5)]
    path = tmp_path / "run.bag"
    _write_bag(path, {"/mocap/pose": frames})
    run = load_run(path, topic="/mocap/pose")
    assert len(run) == 5
    np.testing.assert_allclose(
        run.source_stamp - run.source_stamp[0], 0.01 * np.arange(5), atol=1e-6
    )
    np.testing.assert_allclose(run.receive_time - run.source_stamp, 2e-4, atol=1e-6)
    np.testing.assert_allclose(run.position[:, 0], 0.1 * np.arange(5))
    np.testing.assert_allclose(run.quaternion, np.tile([0.0, 0.0, 0.0, 1.0], (5, 1)))
    assert run.path == path and run.frame_id == "world"


def test_load_errors(tmp_path: Path) -> None:
    with pytest.raises(ReplayError, match="no such file"):
        load_run(tmp_path / "absent.bag")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"this is not a bag at all")
    with pytest.raises(ReplayError, match="not a readable bag"):
        load_run(junk)
    path = tmp_path / "run.bag"
    _write_bag(
        path,
        {"/a/pose": [(1.0, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))], "/empty/pose": []},
    )
    with pytest.raises(ReplayError, match=r"no topic '/b/pose'.*/a/pose"):
        load_run(path, topic="/b/pose")
    with pytest.raises(ReplayError, match="has no messages"):
        load_run(path, topic="/empty/pose")


def test_load_errors_on_a_real_bag() -> None:
    path = _bag("step_20.bag")
    with pytest.raises(ReplayError, match=r"no topic '/vrpn_client_node/test2/pose'.*/Wheel"):
        load_run(path, topic="/vrpn_client_node/test2/pose")
    with pytest.raises(ReplayError, match="Float64MultiArray, not geometry_msgs/msg/PoseStamped"):
        load_run(path, topic="/Wheel")


# ---------------------------------------------------------------------------------------------
# alignment on the authors' runs


def test_align_to_start_puts_the_first_pose_at_the_origin(
    step_20: RecordedRun, step_20_world: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> None:
    origin, angles, _ = step_20_world
    np.testing.assert_allclose(origin[0, :2], 0.0, atol=1e-9)
    assert abs(angles[0, 0]) < 1e-9  # yaw of x_B
    # z kept as recorded: only a rotation about z and an x, y translation
    t = align_to_start(step_20, ROBOT)
    assert t.translation[2] == 0.0 and t.rotation[0] == 0.0 and t.rotation[1] == 0.0
    p, _ = apply(t, step_20.position, step_20.quaternion)
    np.testing.assert_allclose(p[:, 2], step_20.position[:, 2])
    assert 0.035 < origin[0, 2] < 0.05  # on the floor: r = 0.035 m, measured 0.0435 m


def test_aligned_run_drives_forward_to_the_run_end(
    step_20_world: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> None:
    origin, angles, kept = step_20_world
    o = origin[kept]
    # measured 0.681 m. The run ends when S_middle,2 is 0.687 m ahead, but the follower decides
    # that on its own pose estimate and the recording stops on its own; all 21 completed runs
    # end within 0.678..0.692 m. 2 cm (about 7 map pixels) covers that and the rigid body's
    # few millimetres of offset uncertainty, and still fails for a reversed or shifted frame.
    assert o[-1, 0] == pytest.approx(RUN_END_X, abs=0.02)
    assert np.all(np.abs(o[:, 1]) < 0.1)  # measured max 0.023 m
    assert np.all(np.diff(o[:, 0]) > -0.005)  # forward all the way (measured >= -0.2 mm)
    assert np.all(np.abs(angles[0, kept]) < math.radians(20))  # measured max 6.5 deg
    # climbing the step, the nose rises first: pitch < 0 (METHOD: pitch > 0 is nose down)
    pitch = angles[1, kept]
    assert pitch[np.argmax(np.abs(pitch) > math.radians(10))] < 0
    assert o[-1, 2] - o[0, 2] == pytest.approx(0.095, abs=0.005)  # on top of the step


def test_without_the_body_correction_the_robot_would_drive_backward(step_20: RecordedRun) -> None:
    t = align_to_start(step_20, ROBOT, body_correction=(0.0, 0.0, 0.0, 1.0))
    p, q = apply(t, step_20.position, step_20.quaternion)
    origin, _, _, _ = base_from_rigid_body(p[-1], q[-1], ROBOT)
    assert origin[0] < -0.5  # the recorded x axis points backward


def test_roll_sign_on_the_inclined_ramp() -> None:
    """iramp maps rise toward the robot's left (lower column index, README): roll > 0."""
    run = load_run(_bag("iramp_0.bag"))
    p, q = apply(align_to_start(run, ROBOT), run.position, run.quaternion)
    _, _, _, roll = base_from_rigid_body(p[-1], q[-1], ROBOT)
    # the map's slope there: 7 grey levels per 20 px, 0.159 m per 70 levels -> 14.8 deg
    assert math.degrees(float(roll)) == pytest.approx(14.8, abs=3.0)  # measured 15.6


def test_orientation_flips_in_the_recording(
    step_20: RecordedRun, step_20_world: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> None:
    origin, _, kept = step_20_world
    flipped = ~kept
    assert 0 < flipped.sum() < 0.1 * len(step_20)  # measured: 43 of 1110
    # the positions stay smooth, O from a flipped orientation jumps by about L_b
    assert np.max(np.linalg.norm(np.diff(step_20.position, axis=0), axis=1)) < 0.01
    # (flips about x_B leave O in place, those about y_B move it)
    assert np.max(np.abs(np.diff(origin[:, 0]))) > 0.1  # measured 0.145 m
    # without them O moves at most what the robot drives while the flips last (up to 0.3 s):
    # measured 33 mm
    assert np.max(np.linalg.norm(np.diff(origin[kept], axis=0), axis=1)) < 0.05


def test_orientation_jumps_crafted() -> None:
    base = quaternion_from_euler(np.linspace(0, 0.2, 6), np.zeros(6), np.zeros(6))
    flip = quaternion_multiply(base, [1.0, 0.0, 0.0, 0.0])  # pi about x_B
    q = base.copy()
    q[2:4] = flip[2:4]
    q[5] = np.nan
    assert orientation_jumps(q).tolist() == [False, False, True, True, False, False]
    assert orientation_jumps(np.full((2, 4), np.nan)).tolist() == [False, False]


# ---------------------------------------------------------------------------------------------
# transforms


def test_quaternion_multiply_composes_rotations() -> None:
    rng = np.random.default_rng(1)
    a, b = _random_quaternions(rng, 20), _random_quaternions(rng, 20)
    np.testing.assert_allclose(
        matrix_from_quaternion(quaternion_multiply(a, b)),
        matrix_from_quaternion(a) @ matrix_from_quaternion(b),
        atol=1e-12,
    )


def test_transform_round_trip_and_composition() -> None:
    rng = np.random.default_rng(7)
    p = rng.uniform(-5, 5, size=(50, 3))
    q = _random_quaternions(rng, 50)
    for _ in range(5):
        t = Transform(
            _random_quaternions(rng, 1)[0],
            rng.uniform(-3, 3, 3),
            _random_quaternions(rng, 1)[0],
        )
        pw, qw = apply(t, p, q)
        r_t, r_b = t.matrix, matrix_from_quaternion(t.body)
        np.testing.assert_allclose(pw, p @ r_t.T + t.translation, atol=1e-12)
        np.testing.assert_allclose(
            matrix_from_quaternion(qw), r_t @ matrix_from_quaternion(q) @ r_b, atol=1e-12
        )
        p2, q2 = apply(t.inverse(), pw, qw)
        np.testing.assert_allclose(p2, p, atol=1e-12)
        sign = np.sign(np.sum(q2 * q, axis=1, keepdims=True))
        np.testing.assert_allclose(q2 * sign, q, atol=1e-12)
        # leading shapes broadcast: one pose
        p1, q1 = apply(t, p[3], q[3])
        np.testing.assert_allclose(p1, pw[3])
        np.testing.assert_allclose(q1, qw[3])


def test_transform_from_7() -> None:
    half = math.sqrt(0.5)
    t = transform_from_7([1.0, 2.0, 3.0, 0.0, 0.0, half, half], body_correction=(0, 0, 0, 1))
    p, q = apply(t, [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], [[0.0, 0.0, 0.0, 1.0]] * 2)
    np.testing.assert_allclose(p, [[1.0, 2.0, 3.0], [1.0, 3.0, 3.0]], atol=1e-12)  # x -> y
    np.testing.assert_allclose(q, [[0.0, 0.0, half, half]] * 2, atol=1e-12)
    assert t.as_7() == pytest.approx((1.0, 2.0, 3.0, 0.0, 0.0, half, half))
    # by default the bags' body correction, pi about z: x_B = -x of the rigid body
    _, qd = apply(transform_from_7([0, 0, 0, 0, 0, 0, 1]), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(matrix_from_quaternion(qd) @ [1, 0, 0], [-1, 0, 0], atol=1e-12)
    for bad in ([0.0] * 6, [0.0] * 7, [0, 0, 0, 0, 0, 0, 2], [0, 0, 0, 0, 0, 0, math.nan]):
        with pytest.raises(ReplayError, match="mocap_to_world"):
            transform_from_7(bad)


def test_align_to_start_crafted_and_its_errors() -> None:
    yaw0 = 2.0  # the rigid body's heading; B is turned by pi from it
    q_rb = quaternion_from_euler(np.full(3, yaw0), np.zeros(3), np.zeros(3))
    along = np.array([math.cos(yaw0), math.sin(yaw0), 0.0])  # the rigid body's own x
    pos = np.array([5.0, -1.0, 0.04]) + np.array([0.0, 0.1, 0.2])[:, None] * along
    bad = np.array([[0.0, 0.0, 0.0, 0.0], [np.nan, 0, 0, 1]])
    run = RecordedRun(
        np.arange(5.0),
        np.arange(5.0),
        np.vstack([pos[:2], pos]),
        np.vstack([bad, q_rb]),
    )
    t = align_to_start(run, ROBOT)
    p, q = apply(t, run.position, run.quaternion)
    origin, yaw, _, _ = base_from_rigid_body(p[2:], q[2:], ROBOT)
    np.testing.assert_allclose(origin[0], [0.0, 0.0, 0.04], atol=1e-12)  # first valid frame
    assert abs(yaw[0]) < 1e-12
    # the rigid body moved along its own +x, i.e. backward: the robot drives toward -x
    assert origin[2, 0] == pytest.approx(-0.2)
    assert pose_validity(p, q).tolist() == [False, False, True, True, True]
    with pytest.raises(ReplayError, match="no valid frame"):
        align_to_start(RecordedRun(np.zeros(2), np.zeros(2), pos[:2], bad), ROBOT)
    upside_down = quaternion_multiply(q_rb[0], [1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ReplayError, match="from up"):
        align_to_start(RecordedRun([0.0], [0.0], pos[:1], [upside_down]), ROBOT)
    # the configuration's choice
    assert world_transform(run, ROBOT, align="none").as_7() == (0, 0, 0, 0, 0, 0, 1)
    np.testing.assert_allclose(world_transform(run, ROBOT).as_7(), t.as_7())
    explicit = world_transform(run, ROBOT, mocap_to_world=[1, 0, 0, 0, 0, 0, 1])
    assert explicit.as_7()[0] == 1.0
    np.testing.assert_allclose(identity_transform().body, STAR_CENTER_BODY_CORRECTION)


# ---------------------------------------------------------------------------------------------
# validity and dropouts


def test_validity_of_crafted_frames() -> None:
    q = np.array(
        [
            [0.0, 0.0, 0.0, 1.0],  # good
            [0.0, 0.0, 0.0, 1.0005],  # within the 1e-3 norm tolerance
            [0.0, 0.0, 0.0, 0.0],  # zero
            [np.nan, 0.0, 0.0, 1.0],
            [np.inf, 0.0, 0.0, 1.0],
            [0.0, 0.0, 0.0, 2.0],  # not unit
            [0.5, 0.5, 0.5, 0.5],  # good
            [0.0, 0.0, 0.0, 1.0],  # good quaternion, position NaN below
        ]
    )
    p = np.zeros((8, 3))
    p[7, 1] = np.nan
    expected = [True, True, False, False, False, False, True, False]
    run = RecordedRun(np.arange(8.0), np.arange(8.0), p, q)
    assert frame_validity(run).tolist() == expected
    assert frame_validity(run, tolerance=1e-4).tolist()[1] is False
    # apply keeps bad frames bad
    pw, qw = apply(Transform([0.0, 0.0, 0.6, 0.8], [1.0, 2.0, 3.0]), p, q)
    assert pose_validity(pw, qw).tolist() == expected


def test_recorded_run_shapes() -> None:
    with pytest.raises(ReplayError, match="position"):
        RecordedRun(np.zeros(3), np.zeros(3), np.zeros((2, 3)), np.zeros((3, 4)))
    with pytest.raises(ReplayError, match="N >= 1"):
        RecordedRun(np.zeros(0), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)))


def test_dropouts() -> None:
    s = 1564127883.0 + np.array([0.0, 0.01, 0.02, 0.10, 0.11, 0.20, 0.19, 0.30, 0.35])
    # gaps: .01 .01 .08 .01 .09 -.01 (backward: not a gap) .11 .05 (not above the timeout)
    assert dropouts(s, 0.05).tolist() == [3, 5, 7]
    assert dropouts(s, 0.2).tolist() == []
    assert dropouts(s[:1], 0.05).tolist() == []
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ReplayError, match="timeout"):
            dropouts(s, bad)


def test_dropouts_in_the_recordings(step_20: RecordedRun) -> None:
    # step_20's largest gap is 20 ms: no dropout at the deployment default of 50 ms
    assert dropouts(step_20.source_stamp, 0.05).size == 0
    assert dropouts(step_20.source_stamp, 0.015).size > 0


# ---------------------------------------------------------------------------------------------
# timing


def test_schedule_once() -> None:
    s = 1564127883.0 + np.array([0.0, 0.01, 0.03, 0.03, 0.06])
    sched = ReplaySchedule(s)
    frames = list(sched)
    assert [f.frame for f in frames] == [0, 1, 2, 3, 4]
    assert all(f.loop == 0 for f in frames)
    np.testing.assert_allclose([f.delay for f in frames], [0.0, 0.01, 0.03, 0.03, 0.06], atol=1e-6)
    assert sched.duration == pytest.approx(0.06)
    assert [f.frame for f in sched.frames_from(0.025)] == [2, 3, 4]
    assert list(sched.frames_from(0.07)) == []
    # twice as fast: half the delays
    fast = [f.delay for f in ReplaySchedule(s, speed=2.0)]
    np.testing.assert_allclose(fast, [0.0, 0.005, 0.015, 0.015, 0.03], atol=1e-6)


def test_schedule_loop() -> None:
    s = 1564127883.0 + np.array([0.0, 0.01, 0.03, 0.06])
    sched = ReplaySchedule(s, loop=True)
    # the next pass starts one (median) frame interval after the last frame: 0.06 + 0.02
    assert sched.period == pytest.approx(0.08)
    frames = list(islice(sched, 10))
    assert [(f.frame, f.loop) for f in frames] == [
        (0, 0), (1, 0), (2, 0), (3, 0), (0, 1), (1, 1), (2, 1), (3, 1), (0, 2), (1, 2)
    ]  # fmt: skip
    expected = [0.0, 0.01, 0.03, 0.06, 0.08, 0.09, 0.11, 0.14, 0.16, 0.17]
    # float64 seconds of 2019 Unix time resolve 0.24 us: delays are good to 1e-6 s
    np.testing.assert_allclose([f.delay for f in frames], expected, atol=1e-6)
    assert all(b.delay >= a.delay for a, b in zip(frames, frames[1:], strict=False))
    assert frames[5] == ScheduledFrame(sched.delay(1, 1), 1, 1)
    # resuming late: the first frame due at or after 0.10 s is frame 2 of pass 1
    assert next(iter(sched.frames_from(0.10)))[1:] == (2, 1)
    assert next(iter(sched.frames_from(0.07)))[1:] == (0, 1)
    # an explicit gap
    assert ReplaySchedule(s, loop=True, loop_gap=0.5).period == pytest.approx(0.56)


def test_schedule_edge_cases() -> None:
    # stamps going backward are published right after their predecessor, never before
    back = ReplaySchedule([10.0, 10.02, 10.01, 10.03])
    np.testing.assert_allclose([f.delay for f in back], [0.0, 0.02, 0.02, 0.03], atol=1e-9)
    # one frame: fine once, looping needs a gap
    assert list(ReplaySchedule([5.0])) == [ScheduledFrame(0.0, 0, 0)]
    with pytest.raises(ReplayError, match="loop_gap"):
        ReplaySchedule([5.0], loop=True)
    looped = list(islice(ReplaySchedule([5.0], loop=True, loop_gap=0.1), 3))
    np.testing.assert_allclose([f.delay for f in looped], [0.0, 0.1, 0.2])
    for bad_stamps in ([], [[1.0, 2.0]], [0.0, math.nan]):
        with pytest.raises(ReplayError, match="stamps"):
            ReplaySchedule(bad_stamps)
    with pytest.raises(ReplayError, match="speed"):
        ReplaySchedule([0.0, 1.0], speed=0.0)


def test_schedule_of_a_recorded_run(step_20: RecordedRun) -> None:
    sched = ReplaySchedule(step_20.source_stamp, loop=True)
    n = len(step_20)
    first = list(islice(sched, n + 2))
    assert first[n - 1].delay == pytest.approx(step_20.duration)
    assert first[n].frame == 0 and first[n].loop == 1
    # measured stamp intervals are 10 ms or 20 ms (median 10 ms)
    assert first[n].delay - first[n - 1].delay == pytest.approx(1 / 120, abs=0.002)
