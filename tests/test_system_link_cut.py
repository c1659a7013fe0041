"""The two-host deployment with its radio link cut (issue 6), on one machine: the robot's
services in a network namespace of their own, the base station's in the host's, joined by a
veth pair (the "radio"); each side has its router, the base's router links to the robot's.

Robot (namespace): router, sim (the robot's world), tracker bridge, servo driver, follower
(``stop_on_link_loss = ["planner"]``), recorder. Base (host): router, mapper, planner, and
this test as the operator.

The link is cut mid-run (``ip link set ... down``) for a few seconds:

- the robot's own loop goes on (poses and commands at 100 Hz, in the robot's recording);
- the follower stops the run when the planner is seen gone (``link_lost``, one lease), the
  tracks at zero from then on;
- when the link returns, the operator sees the robot stopped and nothing moves until it
  executes again; then a new run succeeds across the link.

Needs root (network namespaces); the test fails, not skips, without it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from shared.client import client_session
from shared.codec import decode
from shared.demo import free_port
from shared.deployment import load_deployment
from shared.host_stalls import HostStallWatch
from shared.launcher import Launcher, LaunchSpec, ServiceSpec, resolve_command
from shared.messages import FollowerStatus, Pose, ServoCommand
from shared.recording import read_recording
from tests.system_harness import (
    COMMANDS,
    Collector,
    Output,
    latest_status,
    raise_if_host_froze,
    rerun_if_host_froze,
    run_end,
    start_run,
    wait_for,
)

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.xdist_group("realtime")]

LEASE_MS = 1000
ROBOT_IP, BASE_IP = "10.77.0.1", "10.77.0.2"  # the radio
ROBOT_MGMT, HOST_MGMT = "10.78.0.1", "10.78.0.2"  # the test's own way in, never cut


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@pytest.fixture()
def netns() -> Iterator[tuple[str, str]]:
    """A network namespace for the robot and the host side's radio veth name.

    A second veth pair carries only the test launcher's own session to the robot's router:
    with zenoh 1.10.2 a router whose *two* links die at once (the base's router and a client
    across the same cut) stops routing between its local clients until the link returns, so
    nothing but the router-to-router link may cross the radio (README)."""
    assert os.geteuid() == 0, "this test needs root (ip netns); run the suite as root"
    assert shutil.which("ip"), "this test needs iproute2 (ip); scripts/bootstrap.sh installs it"
    tag = f"{os.getpid() % 100000}"
    ns = f"flipper-robot-{tag}"
    pairs = (
        (f"fb{tag}", f"fr{tag}", BASE_IP, ROBOT_IP),
        (f"mb{tag}", f"mr{tag}", HOST_MGMT, ROBOT_MGMT),
    )
    _ip("netns", "add", ns)
    try:
        for host_if, robot_if, host_ip, robot_ip in pairs:
            _ip("link", "add", host_if, "type", "veth", "peer", "name", robot_if)
            _ip("link", "set", robot_if, "netns", ns)
            _ip("addr", "add", f"{host_ip}/24", "dev", host_if)
            _ip("link", "set", host_if, "up")
            _ip("-n", ns, "addr", "add", f"{robot_ip}/24", "dev", robot_if)
            _ip("-n", ns, "link", "set", robot_if, "up")
        _ip("-n", ns, "link", "set", "lo", "up")
        yield ns, pairs[0][0]
    finally:
        for host_if, *_ in pairs:
            subprocess.run(["ip", "link", "del", host_if], capture_output=True)
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def _env(**values: object) -> dict[str, str]:
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in values.items()}


@pytest.fixture()
def host() -> Iterator[HostStallWatch]:
    """The witness of host freezes for the test's runs."""
    with HostStallWatch() as watch:
        yield watch


@rerun_if_host_froze
def test_the_radio_link_cut_mid_run_stops_the_robot_and_nothing_moves_after(
    netns: tuple[str, str], host: HostStallWatch, tmp_path: Path
) -> None:
    ns, host_if = netns
    rport, bport = free_port(), free_port()
    robot_ep, base_ep = f"tcp/{ROBOT_IP}:{rport}", f"tcp/127.0.0.1:{bport}"
    mgmt_ep = f"tcp/{ROBOT_MGMT}:{rport}"
    common = _env(
        FLIPPER_ZENOH__LEASE_MS=LEASE_MS,
        FLIPPER_MAPPER__MAP="flat",
        FLIPPER_SIM__MAP="flat",
        FLIPPER_FOLLOWER__STOP_ON_LINK_LOSS=["planner"],
        FLIPPER_FOLLOWER__POSE_TIMEOUT=0.1,  # the 2x CI margin (the 50 ms stop: test_system_faults)
        FLIPPER_RECORDER__DIRECTORY=str(tmp_path / "robot-runs"),
        # the run's file goes on until the next run's plan: the cut and what follows it
        FLIPPER_RECORDER__TAIL=60.0,
    )
    robot_env = {
        **common,
        # the robot's services reach their router inside the namespace (the management
        # address is local there); the launcher's session, outside, over the management veth
        **_env(FLIPPER_ZENOH__CONNECT=[mgmt_ep], FLIPPER_ZENOH__ROUTER_LISTEN=[robot_ep, mgmt_ep]),
    }
    base_env = {
        **common,
        **_env(
            FLIPPER_ZENOH__CONNECT=[base_ep],
            FLIPPER_ZENOH__ROUTER_LISTEN=[base_ep],
            FLIPPER_ZENOH__ROUTER_CONNECT=[robot_ep],
        ),
    }

    def in_ns(name: str) -> ServiceSpec:
        cmd = ["ip", "netns", "exec", ns, resolve_command(COMMANDS[name])]
        return ServiceSpec(name=name, command=cmd)

    robot_spec = LaunchSpec(
        services=[
            in_ns(n)
            for n in ("router", "recorder", "sim", "tracker_bridge", "servo_driver", "follower")
        ]
    )
    base_spec = LaunchSpec(
        services=[
            ServiceSpec(name=n, command=[COMMANDS[n]]) for n in ("router", "mapper", "planner")
        ]
    )
    out = Output()
    robot = Launcher(robot_spec, None, env=robot_env, out=out)
    base = Launcher(base_spec, None, env=base_env, out=out)
    try:
        robot.start()
        base.start()
        cfg = load_deployment(None, environ={**os.environ, **base_env})
        with client_session(cfg) as session:
            k = robot.keys
            status = Collector(session, k.follower_status)
            try:
                wait_for(lambda: latest_status(status), 20, "the robot's status across the link")
                run_id = start_run(session, k, status, ahead=0.6, host=host)
                _ip("link", "set", host_if, "down")  # the radio link is cut
                t_cut = time.monotonic()
                time.sleep(4.0)
                _ip("link", "set", host_if, "up")
                t_back = time.monotonic()
                s = run_end(status, run_id, 30)
                t_seen = time.monotonic() - t_back
                assert s.state == "stopped" and s.reason and s.reason.startswith("link_lost"), s
                print(
                    f"link cut for {t_back - t_cut:.1f} s: {s.reason}; the operator saw it "
                    f"{t_seen:.1f} s after the link returned"
                )
                time.sleep(1.0)  # nothing moves until the operator executes again
                latest = latest_status(status)
                assert latest is not None and latest.run_id == run_id
                assert latest.state == "stopped", latest
                t_run2 = time.monotonic()
                run2 = start_run(session, k, status, ahead=0.2, host=host)
                end = run_end(status, run2, 60)
                if end.state != "done":
                    raise_if_host_froze(host, time.monotonic(), end)
                assert end.state == "done", end
            finally:
                status.close()
    except BaseException:
        print(out.text()[-20_000:])
        raise
    finally:
        base.stop()
        robot.stop()
    # what the robot did while the link was cut, from its own recording
    rec = read_recording(tmp_path / "robot-runs" / f"{run_id}.mcap")
    poses = rec.samples["tracker/pose"]
    cut = [(t, d) for t, d in poses if t_cut <= t <= t_back]
    rate = len(cut) / (t_back - t_cut)
    stop_t = next(
        t for t, d in rec.samples["follower/status"] if decode(d, FollowerStatus).state == "stopped"
    )
    moving = [
        t
        for t, d in rec.samples["servo/command"]
        if t > stop_t + 0.05
        and (decode(d, ServoCommand).track_left != 0 or decode(d, ServoCommand).track_right != 0)
    ]
    x_stop = decode(min(poses, key=lambda p: abs(p[0] - stop_t))[1], Pose).position[0]
    x_end = decode(poses[-1][1], Pose).position[0]
    print(
        f"robot side: {rate:.0f} poses/s during the cut; stopped {stop_t - t_cut:.2f} s after "
        f"the cut; moved {1e3 * (x_end - x_stop):.1f} mm after its stop"
    )
    if rate < 80:
        print(out.text()[-15_000:])
    assert rate >= 80, rate  # its own loop went on (a stall of 0.8 s fails this)
    assert stop_t - t_cut <= 3.0 * LEASE_MS / 1000  # seen gone within the lease (margin)
    # (run 2's first commands filed here, ahead of its plan, would be after t_run2)
    assert moving == [], [
        (f"{t - stop_t:+.3f} s from the stop", f"{t - t_run2:+.3f} s from run 2's execute")
        for t in moving[:3]
    ]
    assert abs(x_end - x_stop) < 0.01
