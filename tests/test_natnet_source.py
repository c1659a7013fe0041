"""The tracker bridge's natnet source against the NatNet emulator on loopback: decoding (3.1,
4.1, Y-up and Z-up), tracking flags, missing bodies, stale streams, reconnects, multicast, and
NatNetSource.run with a fake service context. Free ports only, bounded waits."""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from types import SimpleNamespace
from typing import Any, Literal

import pytest

from services.tracker_bridge.natnet_emulator import NatNetServer
from services.tracker_bridge.natnet_protocol import (
    NATNET_3_1,
    NATNET_4_1,
    Frame,
    RigidBody,
    Version,
)
from services.tracker_bridge.natnet_source import (
    NatNetClient,
    NatNetSource,
    ReceivedFrame,
    WorldTransform,
    frame_to_pose,
    parse_mocap_to_world,
)
from shared.deployment import DeploymentConfig
from shared.messages import Pose

MakeServer = Callable[..., NatNetServer]
MakeClient = Callable[..., NatNetClient]
WAIT = 3.0  # s, the bound of every wait (they normally end in milliseconds)
S = math.sqrt(0.5)
POSE_P = (1.25, -0.5, 0.125)  # world, m
POSE_Q = (0.1, -0.2, 0.3, math.sqrt(1 - 0.14))  # world, unit


def wait_until(cond: Callable[[], bool], timeout: float = WAIT) -> bool:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


@pytest.fixture
def servers() -> Iterator[MakeServer]:
    made: list[NatNetServer] = []

    def make(**kw: Any) -> NatNetServer:
        s = NatNetServer(**kw)
        made.append(s)
        return s

    yield make
    for s in made:
        s.stop()


@pytest.fixture
def clients() -> Iterator[MakeClient]:
    made: list[NatNetClient] = []

    def make(*args: Any, **kw: Any) -> NatNetClient:
        c = NatNetClient(*args, **kw)
        made.append(c)
        return c.start()

    yield make
    for c in made:
        c.stop()


def connected(
    servers: MakeServer,
    clients: MakeClient,
    version: Version = NATNET_4_1,
    up_axis: Literal["y", "z"] = "y",
    **client_kw: Any,
) -> tuple[NatNetServer, NatNetClient]:
    server = servers(natnet_version=version, up_axis=up_axis).start()
    client = clients("127.0.0.1", server.command_port, **client_kw)
    info = client.wait_server_info(WAIT)
    assert info is not None and info.natnet_version == version
    assert server.wait_for_client(WAIT)
    return server, client


def next_frame(client: NatNetClient) -> Frame:
    item = client.get(WAIT)
    assert item is not None, "no frame from the emulator"
    return item.frame


# ---------------------------------------------------------------------------------------------
# emulator -> client -> frame_to_pose


@pytest.mark.parametrize("up_axis", ["y", "z"])
@pytest.mark.parametrize("version", [NATNET_3_1, NATNET_4_1], ids=["3.1", "4.1"])
def test_frames_decode_to_sent_poses(
    servers: MakeServer, clients: MakeClient, version: Version, up_axis: Literal["y", "z"]
) -> None:
    server, client = connected(servers, clients, version, up_axis)
    assert client.version == version
    server.set_rigid_body(3, POSE_P, POSE_Q)
    server.set_rigid_body(4, (0.0, 0.0, 1.0), (0.0, 0.0, S, S))
    number = server.send_frame(timestamp=12.5)
    frame = next_frame(client)
    assert frame.frame_number == number
    assert frame.timestamp == 12.5
    assert [rb.id for rb in frame.rigid_bodies] == [3, 4]
    assert {ms.name for ms in frame.marker_sets} == {"RigidBody3", "RigidBody4", "all"}
    assert len(frame.labeled_markers) == 6
    assert frame.stamp_transmit >= frame.stamp_camera_mid_exposure
    raw = frame.rigid_body(3)
    assert raw is not None
    expect_raw = (1.25, 0.125, 0.5) if up_axis == "y" else POSE_P  # Motive (x, z_w, -y_w)
    assert raw.position == pytest.approx(expect_raw, abs=1e-6)
    pose = frame_to_pose(frame, 3, up_axis)
    assert pose is not None and pose.valid
    assert pose.position == pytest.approx(POSE_P, abs=1e-6)
    assert pose.orientation == pytest.approx(POSE_Q, abs=1e-6)
    assert pose.source_stamp == 12.5
    up = frame_to_pose(frame, 4, up_axis)
    assert up is not None
    assert up.position == pytest.approx((0.0, 0.0, 1.0), abs=1e-6)
    assert up.orientation == pytest.approx((0.0, 0.0, S, S), abs=1e-6)


def test_yup_frame_read_as_zup_is_wrong() -> None:
    """The up-axis setting matters: a Y-up frame read as Z-up puts the body elsewhere."""
    frame = Frame(1, rigid_bodies=(RigidBody(1, (1.0, 3.0, -2.0), (0.0, 0.0, 0.0, 1.0)),))
    yup = frame_to_pose(frame, 1, "y")
    zup = frame_to_pose(frame, 1, "z")
    assert yup is not None and zup is not None
    assert yup.position == (1.0, 2.0, 3.0)
    assert zup.position == (1.0, 3.0, -2.0)


@pytest.mark.parametrize("version", [NATNET_3_1, NATNET_4_1], ids=["3.1", "4.1"])
def test_invalid_tracking_and_missing_body(
    servers: MakeServer, clients: MakeClient, version: Version
) -> None:
    server, client = connected(servers, clients, version)
    server.set_rigid_body(3, POSE_P, POSE_Q, valid=False)
    server.send_frame()
    frame = next_frame(client)
    rb = frame.rigid_body(3)
    assert rb is not None and not rb.valid
    pose = frame_to_pose(frame, 3, "y")
    assert pose is not None and not pose.valid
    assert frame_to_pose(frame, 99, "y") is None


def test_bad_values_are_invalid() -> None:
    nan = float("nan")
    frame = Frame(
        1,
        rigid_bodies=(
            RigidBody(1, (nan, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
            RigidBody(2, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)),
            RigidBody(3, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0 + 5e-4)),
        ),
    )
    for body in (1, 2):
        pose = frame_to_pose(frame, body, "z")
        assert pose is not None and not pose.valid
        Pose(position=pose.position, orientation=pose.orientation, source_stamp=0.0)  # finite
    ok = frame_to_pose(frame, 3, "z")
    assert ok is not None and ok.valid
    assert math.fsum(c * c for c in ok.orientation) == pytest.approx(1.0, abs=1e-12)


def test_mocap_to_world() -> None:
    frame = Frame(1, rigid_bodies=(RigidBody(1, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),))
    tf = [1.0, 2.0, 3.0, 0.0, 0.0, S, S]  # mocap frame turned +90 deg about z, then moved
    pose = frame_to_pose(frame, 1, "z", tf)
    assert pose is not None
    assert pose.position == pytest.approx((1.0, 3.0, 3.0), abs=1e-12)
    assert pose.orientation == pytest.approx((0.0, 0.0, S, S), abs=1e-12)
    assert isinstance(parse_mocap_to_world(tf), WorldTransform)
    with pytest.raises(ValueError, match="unit"):
        parse_mocap_to_world([0, 0, 0, 0, 0, 0, 2])


# ---------------------------------------------------------------------------------------------
# the client's connection handling


def test_keepalive_and_callback(servers: MakeServer, clients: MakeClient) -> None:
    got: list[ReceivedFrame] = []
    event = threading.Event()

    def on_frame(item: ReceivedFrame) -> None:
        got.append(item)
        event.set()

    server, client = connected(servers, clients, keepalive_interval=0.02, on_frame=on_frame)
    assert wait_until(lambda: server.keepalives >= 2)
    server.set_rigid_body(1, (0.0, 0.0, 0.0))
    server.send_frame()
    assert event.wait(WAIT)
    assert got[0].count == 1
    latest = client.latest()
    assert latest is not None and latest.frame == got[0].frame


def test_reconnects_when_dropped(servers: MakeServer, clients: MakeClient) -> None:
    server = servers(natnet_version=NATNET_3_1).start(rate=200.0)
    server.set_rigid_body(1, (0.0, 0.0, 0.0))
    client = clients("127.0.0.1", server.command_port, reconnect_after=0.2)
    assert wait_until(lambda: client.frames > 0)
    server.forget_clients()  # Motive restarted or dropped us: frames stop
    assert wait_until(lambda: client.reconnects >= 1)
    before = client.frames
    assert wait_until(lambda: client.frames > before)
    assert server.connects >= 2


def test_request_model_def(servers: MakeServer, clients: MakeClient) -> None:
    server, client = connected(servers, clients, NATNET_4_1)
    server.set_rigid_body(5, (0.0, 0.0, 0.0))
    client.request_model_def()
    assert wait_until(lambda: client.model_def is not None)
    assert client.model_def is not None
    assert [(d.id, d.name) for d in client.model_def] == [(5, "RigidBody5")]


def test_stop_is_prompt(servers: MakeServer, clients: MakeClient) -> None:
    _server, client = connected(servers, clients)
    t0 = time.monotonic()
    client.stop()
    assert time.monotonic() - t0 < 0.5


def test_multicast(servers: MakeServer, clients: MakeClient) -> None:
    group = "239.255.42.99"
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("", 0))
    port = probe.getsockname()[1]
    probe.close()
    server = servers(natnet_version=NATNET_4_1, multicast_group=group, data_port=port).start()
    try:
        client = clients("127.0.0.1", server.command_port, multicast_group=group, data_port=port)
    except OSError as exc:  # no multicast on this host's loopback
        pytest.skip(f"multicast unavailable: {exc}")
    info = client.wait_server_info(WAIT)
    assert info is not None and info.is_multicast and info.multicast_group == group
    server.set_rigid_body(2, POSE_P, POSE_Q)

    def sent_and_received() -> bool:
        server.send_frame()
        return client.frames > 0

    assert wait_until(sent_and_received)
    pose = frame_to_pose(next_frame(client), 2, "y")
    assert pose is not None and pose.position == pytest.approx(POSE_P, abs=1e-6)


# ---------------------------------------------------------------------------------------------
# NatNetSource.run with a fake service context


class SourceRun:
    """NatNetSource.run on a thread with a fake ctx: a stop event and a collecting publish."""

    def __init__(self, port: int, **tracker: Any) -> None:
        cfg = DeploymentConfig.model_validate(
            {
                "tracker_bridge": {
                    "source": "natnet",
                    "natnet_server": "127.0.0.1",
                    "natnet_command_port": port,
                    "rigid_body_id": 3,
                    **tracker,
                }
            }
        )
        self.source = NatNetSource(cfg, reconnect_after=0.3)
        # a logger of its own: log_limited's one-per-second limit is per logger name
        self.logger = logging.getLogger(f"test.natnet.{uuid.uuid4().hex[:8]}")
        self.ctx = SimpleNamespace(stop=threading.Event(), log=self.logger, cfg=cfg)
        self.poses: list[Pose] = []
        self._cond = threading.Condition()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.error: BaseException | None = None

    def _publish(self, pose: Pose) -> None:
        with self._cond:
            self.poses.append(pose)
            self._cond.notify_all()

    def _run(self) -> None:
        try:
            self.source.run(self.ctx, self._publish)  # type: ignore[arg-type]
        except BaseException as exc:  # surfaced by the test
            self.error = exc

    def __enter__(self) -> SourceRun:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.ctx.stop.set()
        self.thread.join(timeout=WAIT)
        assert not self.thread.is_alive()
        assert self.error is None

    def wait_poses(self, n: int) -> list[Pose]:
        deadline = time.monotonic() + WAIT
        with self._cond:
            while len(self.poses) < n:
                left = deadline - time.monotonic()
                assert left > 0, f"only {len(self.poses)} of {n} poses published"
                self._cond.wait(left)
            return list(self.poses)


def has_version(run: SourceRun) -> bool:
    client = run.source.client
    return client is not None and client.version is not None


def wait_connected(server: NatNetServer) -> None:
    assert server.wait_for_client(WAIT)


@pytest.mark.parametrize("version", [NATNET_3_1, NATNET_4_1], ids=["3.1", "4.1"])
def test_source_publishes_poses(servers: MakeServer, version: Version) -> None:
    server = servers(natnet_version=version, up_axis="y").start()
    with SourceRun(server.command_port, up_axis="y") as run:
        wait_connected(server)
        assert wait_until(lambda: has_version(run))
        server.set_rigid_body(3, POSE_P, POSE_Q)
        server.set_rigid_body(8, (5.0, 5.0, 5.0))
        for k in range(3):
            server.send_frame(timestamp=100.0 + k)
        poses = run.wait_poses(3)
        assert [p.source_stamp for p in poses] == [100.0, 101.0, 102.0]
        for p in poses:
            assert p.valid and p.frame == "world"
            assert p.position == pytest.approx(POSE_P, abs=1e-6)
            assert p.orientation == pytest.approx(POSE_Q, abs=1e-6)
        server.set_rigid_body(3, POSE_P, POSE_Q, valid=False)
        server.send_frame(timestamp=103.0)
        server.remove_rigid_body(3)
        server.send_frame(timestamp=104.0)
        poses = run.wait_poses(5)
        assert (poses[3].valid, poses[3].source_stamp) == (False, 103.0)
        assert (poses[4].valid, poses[4].source_stamp) == (False, 104.0)
        assert run.source.invalid == 1 and run.source.missing == 1
        assert run.source.published == 5


def test_source_zup_with_transform(servers: MakeServer) -> None:
    server = servers(natnet_version=NATNET_4_1, up_axis="z").start()
    tf = [1.0, 2.0, 3.0, 0.0, 0.0, S, S]
    with SourceRun(server.command_port, up_axis="z", mocap_to_world=tf) as run:
        wait_connected(server)
        assert wait_until(lambda: has_version(run))
        server.set_rigid_body(3, (1.0, 0.0, 0.0))
        server.send_frame(timestamp=1.0)
        (pose,) = run.wait_poses(1)
        assert pose.position == pytest.approx((1.0, 3.0, 3.0), abs=1e-6)
        assert pose.orientation == pytest.approx((0.0, 0.0, S, S), abs=1e-6)


def test_stalled_stream_is_stale(servers: MakeServer, caplog: pytest.LogCaptureFixture) -> None:
    server = servers(natnet_version=NATNET_4_1).start()
    server.set_rigid_body(3, POSE_P, POSE_Q)
    with SourceRun(server.command_port, dropout_timeout=0.05) as run:
        caplog.set_level(logging.INFO, logger=run.logger.name)
        wait_connected(server)
        assert wait_until(lambda: has_version(run))
        server.send_frame(timestamp=1.0)
        server.send_frame(timestamp=1.01)
        run.wait_poses(2)
        # the stream stalls: stale is reported, nothing is published while it lasts
        assert wait_until(lambda: run.source.stale_episodes >= 1)
        assert run.source.stale
        n = len(run.poses)
        time.sleep(0.15)  # three dropout timeouts with no frame
        assert len(run.poses) == n
        stale_logs = [r for r in caplog.records if "stale" in r.getMessage()]
        assert stale_logs and stale_logs[0].levelno == logging.WARNING
        # frames return: published again, the episode ends
        server.send_frame(timestamp=2.0)
        poses = run.wait_poses(n + 1)
        assert poses[-1].source_stamp == 2.0
        assert wait_until(lambda: not run.source.stale)
        assert run.source.stale_episodes == 1


def test_source_stops_without_server() -> None:
    """No Motive at all: stale from the start, and the stop event still ends run promptly."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    with SourceRun(port, dropout_timeout=0.05) as run:
        assert wait_until(lambda: run.source.stale_episodes == 1)
        t0 = time.monotonic()
        run.ctx.stop.set()
        run.thread.join(WAIT)
        assert time.monotonic() - t0 < 0.5
    assert run.poses == []
