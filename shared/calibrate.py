"""``flipper calibrate``: the guided bring-up of a real robot's servos (and its mocap frame).

Step by step, each step said before it is done, with the operator answering at a prompt:

1. connect to the bus (the robot file's ``[servos]`` port and baud, or ``--port``), ping every
   joint's ID and check its model number; torque off everywhere;
2. the operator places all four flippers in line with the base: each flipper's present
   position becomes its ``zero_offset``;
3. for each flipper, the operator lifts its tip by hand (about 30 deg): the sign of the
   change gives ``direction`` (tip up is positive, METHOD section 1); a flipper that moved
   less than 10 deg is an error (nothing is written);
4. with the robot lifted (tracks free), each track is run slowly forward for a second
   (velocity mode, torque on only for that track, then off again) and the operator says
   whether its surface moved as it would to drive the robot forward: ``direction`` is kept or
   flipped;
5. with ``--mocap``: a marker on the floor at the start point, then the robot standing on it
   (S_middle,2 over the point) facing +x: NatNet frames give the rigid body's offset in B
   (written to the robot file's ``[motion_capture]``) and ``mocap_to_world`` (printed as the
   deployment line to set).

The robot file is written (``--out``, default: the input, after a ``.bak`` copy) only when
every step succeeded. ``ask`` and ``say`` are injected, so tests answer the prompts with an
emulated bus (``services.servo_driver.xm430_emulator``).
"""

from __future__ import annotations

import math
import shutil
import sys
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shared.robot import RobotModel, load_robot, robot_from_dict
from shared.toml_file import read_toml

Ask = Callable[[str], str]
Say = Callable[[str], None]

MIN_LIFT = math.radians(10.0)
TRACK_TEST_SPEED = 0.02  # m/s at the track surface
TRACK_TEST_TIME = 1.0  # s

ADDR_TORQUE = 64
ADDR_MODE = 11
ADDR_GOAL_VELOCITY = 104
ADDR_PRESENT_POSITION = 132
ADDR_MODEL = 0


class CalibrationError(RuntimeError):
    """A step failed; the message says which and why. Nothing was written."""


class CalibrationFileError(CalibrationError, ValueError):
    """The robot file cannot be read."""


@dataclass
class Result:
    zero_offsets: dict[str, int]
    directions: dict[str, int]
    mocap_to_world: list[float] | None = None
    rigid_body_offset: tuple[float, float, float] | None = None


class _Bus:
    """The few SDK calls calibration needs (one port, one thread)."""

    def __init__(self, port: str, baud: int) -> None:
        from dynamixel_sdk import PacketHandler, PortHandler

        self.port = PortHandler(port)
        self.ph = PacketHandler(2.0)
        if not self.port.openPort():
            raise CalibrationError(f"cannot open the serial port {port}")
        if not self.port.setBaudRate(baud):
            raise CalibrationError(f"cannot set {baud} baud on {port}")

    def _ok(self, what: str, result: int, error: int) -> None:
        from dynamixel_sdk import COMM_SUCCESS

        if result != COMM_SUCCESS:
            raise CalibrationError(f"{what}: {self.ph.getTxRxResult(result)}")
        if error:
            raise CalibrationError(f"{what}: {self.ph.getRxPacketError(error)}")

    def ping(self, dxl_id: int) -> int:
        model, result, error = self.ph.ping(self.port, dxl_id)
        self._ok(f"ping id {dxl_id}", result, error)
        return int(model)

    def write1(self, dxl_id: int, addr: int, value: int) -> None:
        result, error = self.ph.write1ByteTxRx(self.port, dxl_id, addr, value)
        self._ok(f"write id {dxl_id} @{addr}", result, error)

    def write4(self, dxl_id: int, addr: int, value: int) -> None:
        result, error = self.ph.write4ByteTxRx(self.port, dxl_id, addr, value & 0xFFFFFFFF)
        self._ok(f"write id {dxl_id} @{addr}", result, error)

    def read4_signed(self, dxl_id: int, addr: int) -> int:
        value, result, error = self.ph.read4ByteTxRx(self.port, dxl_id, addr)
        self._ok(f"read id {dxl_id} @{addr}", result, error)
        return value - (1 << 32) if value >= 1 << 31 else int(value)

    def close(self) -> None:
        self.port.closePort()


def calibrate_servos(robot: RobotModel, ask: Ask, say: Say, *, port: str | None = None) -> Result:
    """Steps 1-4 against the bus; the measured zero offsets and directions."""
    from services.servo_driver.dxl_config import dynamixel_config
    from services.servo_driver.dxl_units import ticks_to_angle, track_speed_to_units

    cfg = dynamixel_config(robot)
    joints = cfg.joints()
    bus = _Bus(port or cfg.port, cfg.baud)
    try:
        say(f"1. bus {port or cfg.port} at {cfg.baud} baud: checking the six servos")
        for name, j in joints.items():
            try:
                model = bus.ping(j.id)
            except CalibrationError as exc:
                raise CalibrationError(f"{name} (id {j.id}) does not answer: {exc}") from None
            if model != j.model:
                raise CalibrationError(
                    f"{name} (id {j.id}) is model {model}, the robot file expects {j.model}"
                )
            bus.write1(j.id, ADDR_TORQUE, 0)
            say(f"   {name}: id {j.id}, model {model}, torque off")
        ask(
            "2. Place all four flippers in line with the base (tips pointing away from it). "
            "Press Enter when they are."
        )
        flippers = ("alpha_l", "alpha_r", "beta_l", "beta_r")
        zero = {n: bus.read4_signed(joints[n].id, ADDR_PRESENT_POSITION) for n in flippers}
        say("   zero offsets (ticks): " + ", ".join(f"{n} {zero[n]}" for n in flippers))
        directions: dict[str, int] = {}
        for n in flippers:
            ask(
                f"3. Lift the tip of the {n} flipper by hand by about 30 degrees and hold it. "
                "Press Enter."
            )
            now = bus.read4_signed(joints[n].id, ADDR_PRESENT_POSITION)
            moved = ticks_to_angle(now, zero[n], 1)
            if abs(moved) < MIN_LIFT:
                raise CalibrationError(
                    f"{n} moved {math.degrees(moved):.1f} deg, less than "
                    f"{math.degrees(MIN_LIFT):.0f}: lift it further (or is it the right flipper?)"
                )
            directions[n] = 1 if moved > 0 else -1
            say(
                f"   {n}: tip up reads {math.degrees(moved):+.1f} deg -> direction "
                f"{directions[n]:+d}"
            )
            ask(f"   Put the {n} flipper back in line with the base. Press Enter.")
        for n in ("track_left", "track_right"):
            j = joints[n]
            ask(
                f"4. Lift the robot so its tracks are free. Press Enter to run the {n} slowly "
                "for a second."
            )
            bus.write1(j.id, ADDR_MODE, 1)
            bus.write1(j.id, ADDR_TORQUE, 1)
            units = track_speed_to_units(
                TRACK_TEST_SPEED, robot.geometry.wheel_radius, j.ratio, j.direction
            )
            try:
                bus.write4(j.id, ADDR_GOAL_VELOCITY, units)
                time.sleep(TRACK_TEST_TIME)
            finally:
                bus.write4(j.id, ADDR_GOAL_VELOCITY, 0)
                bus.write1(j.id, ADDR_TORQUE, 0)
            answer = (
                ask(f"   Did the {n}'s surface move as it would to drive the robot forward? [y/n]")
                .strip()
                .lower()
            )
            if answer not in ("y", "yes", "n", "no"):
                raise CalibrationError(f"{n}: answer y or n, got {answer!r}")
            directions[n] = j.direction if answer.startswith("y") else -j.direction
            say(f"   {n}: direction {directions[n]:+d}")
        return Result(zero_offsets=zero, directions=directions)
    finally:
        bus.close()


@dataclass
class MocapCalibration:
    mocap_to_world: list[float]  # [x, y, z, qx, qy, qz, qw]
    rigid_body_offset: tuple[float, float, float]  # the rigid body's origin in B (m)


def _frames(cfg: Any, count: int, what: str) -> list[Any]:
    """``count`` NatNet frames (5 s at most) from the deployment's server."""
    from services.tracker_bridge.natnet_source import NatNetClient

    tc = cfg.tracker_bridge
    client = NatNetClient(
        tc.natnet_server,
        tc.natnet_command_port,
        local=tc.natnet_local,
        multicast_group=tc.natnet_multicast,
        data_port=tc.natnet_data_port,
    )
    client.start()
    out: list[Any] = []
    try:
        deadline = time.monotonic() + 5.0
        seen = 0
        while len(out) < count and time.monotonic() < deadline:
            item = client.wait_newer(seen, 0.5)
            if item is not None:
                seen = item.count
                out.append(item.frame)
    finally:
        client.stop()
    if len(out) < count // 2:
        raise CalibrationError(
            f"{what}: only {len(out)} NatNet frames in 5 s from "
            f"{tc.natnet_server}:{tc.natnet_command_port}"
        )
    return out


def calibrate_mocap(
    robot: RobotModel, cfg: Any, ask: Ask, say: Say, frames: int = 100
) -> MocapCalibration:
    """Step 5: the rigid body's offset in B and ``mocap_to_world``, from a marker on the floor
    at the start point and then the robot standing on it facing +x.

    O (S_middle,2) is one wheel radius above the floor point along the robot's z axis; the
    offset is the rigid body's position relative to O in B; ``mocap_to_world`` turns about z
    and translates so that O lands at (0, 0, r) with heading 0 (the floor at z = 0).
    """
    import numpy as np

    from services.tracker_bridge.natnet_protocol import motive_to_world_position
    from services.tracker_bridge.natnet_source import frame_to_pose
    from shared.pose import euler_from_matrix, matrix_from_quaternion, quaternion_from_euler

    tc = cfg.tracker_bridge
    ask(
        "5. Take the robot away and put one marker on the floor at the start point, where "
        "S_middle,2 (midway between the rear axles) will stand. Press Enter."
    )
    points = []
    for f in _frames(cfg, frames, "floor marker"):
        loose = [
            motive_to_world_position(p) if tc.up_axis == "y" else tuple(p) for p in f.legacy_markers
        ]
        if len(loose) != 1:
            raise CalibrationError(
                f"expected exactly one marker not on a rigid body, Motive sees {len(loose)}"
            )
        points.append(loose[0])
    floor = np.mean(np.array(points, dtype=np.float64), axis=0)
    ask(
        "   Remove the floor marker. Stand the robot with S_middle,2 over that point, facing "
        "what is to be world +x, flippers in line with the base. Press Enter."
    )
    poses = [
        p
        for p in (
            frame_to_pose(f, tc.rigid_body_id, tc.up_axis) for f in _frames(cfg, frames, "robot")
        )
        if p is not None and p.valid
    ]
    if len(poses) < frames // 2:
        raise CalibrationError(f"rigid body {tc.rigid_body_id} is not tracked (valid)")
    pos = np.mean(np.array([p.position for p in poses], dtype=np.float64), axis=0)
    rot = matrix_from_quaternion(poses[-1].orientation)
    r = robot.geometry.wheel_radius
    origin = floor + r * rot[:, 2]
    offset = rot.T @ (pos - origin)
    yaw = float(euler_from_matrix(rot)[0])
    c, s = math.cos(-yaw), math.sin(-yaw)
    t = np.array(
        [-(c * origin[0] - s * origin[1]), -(s * origin[0] + c * origin[1]), -float(floor[2])]
    )
    rq = quaternion_from_euler(-yaw, 0.0, 0.0)
    say(
        f"   floor point ({floor[0]:.3f}, {floor[1]:.3f}, {floor[2]:.3f}) m, robot yaw "
        f"{math.degrees(yaw):.1f} deg in the mocap frame; rigid body at "
        f"({offset[0]:.4f}, {offset[1]:.4f}, {offset[2]:.4f}) m in B"
    )
    return MocapCalibration(
        mocap_to_world=[float(t[0]), float(t[1]), float(t[2]), *(float(v) for v in rq)],
        rigid_body_offset=(float(offset[0]), float(offset[1]), float(offset[2])),
    )


# ---------------------------------------------------------------------------------------------
# writing the robot file


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(data: dict[str, Any], prefix: str = "") -> str:
    """A dict of scalars, lists and tables as TOML (tables after the keys, dotted names)."""
    lines = [
        f"{k} = {_toml_value(v)}"
        for k, v in data.items()
        if not isinstance(v, dict) and v is not None
    ]
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in data.items():
        if isinstance(v, dict):
            name = f"{prefix}.{k}" if prefix else k
            out += f"\n[{name}]\n" + to_toml(v, name)
    return out


def updated_robot_file(path: Path, result: Result) -> str:
    """The robot file's TOML with the measured servo values set (everything else kept)."""
    data = read_toml(path, "robot file", CalibrationFileError)
    servos = data.setdefault("servos", {})
    for name, zero in result.zero_offsets.items():
        servos.setdefault(name, {})["zero_offset"] = int(zero)
    for name, d in result.directions.items():
        servos.setdefault(name, {})["direction"] = int(d)
    if result.rigid_body_offset is not None:
        mc = data.setdefault("motion_capture", {})
        mc["rigid_body_offset"] = [round(v, 6) for v in result.rigid_body_offset]
    text = "# calibrated by flipper calibrate\n" + to_toml(data)
    robot_from_dict(tomllib.loads(text), str(path))  # what we write must load
    return text


def _stdout(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def run(args: Any, ask: Ask = input, say: Say = _stdout) -> int:
    robot_path = Path(args.robot)
    robot = load_robot(robot_path)
    try:
        result = calibrate_servos(robot, ask, say, port=args.port)
        if args.mocap:
            from shared.deployment import load_deployment

            mocap = calibrate_mocap(robot, load_deployment(args.config), ask, say)
            result.mocap_to_world = mocap.mocap_to_world
            result.rigid_body_offset = mocap.rigid_body_offset
        text = updated_robot_file(robot_path, result)
    except CalibrationError as exc:
        say(f"calibration failed, nothing written: {exc}")
        return 1
    out = Path(args.out) if args.out else robot_path
    if out.exists() and out == robot_path:
        shutil.copyfile(out, out.with_suffix(out.suffix + ".bak"))
    out.write_text(text, encoding="utf-8")
    say(f"wrote {out}")
    if result.mocap_to_world is not None:
        say(
            "set in the deployment file: [tracker_bridge] mocap_to_world = "
            + _toml_value([round(v, 6) for v in result.mocap_to_world])
        )
    return 0


def add_calibrate_command(sub: Any) -> None:
    p = sub.add_parser(
        "calibrate",
        help="guided bring-up: flipper zeros and directions, mocap",
        description="The guided bring-up of a real robot's servos and its mocap frame: step by"
        " step, each said before it is done, the operator answering at a prompt.",
    )
    p.add_argument("--robot", required=True, help="the robot file to calibrate")
    p.add_argument("--port", help="serial port (default: the robot file's)")
    p.add_argument("--out", help="where to write (default: the robot file, after a .bak copy)")
    p.add_argument("--mocap", action="store_true", help="also align the mocap frame (NatNet)")
    p.add_argument("--config", help="deployment file (the tracker bridge's natnet settings)")
    p.set_defaults(func=run)
