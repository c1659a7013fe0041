"""The main job's closed loop in the simulated world, end to end over Zenoh.

``run_demo`` starts every service as its own process, plans through the planner service,
hands the plan to the follower and records the streams; the summary it returns is what the
report's summary.json holds.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from shared.demo import run_demo_retrying

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.xdist_group("realtime")]

RATE = 100.0
# The follower's pose timeout with the 2x CI margin: this VM freezes every process for
# 25-100 ms every two minutes, and a crossing takes about a minute (the 50 ms stop itself is
# asserted in test_system_faults); a freeze longer than that, seen by the witness, reruns
POSE_TIMEOUT_WITH_MARGIN = {"FLIPPER_FOLLOWER__POSE_TIMEOUT": "0.1"}


@pytest.mark.parametrize(
    "scenario, wire",
    [("step:angle=20", False), ("ramp:angle=10", False), ("step:angle=20", True)],
    ids=["step20", "ramp10", "step20-wire"],
)
def test_crosses_in_closed_loop(scenario: str, wire: bool, tmp_path: Path) -> None:
    """wire: the world's servos are an emulated Dynamixel bus on a pty and its mocap a NatNet
    server; the production servo driver (dynamixel-sdk) and tracker bridge (natnet) drive it."""
    summary = run_demo_retrying(
        scenario,
        tmp_path,
        host_stall_retries=2,
        live=False,
        wire=wire,
        extra_env=POSE_TIMEOUT_WITH_MARGIN,
    )
    for earlier in summary.get("earlier_attempts", []):
        # a host freeze (a CPU ran none of its processes, seen by independent witnesses) stopped an
        # earlier attempt on a timeout, as it must; that attempt's report is kept
        assert (tmp_path / earlier["report"] / "summary.json").exists()
        assert earlier["host_stalls"] and earlier["stop_reasons"], earlier
        warnings.warn(
            f"{scenario}: an attempt was stopped by a host freeze: {earlier}", stacklevel=1
        )
    assert summary["wire"] is wire
    assert summary["final_state"] == "done", summary["stop_reasons"]
    assert summary["stop_reasons"] == []
    # past the obstacle: its far side is at most 0.54 + 0.6 * (cos 20 + sin 20) < 1.31 m ahead
    assert summary["final_s"] >= 1.45, summary["final_s"]
    assert summary["max_lateral_error"] <= 0.03, summary["max_lateral_error"]
    assert summary["final_position_error"] <= 0.03
    # one servo command per pose: at the pose rate, 100 Hz +- 5 %
    assert abs(summary["command_rate_hz"] - RATE) <= 0.05 * RATE, summary["command_rate_hz"]
    assert abs(summary["pose_rate_hz"] - RATE) <= 0.05 * RATE, summary["pose_rate_hz"]
    assert summary["success"], summary["checks"]
    assert summary["services_died"] == []
    if wire:
        logs = tmp_path / "logs"
        assert "emulated Dynamixel bus" in (logs / "sim.log").read_text()
        assert "NatNet source" in (logs / "tracker_bridge.log").read_text()
        assert "flipper.servo_driver.dynamixel" in (logs / "servo_driver.log").read_text()
    for name in ("position", "orientation", "flippers", "tracks", "plan"):
        assert (tmp_path / f"{name}.png").stat().st_size > 10_000, name
