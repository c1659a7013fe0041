"""``flipper calibrate`` against an emulated XM430 bus, the operator's answers scripted."""

from __future__ import annotations

import argparse
from pathlib import Path

from services.servo_driver.dxl_config import dynamixel_config
from services.servo_driver.xm430_emulator import XM430Bus
from shared.calibrate import run
from shared.robot import load_robot

IDS = {"track_left": 4, "track_right": 3, "alpha_l": 6, "alpha_r": 1, "beta_l": 2, "beta_r": 5}
ZERO = {"alpha_l": 2000, "alpha_r": 2100, "beta_l": 1900, "beta_r": 2048}
LIFT_SIGN = {"alpha_l": -1, "alpha_r": 1, "beta_l": 1, "beta_r": -1}


class Operator:
    """Answers the prompts by doing to the emulated robot what a person would do."""

    def __init__(self, bus: XM430Bus, lift_ticks: int = 350, track_answers=("y", "n")) -> None:
        self.bus = bus
        self.lift = lift_ticks
        self.answers = list(track_answers)
        self.prompts: list[str] = []
        self.track_torque_seen: list[bool] = []

    def __call__(self, prompt: str) -> str:
        self.prompts.append(prompt)
        if prompt.startswith("2. Place all four flippers"):
            for n, z in ZERO.items():
                self.bus.set_present(IDS[n], position=z)
        for n in ZERO:
            if f"Lift the tip of the {n} flipper" in prompt:
                self.bus.set_present(IDS[n], position=ZERO[n] + LIFT_SIGN[n] * self.lift)
            if f"Put the {n} flipper back" in prompt:
                self.bus.set_present(IDS[n], position=ZERO[n])
        if "surface move" in prompt:
            return self.answers.pop(0)
        return ""


def _robot_file(tmp_path: Path, port: str) -> Path:
    p = tmp_path / "robot.toml"
    p.write_text(f'name = "lab"\n[servos]\nport = "{port}"\n', encoding="utf-8")
    return p


def _args(robot: Path, out: Path | None = None) -> argparse.Namespace:
    return argparse.Namespace(
        robot=str(robot), port=None, out=str(out) if out else None, mocap=False, config=None
    )


def test_calibration_writes_measured_zeros_and_directions(tmp_path: Path) -> None:
    with XM430Bus(motion="external") as bus:
        robot_file = _robot_file(tmp_path, bus.port)
        before = dynamixel_config(load_robot(robot_file))
        op = Operator(bus)
        said: list[str] = []
        assert run(_args(robot_file), ask=op, say=said.append) == 0, said
        # torque is off again on every servo
        assert all(bus.register(i, "torque_enable") == 0 for i in IDS.values())
    cfg = dynamixel_config(load_robot(robot_file))
    for n, z in ZERO.items():
        j = getattr(cfg, n)
        assert j.zero_offset == z
        assert j.direction == LIFT_SIGN[n]
        assert j.id == IDS[n]  # merged over the defaults
    assert cfg.track_left.direction == before.track_left.direction  # "y": kept
    assert cfg.track_right.direction == -before.track_right.direction  # "n": flipped
    assert (tmp_path / "robot.toml.bak").is_file()
    assert any("wrote" in s for s in said)


def test_a_flipper_that_barely_moved_writes_nothing(tmp_path: Path) -> None:
    with XM430Bus(motion="external") as bus:
        robot_file = _robot_file(tmp_path, bus.port)
        text = robot_file.read_text()
        said: list[str] = []
        assert run(_args(robot_file), ask=Operator(bus, lift_ticks=60), say=said.append) == 1
    assert robot_file.read_text() == text
    assert "less than 10" in said[-1] and "alpha_l" in said[-1]


def test_a_missing_servo_is_named(tmp_path: Path) -> None:
    with XM430Bus(motion="external") as bus:
        bus.remove_servo(2)
        robot_file = _robot_file(tmp_path, bus.port)
        said: list[str] = []
        assert run(_args(robot_file), ask=Operator(bus), say=said.append) == 1
    assert "beta_l (id 2) does not answer" in said[-1]


def test_a_wrong_model_is_named(tmp_path: Path) -> None:
    with XM430Bus(
        servos={4: 1020, 3: 1030, 6: 1020, 1: 1020, 2: 1020, 5: 1020}, motion="external"
    ) as bus:
        robot_file = _robot_file(tmp_path, bus.port)
        said: list[str] = []
        assert run(_args(robot_file), ask=Operator(bus), say=said.append) == 1
    assert "track_left (id 4) is model 1020" in said[-1]


def test_mocap_calibration_finds_the_offset_and_the_start_frame() -> None:
    import math

    import numpy as np

    from services.tracker_bridge.natnet_emulator import NatNetServer
    from services.tracker_bridge.natnet_source import frame_to_pose, parse_mocap_to_world
    from shared.calibrate import calibrate_mocap
    from shared.deployment import load_deployment
    from shared.pose import base_from_rigid_body, rigid_body_pose
    from shared.robot import RobotModel

    true_offset = (0.081, -0.004, 0.052)  # what the lab's rigid body really is
    robot = RobotModel.model_validate({"motion_capture": {"rigid_body_offset": true_offset}})
    start = np.array([1.2, -0.4, 0.0])  # the floor point, in the mocap frame (z up)
    yaw = math.radians(30)
    o = start + [0.0, 0.0, robot.geometry.wheel_radius]
    pos, quat = rigid_body_pose(o, yaw, 0.0, 0.0, robot)
    server = NatNetServer(up_axis="y")
    server.start(rate=200)

    def operator(prompt: str) -> str:
        if prompt.startswith("5."):
            server.remove_rigid_body(1)
            server.set_loose_markers([start])
        else:
            server.set_loose_markers([])
            server.set_rigid_body(1, pos, quat)
        return ""

    try:
        cfg = load_deployment(
            environ={"FLIPPER_TRACKER_BRIDGE__NATNET_COMMAND_PORT": str(server.command_port)}
        )
        said: list[str] = []
        # the robot file does not know the offset yet: calibration must measure it
        cal = calibrate_mocap(RobotModel(), cfg, ask=operator, say=said.append, frames=20)
        frame = server.build_frame()
    finally:
        server.stop()
    assert np.allclose(cal.rigid_body_offset, true_offset, atol=1e-5)
    pose = frame_to_pose(frame, 1, "y", parse_mocap_to_world(cal.mocap_to_world))
    assert pose is not None and pose.valid
    measured = RobotModel.model_validate(
        {"motion_capture": {"rigid_body_offset": cal.rigid_body_offset}}
    )
    o2, yaw2, pitch, roll = base_from_rigid_body(pose.position, pose.orientation, measured)
    assert np.allclose(o2, [0.0, 0.0, robot.geometry.wheel_radius], atol=1e-5)
    assert abs(float(yaw2)) < 1e-5 and abs(float(pitch)) < 1e-5 and abs(float(roll)) < 1e-5
