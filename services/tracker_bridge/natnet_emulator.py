"""A Motive stand-in on loopback: a NatNet server for the tests and the simulated world.

:class:`NatNetServer` plays Motive's side of NatNet, with packets from
:mod:`services.tracker_bridge.natnet_protocol`:

- **Command socket** (UDP, ``host:command_port``; port 0 picks a free one, see
  :attr:`NatNetServer.command_port`). It answers ``NAT_CONNECT`` with ``NAT_SERVERINFO``
  carrying the configured NatNet version (3.1 or 4.1; any 3.0 to 4.x the codec encodes) and
  registers the sender as a unicast client. ``NAT_KEEPALIVE`` refreshes a known client.
  ``NAT_REQUEST_MODELDEF`` is answered with the rigid bodies' descriptions,
  ``NAT_REQUEST_FRAMEOFDATA`` with the current frame, ``NAT_DISCONNECT`` forgets the client,
  and anything else gets ``NAT_UNRECOGNIZED_REQUEST``.
- **Unicast data**, as Motive does it. A frame goes to the address (IP and port) that sent
  ``NAT_CONNECT``, that is the client's *command* socket, and it is sent from the server's
  command socket. The NatNet SDK's ``NatNetClient.py`` shows the same thing: in unicast its
  command thread receives and decodes ``NAT_FRAMEOFDATA``, and its data socket, bound to an
  ephemeral port it never tells the server, is only used for multicast. With
  ``client_timeout`` set, a client that sent neither a connect nor a keepalive for that long
  is dropped, as Motive drops silent unicast clients.
- **Multicast data** (optional, ``multicast_group``). Frames go to ``multicast_group:data_port``
  instead, on the ``host`` interface with loopback enabled.

Poses are given in the Z-up world (METHOD section 1). With ``up_axis="y"`` (Motive's default)
they are sent as Motive would send them, x_m = x_w, y_m = z_w, z_m = -y_w, and the
orientation is conjugated the same way (``natnet_protocol``, "Motive's axes"). With
``up_axis="z"`` they are sent unchanged.

Frames are sent on demand (:meth:`NatNetServer.send_frame`) or at a rate
(``start(rate=120)``, which :meth:`NatNetServer.pause` and :meth:`NatNetServer.resume`
control). Each frame carries the rigid bodies and, with ``markers=True``, a realistic set of
extras: a marker set per body plus Motive's ``all`` set, and labeled markers. The frame's
``timestamp`` is seconds since :meth:`NatNetServer.start` unless one is given, and the camera
timestamps are ticks of a 10 MHz clock. The simulated world uses it like this::

    server = NatNetServer(natnet_version=NATNET_4_1, up_axis="y", command_port=1510).start()
    ...  # per mocap frame:
    server.send_pose(rigid_body_id, pose.position, pose.orientation, pose.valid,
                     timestamp=pose.source_stamp)
    ...
    server.stop()
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

from services.tracker_bridge.natnet_protocol import (
    NAT_CONNECT,
    NAT_DISCONNECT,
    NAT_KEEPALIVE,
    NAT_REQUEST_FRAMEOFDATA,
    NAT_REQUEST_MODELDEF,
    NATNET_4_1,
    Frame,
    LabeledMarker,
    MarkerSet,
    NatNetError,
    RigidBody,
    RigidBodyDescription,
    ServerInfo,
    Version,
    decode_connect,
    decode_packet,
    encode_frame,
    encode_model_def,
    encode_server_info,
    encode_unrecognized_request,
    frame_layout,
    world_to_motive_position,
    world_to_motive_quaternion,
)
from shared.service import log_limited

__all__ = ["CLOCK_FREQUENCY", "NatNetServer"]

log = logging.getLogger("flipper.tracker_bridge.natnet_emulator")

CLOCK_FREQUENCY = 10_000_000  # ticks/s of the camera timestamps (Windows' QPC rate)
_MARKER_OFFSETS = ((0.05, 0.0, 0.0), (-0.05, 0.0, 0.02), (0.0, 0.04, 0.01))  # m, Motive axes
Address = tuple[str, int]


@dataclass
class _Body:
    position: tuple[float, float, float]  # world, m
    quaternion: tuple[float, float, float, float]  # world, (x, y, z, w)
    valid: bool
    mean_error: float


class NatNetServer:
    """A NatNet server (Motive stand-in) on ``host``; see the module docstring."""

    def __init__(
        self,
        *,
        natnet_version: Sequence[int] = NATNET_4_1,
        up_axis: Literal["y", "z"] = "y",
        host: str = "127.0.0.1",
        command_port: int = 0,
        multicast_group: str | None = None,
        data_port: int = 1511,
        app_name: str = "Motive",
        server_version: Sequence[int] = (3, 1, 0, 0),
        client_timeout: float | None = None,
        markers: bool = True,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.version = Version(*(int(v) for v in natnet_version))
        frame_layout(self.version)  # unsupported versions fail here
        if up_axis not in ("y", "z"):
            raise ValueError(f"up_axis is 'y' or 'z', got {up_axis!r}")
        self.up_axis = up_axis
        self.host = host
        self.multicast_group = multicast_group
        self.data_port = data_port
        self.app_name = app_name
        self.server_version = Version(*(int(v) for v in server_version))
        self.client_timeout = client_timeout
        self.markers = markers
        self._loose: list[tuple[float, float, float]] = []
        self._clock = clock
        self._t0 = clock()
        self._lock = threading.Lock()
        self._bodies: dict[int, _Body] = {}
        self._clients: dict[Address, float] = {}  # address -> last seen (clock)
        self._clients_cond = threading.Condition(self._lock)
        self._frame_number = 0
        self._stop = threading.Event()
        self._running = threading.Event()
        self._running.set()
        self._threads: list[threading.Thread] = []
        self.connects = 0
        self.keepalives = 0
        self.model_def_requests = 0
        self.frames_sent = 0
        self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._cmd.bind((host, command_port))
        self._cmd.setblocking(False)
        self._mc: socket.socket | None = None
        if multicast_group is not None:
            self._mc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._mc.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(host))
            self._mc.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            self._mc.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)

    # ---- properties

    @property
    def command_port(self) -> int:
        """The bound command port (the one to give clients)."""
        return int(self._cmd.getsockname()[1])

    @property
    def clients(self) -> list[Address]:
        """The unicast clients frames are sent to."""
        with self._lock:
            return list(self._clients)

    def server_info(self) -> ServerInfo:
        """The NAT_SERVERINFO this server answers."""
        return ServerInfo(
            app_name=self.app_name,
            server_version=self.server_version,
            natnet_version=self.version,
            clock_frequency=CLOCK_FREQUENCY,
            data_port=self.data_port if self.multicast_group else 0,
            is_multicast=self.multicast_group is not None,
            multicast_group=self.multicast_group or "0.0.0.0",
        )

    # ---- lifetime

    def start(self, rate: float | None = None) -> NatNetServer:
        """Serve commands on a thread and, with ``rate`` (Hz), send frames at that rate."""
        if self._threads:
            raise RuntimeError("NatNetServer already started")
        self._t0 = self._clock()
        self._threads.append(
            threading.Thread(target=self._serve_commands, name="natnet-emu-cmd", daemon=True)
        )
        if rate is not None:
            if not rate > 0:
                raise ValueError(f"rate must be > 0 Hz, got {rate}")
            self._threads.append(
                threading.Thread(
                    target=self._send_at, args=(rate,), name="natnet-emu-data", daemon=True
                )
            )
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        """Stop the threads and close the sockets (idempotent)."""
        self._stop.set()
        self._running.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._cmd.close()
        if self._mc is not None:
            self._mc.close()

    def __enter__(self) -> NatNetServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def pause(self) -> None:
        """Stop the rate thread's frames (a stalled stream) until :meth:`resume`."""
        self._running.clear()

    def resume(self) -> None:
        self._running.set()

    def forget_clients(self) -> None:
        """Drop every unicast client (they get frames again after a new NAT_CONNECT)."""
        with self._lock:
            self._clients.clear()

    def wait_for_client(self, timeout: float) -> bool:
        """True once a unicast client is registered (within ``timeout`` s)."""
        deadline = time.monotonic() + timeout
        with self._clients_cond:
            while not self._clients:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._clients_cond.wait(left)
            return True

    # ---- poses and frames

    def set_rigid_body(
        self,
        body_id: int,
        position: Sequence[float],
        quaternion: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
        valid: bool = True,
        mean_error: float = 0.0,
    ) -> None:
        """The body's world pose (Z-up, m, (x, y, z, w)) and tracking flag for next frames."""
        p = tuple(float(v) for v in position)
        q = tuple(float(v) for v in quaternion)
        if len(p) != 3 or len(q) != 4:
            raise ValueError("position has 3 entries, quaternion 4 (x, y, z, w)")
        with self._lock:
            self._bodies[int(body_id)] = _Body(
                (p[0], p[1], p[2]), (q[0], q[1], q[2], q[3]), bool(valid), float(mean_error)
            )

    def remove_rigid_body(self, body_id: int) -> None:
        """Leave the body out of the next frames (as Motive does for a disabled body)."""
        with self._lock:
            self._bodies.pop(int(body_id), None)

    def set_loose_markers(self, positions: Sequence[Sequence[float]]) -> None:
        """Unlabeled markers (world frame, m) that belong to no rigid body, e.g. a calibration
        marker on the floor; sent as legacy ("other") markers, in Motive's axes."""
        pts = [tuple(float(v) for v in p) for p in positions]
        with self._lock:
            self._loose = [(p[0], p[1], p[2]) for p in pts]

    def build_frame(self, timestamp: float | None = None) -> Frame:
        """The next frame (advances the frame number), in Motive's axes."""
        now = self._clock() - self._t0
        ticks = max(0, int(now * CLOCK_FREQUENCY))
        with self._lock:
            self._frame_number += 1
            number = self._frame_number
            bodies = sorted(self._bodies.items())
            loose = list(self._loose)
        if self.up_axis == "y":
            loose = [world_to_motive_position(p) for p in loose]
        rigid_bodies: list[RigidBody] = []
        marker_sets: list[MarkerSet] = []
        labeled: list[LabeledMarker] = []
        all_markers: list[tuple[float, float, float]] = []
        for body_id, b in bodies:
            p, q = b.position, b.quaternion
            if self.up_axis == "y":
                p, q = world_to_motive_position(p), world_to_motive_quaternion(q)
            rigid_bodies.append(RigidBody(body_id, p, q, b.mean_error, 1 if b.valid else 0))
            if self.markers:
                pts = tuple((p[0] + dx, p[1] + dy, p[2] + dz) for dx, dy, dz in _MARKER_OFFSETS)
                marker_sets.append(MarkerSet(f"RigidBody{body_id}", pts))
                all_markers.extend(pts)
                labeled.extend(
                    LabeledMarker((body_id << 16) | (k + 1), pt, 0.014, 0x04, 0.0002)
                    for k, pt in enumerate(pts)
                )
        if self.markers:
            marker_sets.append(MarkerSet("all", tuple(all_markers)))
        latency = int(0.004 * CLOCK_FREQUENCY)
        return Frame(
            frame_number=number,
            rigid_bodies=tuple(rigid_bodies),
            marker_sets=tuple(marker_sets),
            legacy_markers=tuple((float(p[0]), float(p[1]), float(p[2])) for p in loose),
            labeled_markers=tuple(labeled),
            timestamp=now if timestamp is None else float(timestamp),
            stamp_camera_mid_exposure=max(0, ticks - latency),
            stamp_data_received=max(0, ticks - latency // 4),
            stamp_transmit=ticks,
        )

    def send_frame(self, timestamp: float | None = None) -> int:
        """Build and send one frame to the clients (or the group); its frame number."""
        frame = self.build_frame(timestamp)
        packet = encode_frame(frame, self.version)
        if self._mc is not None and self.multicast_group is not None:
            self._sendto(self._mc, packet, (self.multicast_group, self.data_port))
        else:
            for addr in self._live_clients():
                self._sendto(self._cmd, packet, addr)
        self.frames_sent += 1
        return frame.frame_number

    def send_pose(
        self,
        body_id: int,
        position: Sequence[float],
        quaternion: Sequence[float],
        valid: bool = True,
        timestamp: float | None = None,
    ) -> int:
        """:meth:`set_rigid_body` then :meth:`send_frame` (one call per mocap frame)."""
        self.set_rigid_body(body_id, position, quaternion, valid)
        return self.send_frame(timestamp)

    # ---- internals

    def _live_clients(self) -> list[Address]:
        now = self._clock()
        with self._lock:
            if self.client_timeout is not None:
                for addr, seen in list(self._clients.items()):
                    if now - seen > self.client_timeout:
                        log.info("unicast client %s:%d timed out", *addr)
                        del self._clients[addr]
            return list(self._clients)

    def _sendto(self, sock: socket.socket, packet: bytes, addr: Address) -> None:
        try:
            sock.sendto(packet, addr)
        except OSError as exc:
            log_limited(log, "send", logging.WARNING, "send to %s:%d failed: %s", *addr, exc)

    def _send_at(self, rate: float) -> None:
        period = 1.0 / rate
        next_t = time.monotonic()
        while not self._stop.is_set():
            if not self._running.is_set():
                self._running.wait(0.1)
                next_t = time.monotonic()
                continue
            self.send_frame()
            next_t += period
            wait = next_t - time.monotonic()
            if wait < -5 * period:  # fell behind (a busy machine): do not burst
                next_t = time.monotonic()
            elif wait > 0 and self._stop.wait(wait):
                return

    def _serve_commands(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._cmd], [], [], 0.05)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            while True:
                try:
                    data, addr = self._cmd.recvfrom(65536)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    if self._stop.is_set():
                        return
                    break
                self._handle(data, (str(addr[0]), int(addr[1])))

    def _handle(self, data: bytes, addr: Address) -> None:
        try:
            message_id, _payload = decode_packet(data)
            if message_id == NAT_CONNECT:
                request = decode_connect(data)
                with self._clients_cond:
                    self._clients[addr] = self._clock()
                    self._clients_cond.notify_all()
                self.connects += 1
                log.debug("NAT_CONNECT from %s:%d (%s)", *addr, request.app_name)
                self._sendto(self._cmd, encode_server_info(self.server_info()), addr)
            elif message_id == NAT_KEEPALIVE:
                self.keepalives += 1
                with self._lock:
                    if addr in self._clients:
                        self._clients[addr] = self._clock()
            elif message_id == NAT_DISCONNECT:
                with self._lock:
                    self._clients.pop(addr, None)
            elif message_id == NAT_REQUEST_MODELDEF:
                self.model_def_requests += 1
                with self._lock:
                    ids = sorted(self._bodies)
                bodies = [RigidBodyDescription(i, f"RigidBody{i}") for i in ids]
                self._sendto(self._cmd, encode_model_def(bodies, self.version), addr)
            elif message_id == NAT_REQUEST_FRAMEOFDATA:
                self._sendto(self._cmd, encode_frame(self.build_frame(), self.version), addr)
            else:
                self._sendto(self._cmd, encode_unrecognized_request(), addr)
        except NatNetError as exc:
            log_limited(log, "bad", logging.WARNING, "bad packet from %s:%d: %s", *addr, exc)
