"""The tracker bridge's ``natnet`` source: Motive's NatNet stream -> ``tracker/pose``.

- :class:`NatNetClient` speaks NatNet over UDP (codec: ``natnet_protocol``).

  - **Unicast** (``natnet_multicast`` unset): one socket bound to ``natnet_local:0`` sends
    ``NAT_CONNECT`` to ``natnet_server:natnet_command_port``. Motive answers
    ``NAT_SERVERINFO``, which gives the NatNet version that the frames are decoded with, and
    then sends every ``NAT_FRAMEOFDATA`` to the address that connected, which is this same
    socket. That is how the SDK's ``NatNetClient.py`` receives unicast frames: on its command
    socket. ``natnet_data_port`` is not used. A ``NAT_KEEPALIVE`` goes out every
    ``keepalive_interval`` s (0.5) so Motive keeps the client.
  - **Multicast** (``natnet_multicast`` = the group, e.g. 239.255.42.99): a second socket
    bound to ``natnet_data_port`` joins the group on the ``natnet_local`` interface. The
    command socket still sends ``NAT_CONNECT`` to learn the version.
  - One receive thread waits on the sockets with ``select`` (``poll`` = 50 ms), so
    :meth:`NatNetClient.stop` returns within about 50 ms. Decoded frames go into a bounded
    FIFO (:meth:`NatNetClient.get`; when it is full the oldest frame is dropped and counted),
    into :meth:`NatNetClient.latest`, and to an optional callback.
  - **Reconnect**: when no frame has come for ``reconnect_after`` s (1.0), and no
    ``NAT_CONNECT`` was sent in that time either, ``NAT_CONNECT`` is sent again. This covers
    Motive being restarted, Motive dropping the client, and a first connect that was lost.
    Frames that come before any ``NAT_SERVERINFO`` (the version is unknown) are counted and
    dropped.

- :func:`frame_to_pose` (pure) turns a frame into the world pose of one rigid body. For
  ``up_axis="y"`` (Motive's default) it applies Motive's Y-up -> world Z-up conversion
  (x, -z, y) with the orientation conjugated (``natnet_protocol``, "Motive's axes"). It then
  applies the optional ``mocap_to_world`` ``[x, y, z, qx, qy, qz, qw]``, the world pose of the
  (Z-up) mocap frame: ``p_w = R p + t``, ``q_w = q_t * q``. The result keeps the rigid body's
  tracking-valid bit. A non-finite value, or a quaternion whose norm is off 1 by more than
  1e-3, also gives ``valid=False``, with finite placeholders.
  No body-frame correction is applied (unlike the replayed bags): define the rigid body in
  Motive with its axes along the robot's (x forward, z up in the world).

- :class:`NatNetSource` is the :class:`~services.tracker_bridge.main.PoseSource`. It
  publishes one :class:`~shared.messages.Pose` per frame received. ``source_stamp`` is the
  frame's own timestamp (Motive's clock, s). ``valid`` is false when the body's tracking bit is
  0 or the body is missing from the frame; both are logged, rate-limited. A **stale stream**
  (no frame for ``dropout_timeout``) is logged with ``log_limited`` and counted
  (:attr:`NatNetSource.stale_episodes`). While it lasts **nothing is published**: a consumer
  (the follower's ``pose_timeout``) times out on its own, just as it would if the bridge died,
  rather than trusting a repeated stale pose.
"""

from __future__ import annotations

import collections
import logging
import math
import select
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

from services.tracker_bridge.natnet_protocol import (
    NAT_DISCONNECT,
    NAT_FRAMEOFDATA,
    NAT_MODELDEF,
    NAT_SERVERINFO,
    NATNET_4_1,
    Frame,
    NatNetError,
    Quat,
    RigidBodyDescription,
    ServerInfo,
    Vec3,
    Version,
    decode_frame,
    decode_model_def,
    decode_packet,
    decode_server_info,
    encode_connect,
    encode_keepalive,
    encode_packet,
    encode_request_model_def,
    frame_layout,
    motive_to_world_position,
    motive_to_world_quaternion,
)
from shared.deployment import DeploymentConfig
from shared.messages import Pose
from shared.service import ServiceContext, log_limited

__all__ = [
    "NatNetClient",
    "NatNetSource",
    "ReceivedFrame",
    "TrackedPose",
    "WorldTransform",
    "frame_to_pose",
    "parse_mocap_to_world",
]

log = logging.getLogger("flipper.tracker_bridge.natnet")

NAT_DISCONNECT_PACKET = encode_packet(NAT_DISCONNECT)  # sent on stop (best effort)
QUATERNION_TOLERANCE = 1e-3  # relative norm error accepted before a pose is invalid
_IDENTITY: Quat = (0.0, 0.0, 0.0, 1.0)
_ORIGIN: Vec3 = (0.0, 0.0, 0.0)


# ---------------------------------------------------------------------------------------------
# pure conversion


class WorldTransform(NamedTuple):
    """The world pose of the (Z-up) mocap frame: translation (m) and unit rotation (x, y, z, w)."""

    translation: Vec3
    rotation: Quat


class TrackedPose(NamedTuple):
    """A rigid body's world pose from one frame (the fields of :class:`~shared.messages.Pose`)."""

    position: Vec3
    orientation: Quat
    source_stamp: float  # s, Motive's frame timestamp
    valid: bool


def parse_mocap_to_world(values: Sequence[float]) -> WorldTransform:
    """``[x, y, z, qx, qy, qz, qw]`` -> :class:`WorldTransform` (quaternion normalised).

    Raises ValueError unless 7 finite numbers with a quaternion norm within 1e-3 of 1.
    """
    v = [float(x) for x in values]
    if len(v) != 7 or not all(math.isfinite(x) for x in v):
        raise ValueError(f"mocap_to_world is 7 finite numbers [x, y, z, qx, qy, qz, qw], got {v}")
    q = _normalised((v[3], v[4], v[5], v[6]))
    if q is None:
        raise ValueError(f"mocap_to_world quaternion {v[3:]} is not a unit quaternion")
    return WorldTransform((v[0], v[1], v[2]), q)


def _normalised(q: Sequence[float]) -> Quat | None:
    n = math.sqrt(sum(c * c for c in q))
    if not math.isfinite(n) or abs(n - 1.0) > QUATERNION_TOLERANCE:
        return None
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _multiply(a: Quat, b: Quat) -> Quat:
    """Hamilton product a * b, (x, y, z, w)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def _rotate(q: Quat, p: Vec3) -> Vec3:
    """Rotate p by the unit quaternion q."""
    x, y, z, w = q
    px, py, pz = p
    # t = 2 q_v x p ; p' = p + w t + q_v x t
    tx = 2.0 * (y * pz - z * py)
    ty = 2.0 * (z * px - x * pz)
    tz = 2.0 * (x * py - y * px)
    return (
        px + w * tx + (y * tz - z * ty),
        py + w * ty + (z * tx - x * tz),
        pz + w * tz + (x * ty - y * tx),
    )


def frame_to_pose(
    frame: Frame,
    rigid_body_id: int,
    up_axis: Literal["y", "z"] = "y",
    transform: WorldTransform | Sequence[float] | None = None,
) -> TrackedPose | None:
    """The world pose of rigid body ``rigid_body_id`` in ``frame``, or None if it is absent.

    ``up_axis`` is Motive's streaming up axis ("y": converted, see the module docstring;
    "z": as streamed). ``transform`` is ``mocap_to_world`` (a :class:`WorldTransform` or the 7
    numbers), applied after the up-axis conversion.
    """
    rb = frame.rigid_body(rigid_body_id)
    if rb is None:
        return None
    if up_axis == "y":
        p = motive_to_world_position(rb.position)
        q_raw = motive_to_world_quaternion(rb.orientation)
    elif up_axis == "z":
        p = rb.position
        q_raw = rb.orientation
    else:
        raise ValueError(f"up_axis is 'y' or 'z', got {up_axis!r}")
    valid = rb.valid
    if not all(math.isfinite(c) for c in p):
        p, valid = _ORIGIN, False
    q = _normalised(q_raw)
    if q is None:
        q, valid = _IDENTITY, False
    if transform is not None:
        tf = transform if isinstance(transform, WorldTransform) else parse_mocap_to_world(transform)
        r = _rotate(tf.rotation, p)
        t = tf.translation
        p = (r[0] + t[0], r[1] + t[1], r[2] + t[2])
        q = _multiply(tf.rotation, q)
    stamp = frame.timestamp
    if not math.isfinite(stamp):
        stamp, valid = 0.0, False
    return TrackedPose(p, q, stamp, valid)


# ---------------------------------------------------------------------------------------------
# the UDP client


@dataclass(frozen=True, slots=True)
class ReceivedFrame:
    """A decoded frame, when it arrived (this host's monotonic clock, s) and its count."""

    frame: Frame
    t: float
    count: int


class NatNetClient:
    """A NatNet client: unicast or multicast, one receive thread; see the module docstring.

    ``version`` forces the NatNet version (frames are then decoded before any
    NAT_SERVERINFO); normally it comes from the server. ``request_version`` is the bitstream
    version asked for in NAT_CONNECT.
    """

    def __init__(
        self,
        server: str,
        command_port: int = 1510,
        *,
        local: str = "127.0.0.1",
        multicast_group: str | None = None,
        data_port: int = 1511,
        version: Sequence[int] | None = None,
        request_version: Sequence[int] = NATNET_4_1,
        reconnect_after: float = 1.0,
        keepalive_interval: float = 0.5,
        poll: float = 0.05,
        queue_size: int = 256,
        on_frame: Callable[[ReceivedFrame], None] | None = None,
        logger: logging.Logger | None = None,
    ) -> None:
        self.server = (server, int(command_port))
        self.local = local
        self.multicast_group = multicast_group
        self._data_port = int(data_port)
        self._forced = Version(*(int(v) for v in version)) if version is not None else None
        if self._forced is not None:
            frame_layout(self._forced)
        self.request_version = Version(*(int(v) for v in request_version))
        self.reconnect_after = reconnect_after
        self.keepalive_interval = keepalive_interval
        self.poll = poll
        self.on_frame = on_frame
        self.log = logger or log
        self._cond = threading.Condition()
        self._queue: collections.deque[ReceivedFrame] = collections.deque(maxlen=queue_size)
        self._latest: ReceivedFrame | None = None
        self._info: ServerInfo | None = None
        self._version: Version | None = self._forced
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._last_frame_t = -math.inf
        self._last_connect_t = -math.inf
        self._last_keepalive_t = -math.inf
        self.model_def: tuple[RigidBodyDescription, ...] | None = None
        # counters (read them from any thread; written by the receive thread)
        self.frames = 0
        self.dropped = 0  # queue overflow
        self.decode_errors = 0
        self.frames_without_version = 0
        self.connects_sent = 0
        self.reconnects = 0

    # ---- lifetime

    def start(self) -> NatNetClient:
        """Open the sockets, start the receive thread, send NAT_CONNECT."""
        if self._thread is not None:
            raise RuntimeError("NatNetClient already started")
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            cmd.bind((self.local, 0))
            cmd.setblocking(False)
            if self.multicast_group is not None:
                self._data = self._multicast_socket(self.multicast_group)
        except OSError:
            cmd.close()
            raise
        self._cmd = cmd
        self._thread = threading.Thread(target=self._loop, name="natnet-client", daemon=True)
        self._send_connect(time.monotonic())
        self._thread.start()
        return self

    def _multicast_socket(self, group: str) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            s.bind(("", self._data_port))
            s.setsockopt(
                socket.IPPROTO_IP,
                socket.IP_ADD_MEMBERSHIP,
                socket.inet_aton(group) + socket.inet_aton(self.local),
            )
            s.setblocking(False)
        except OSError:
            s.close()
            raise
        return s

    def stop(self) -> None:
        """Stop the thread (within about ``poll`` s), say NAT_DISCONNECT, close the sockets."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._cmd is not None:
            if self.multicast_group is None:
                self._send(NAT_DISCONNECT_PACKET)
            self._cmd.close()
        if self._data is not None:
            self._data.close()

    def __enter__(self) -> NatNetClient:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- what was received

    @property
    def command_address(self) -> tuple[str, int]:
        """The local address of the command socket (where unicast frames arrive)."""
        if self._cmd is None:
            raise RuntimeError("NatNetClient not started")
        host, port = self._cmd.getsockname()[:2]
        return (str(host), int(port))

    @property
    def data_port(self) -> int:
        """The multicast data port actually bound (unicast: the configured one, unused)."""
        if self._data is not None:
            return int(self._data.getsockname()[1])
        return self._data_port

    @property
    def server_info(self) -> ServerInfo | None:
        with self._cond:
            return self._info

    @property
    def version(self) -> Version | None:
        """The NatNet version frames are decoded with (None until NAT_SERVERINFO)."""
        with self._cond:
            return self._version

    def wait_server_info(self, timeout: float) -> ServerInfo | None:
        """NAT_SERVERINFO, once received (within ``timeout`` s), else None."""
        with self._cond:
            self._cond.wait_for(lambda: self._info is not None, timeout)
            return self._info

    def latest(self) -> ReceivedFrame | None:
        """The last decoded frame (not removed from the FIFO)."""
        with self._cond:
            return self._latest

    def get(self, timeout: float) -> ReceivedFrame | None:
        """The oldest queued frame, waiting up to ``timeout`` s; None if none came."""
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._queue), timeout):
                return None
            return self._queue.popleft()

    def wait_newer(self, count: int, timeout: float) -> ReceivedFrame | None:
        """The latest frame if its count exceeds ``count`` within ``timeout`` s, else None."""

        def newer() -> bool:
            return self._latest is not None and self._latest.count > count

        with self._cond:
            return self._latest if self._cond.wait_for(newer, timeout) else None

    def request_model_def(self) -> None:
        """Ask for the model definitions; the answer lands in :attr:`model_def`."""
        self._send(encode_request_model_def())

    # ---- the receive thread

    def _send(self, packet: bytes) -> None:
        if self._cmd is None:
            return
        try:
            self._cmd.sendto(packet, self.server)
        except OSError as exc:
            log_limited(self.log, "natnet-send", logging.WARNING, "NatNet send failed: %s", exc)

    def _send_connect(self, now: float) -> None:
        self._last_connect_t = now
        self.connects_sent += 1
        self._send(encode_connect(self.request_version))

    def _housekeeping(self, now: float) -> None:
        if now - max(self._last_frame_t, self._last_connect_t) >= self.reconnect_after:
            self.reconnects += 1
            log_limited(
                self.log,
                "natnet-reconnect",
                logging.INFO,
                "no NatNet frame for %.1f s: re-sending NAT_CONNECT to %s:%d",
                self.reconnect_after,
                *self.server,
            )
            self._send_connect(now)
        if (
            self.multicast_group is None
            and self._info is not None
            and now - self._last_keepalive_t >= self.keepalive_interval
        ):
            self._last_keepalive_t = now
            self._send(encode_keepalive())

    def _loop(self) -> None:
        socks = [s for s in (self._cmd, self._data) if s is not None]
        while not self._stop.is_set():
            self._housekeeping(time.monotonic())
            try:
                ready, _, _ = select.select(socks, [], [], self.poll)
            except (OSError, ValueError) as exc:
                if not self._stop.is_set():
                    self.log.error("NatNet receive stopped: %s", exc)
                return
            for s in ready:
                self._drain(s)

    def _drain(self, s: socket.socket) -> None:
        for _ in range(1000):  # bounded, so housekeeping and stop still run under a flood
            try:
                data, _addr = s.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if not self._stop.is_set():
                    log_limited(self.log, "natnet-recv", logging.WARNING, "recv: %s", exc)
                return
            self._handle(data, time.monotonic())

    def _handle(self, data: bytes, t: float) -> None:
        try:
            message_id, _ = decode_packet(data)
            if message_id == NAT_FRAMEOFDATA:
                version = self._version
                if version is None:
                    self.frames_without_version += 1
                    return
                self._push(decode_frame(data, version), t)
            elif message_id == NAT_SERVERINFO:
                self._on_server_info(decode_server_info(data))
            elif message_id == NAT_MODELDEF and self._version is not None:
                self.model_def = decode_model_def(data, self._version)
        except NatNetError as exc:
            self.decode_errors += 1
            log_limited(self.log, "natnet-bad", logging.WARNING, "NatNet packet ignored: %s", exc)

    def _on_server_info(self, info: ServerInfo) -> None:
        version = self._forced or info.natnet_version
        try:
            frame_layout(version)
        except NatNetError as exc:
            log_limited(self.log, "natnet-version", logging.ERROR, "%s (%s)", exc, info.app_name)
            return
        with self._cond:
            changed = self._info is None or self._version != version
            self._info = info
            self._version = version
            self._cond.notify_all()
        if changed:
            self.log.info(
                "NatNet server %s %s, NatNet %s (%s)",
                info.app_name,
                info.server_version,
                version,
                f"multicast {info.multicast_group}:{info.data_port}"
                if info.is_multicast
                else "unicast",
            )

    def _push(self, frame: Frame, t: float) -> None:
        with self._cond:
            self.frames += 1
            self._last_frame_t = t
            if len(self._queue) == self._queue.maxlen:
                self.dropped += 1
            item = ReceivedFrame(frame, t, self.frames)
            self._queue.append(item)
            self._latest = item
            self._cond.notify_all()
        if self.on_frame is not None:
            try:
                self.on_frame(item)
            except Exception:
                self.log.exception("NatNet frame callback failed")


# ---------------------------------------------------------------------------------------------
# the PoseSource


class NatNetSource:
    """``[tracker_bridge] source = "natnet"``: one ``Pose`` per NatNet frame.

    Counters, for tests and logs: ``published``, ``invalid`` (tracking bit 0 or a bad value),
    ``missing`` (the body is not in the frame), ``stale_episodes`` (times the stream went
    silent for ``dropout_timeout``); ``stale`` is true while it is.
    """

    def __init__(
        self,
        cfg: DeploymentConfig,
        *,
        reconnect_after: float = 1.0,
        keepalive_interval: float = 0.5,
    ) -> None:
        tc = cfg.tracker_bridge
        self.cfg = tc
        self.rigid_body_id = tc.rigid_body_id
        self.up_axis: Literal["y", "z"] = tc.up_axis
        self.dropout_timeout = tc.dropout_timeout
        self.transform = (
            parse_mocap_to_world(tc.mocap_to_world) if tc.mocap_to_world is not None else None
        )
        self.reconnect_after = reconnect_after
        self.keepalive_interval = keepalive_interval
        self.client: NatNetClient | None = None
        self.published = 0
        self.invalid = 0
        self.missing = 0
        self.stale_episodes = 0
        self.stale = False

    def make_client(self, logger: logging.Logger) -> NatNetClient:
        tc = self.cfg
        return NatNetClient(
            tc.natnet_server,
            tc.natnet_command_port,
            local=tc.natnet_local,
            multicast_group=tc.natnet_multicast,
            data_port=tc.natnet_data_port,
            reconnect_after=self.reconnect_after,
            keepalive_interval=self.keepalive_interval,
            logger=logger,
        )

    def pose_of(self, frame: Frame, logger: logging.Logger) -> Pose:
        """The ``Pose`` message of a frame (valid=False when the body is missing/untracked)."""
        tracked = frame_to_pose(frame, self.rigid_body_id, self.up_axis, self.transform)
        if tracked is None:
            self.missing += 1
            log_limited(
                logger,
                "natnet-missing",
                logging.WARNING,
                "rigid body %d is not in NatNet frame %d (streamed ids: %s)",
                self.rigid_body_id,
                frame.frame_number,
                [rb.id for rb in frame.rigid_bodies],
            )
            stamp = frame.timestamp if math.isfinite(frame.timestamp) else 0.0
            return Pose(position=_ORIGIN, orientation=_IDENTITY, source_stamp=stamp, valid=False)
        if not tracked.valid:
            self.invalid += 1
            log_limited(
                logger,
                "natnet-invalid",
                logging.WARNING,
                "rigid body %d not tracked in NatNet frame %d",
                self.rigid_body_id,
                frame.frame_number,
            )
        return Pose(
            position=tracked.position,
            orientation=tracked.orientation,
            source_stamp=tracked.source_stamp,
            valid=tracked.valid,
        )

    def run(self, ctx: ServiceContext, publish: Callable[[Pose], None]) -> None:
        client = self.make_client(ctx.log)
        self.client = client
        client.start()
        tc = self.cfg
        where = f"{tc.natnet_server}:{tc.natnet_command_port}"
        mode = (
            f"multicast {tc.natnet_multicast}:{tc.natnet_data_port}"
            if tc.natnet_multicast
            else "unicast"
        )
        ctx.log.info(
            "NatNet source: %s (%s), rigid body %d, Motive %s-up",
            where,
            mode,
            self.rigid_body_id,
            self.up_axis.upper(),
        )
        t_start = time.monotonic()
        last_t: float | None = None  # receive time of the last frame
        try:
            while not ctx.stop.is_set():
                item = client.get(self.dropout_timeout)
                if item is None:
                    since = last_t if last_t is not None else t_start
                    self._on_silence(ctx.log, time.monotonic() - since, last_t, where)
                    continue
                if self.stale:
                    self.stale = False
                    log_limited(
                        ctx.log,
                        "natnet-back",
                        logging.INFO,
                        "NatNet stream back after %.0f ms",
                        1e3 * (item.t - (last_t if last_t is not None else t_start)),
                    )
                last_t = item.t
                publish(self.pose_of(item.frame, ctx.log))
                self.published += 1
        finally:
            client.stop()

    def _on_silence(
        self, logger: logging.Logger, gap: float, last_t: float | None, where: str
    ) -> None:
        if gap < self.dropout_timeout:
            return
        if not self.stale:
            self.stale = True
            self.stale_episodes += 1
        if last_t is None:
            log_limited(
                logger,
                "natnet-stale",
                logging.WARNING,
                "stale: no NatNet frame yet from %s after %.1f s (is Motive streaming, with "
                "matching unicast/multicast and interface?)",
                where,
                gap,
            )
        else:
            log_limited(
                logger,
                "natnet-stale",
                logging.WARNING,
                "stale: no NatNet frame for %.0f ms; publishing nothing until frames return",
                1e3 * gap,
            )
