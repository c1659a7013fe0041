"""NatNet, OptiTrack Motive's native UDP stream: a small, strict codec (pure, no sockets).

Why our own codec and not the ``natnet`` PyPI package (0.3.0, pure Python): on NatNet 4.1
that package reads the frame suffix with the 3.x layout. It misses the two precision-timestamp
words that 4.1 puts after the transmit timestamp, so its ``param`` (is-recording,
tracked-models-changed) is the low half of the precision seconds, and it never notices the
bytes it left unread. Checked on this module's 4.1 test vector: it reports param 7 instead of
1 and stops 12 bytes before the end (HARDWARE.md). It also reads uint64 timestamps with the
native ``"L"`` format (4 bytes on Windows) and checks no lengths, so a short or misread packet
gives wrong values instead of an error. The bridge needs one rigid body and the frame's own
timestamp, and an error when a packet is not what it should be. That is a few hundred lines,
kept here and checked against hand-written byte vectors (``tests/test_natnet_protocol.py``).

Layouts follow NaturalPoint's own samples (the NatNet SDK's ``NatNetClient.py`` and
``PacketClient.cpp``). Everything is little-endian, with no padding between fields.

Packet (every message)::

    uint16 message id | uint16 payload byte count n | n payload bytes

The SDK's request helpers send one NUL more than they declare (for example
``NAT_KEEPALIVE`` = ``0a 00 00 00 00``). So :func:`decode_packet` ignores bytes after the
declared payload, but a payload shorter than declared is an error. Message ids: see the
``NAT_*`` constants.

NAT_CONNECT (id 0), client -> server command port, 271 bytes as in the SDK sample::

    char[256] name ("Ping", NUL-padded) | uint8[4] client version (0) | uint8[4] NatNet
    version (0) | uint8 subscribed-data-only (0) | uint8[4] requested bitstream version
    (e.g. 4 1 0 0) | uint8 0 | NUL

Older clients send an empty NAT_CONNECT. :func:`decode_connect` accepts that too, with no
requested version.

NAT_SERVERINFO (id 1), the answer (the SDK's ``sSender_Server``, 279 bytes)::

    char[256] application name | uint8[4] server (Motive) version | uint8[4] NatNet
    version | uint64 high-resolution clock frequency (ticks/s) | uint16 data port |
    uint8 is multicast | uint8[4] multicast group address

NAT_FRAMEOFDATA (id 7), NatNet 3.0 to 4.1 (``int32`` counts, ``float32`` values unless
stated). In NatNet 4.1 and later, every section's ``int32`` count is followed by an ``int32``
byte count of that section's items (written ``[size]`` below). This decoder checks that byte
count against what it parsed::

    int32 frame number
    marker sets:   count, [size], per set: NUL-terminated name, int32 n, n x (x, y, z)
    legacy markers ("other", unlabeled): count, [size], count x (x, y, z)
    rigid bodies:  count, [size], per body (38 bytes):
                   int32 id, x, y, z, qx, qy, qz, qw, mean marker error (m),
                   int16 params (bit 0: tracking valid)
    skeletons:     count, [size], per skeleton: int32 id, int32 n, n x rigid body (38)
    assets (4.1+): count, [size], per asset: int32 id, int32 n, n x rigid body (38),
                   int32 m, m x marker (26)
    labeled markers: count, [size], per marker (26 bytes): int32 id (model << 16 | marker),
                   x, y, z, size, int16 params, residual (m)
    force plates:  count, [size], per plate: int32 id, int32 channels, per channel:
                   int32 n, n x float32
    devices:       same layout as force plates
    suffix:        uint32 timecode, uint32 timecode subframe, float64 timestamp (s),
                   uint64 camera mid-exposure, uint64 camera data received,
                   uint64 transmit (high-resolution clock ticks),
                   [4.1+: uint32 precision timestamp s, uint32 precision fractional s],
                   int16 params (bit 0 recording, bit 1 tracked models changed),
                   int32 end-of-data tag (0)

NatNet 3.x and 4.0 use the same layout without the ``[size]`` words, assets and precision
timestamps. Versions before 3.0 carry marker data inside each rigid body and are not
supported. In the SDK's latest sample, versions after 4.1 change only the model descriptions
(NatNet 4.2 adds a rigid body's orientation to its description), so their frames are decoded
with the 4.1 layout. The end-of-data tag is read by the SDK's ``PacketClient.cpp``, which
finds the frame params 6 bytes before the payload's end; the Python sample does not read it.
It is required here. If a
later version changes the frame layout, the declared sizes and the end-of-packet check turn
that into a :class:`NatNetError`, never into silently wrong values. ``int16`` params are read
as unsigned bit fields. Marker residuals are kept in metres (the SDK prints them times 1000).

NAT_MODELDEF (id 5), only rigid body descriptions (type 1) are encoded or decoded::

    int32 dataset count, per dataset: int32 type, [4.1+: int32 byte count], description
    rigid body: NUL-terminated name, int32 id, int32 parent id, offset x, y, z,
                [4.2+: qx, qy, qz, qw], int32 marker count n, n x (x, y, z),
                n x int32 active label, [4.0+: n x NUL-terminated marker name]

Motive's axes (the ``up_axis`` setting). By default Motive streams Y-up: x to the right, y up,
z toward the viewer, right-handed. The world here is Z-up (METHOD section 1). The Y-up to
Z-up conversion is the rotation C = Rx(+90 deg), which keeps x and turns Motive's up (y) into
z::

    world = (x_m, -z_m, y_m),        quaternion (qx_m, -qz_m, qy_m, qw_m)
    Motive = (x_w, z_w, -y_w),       quaternion (qx_w, qz_w, -qy_w, qw_w)

The rigid body's own axes are Motive's too (a body created lying flat in Y-up Motive has its
local y up), so the orientation is conjugated, ``q_w = C q_m C^-1``, not just rotated. A body
at rest in Motive's default pose then reads identity in the world.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

__all__ = [
    "NAT_CONNECT",
    "NAT_DISCONNECT",
    "NAT_FRAMEOFDATA",
    "NAT_KEEPALIVE",
    "NAT_MESSAGESTRING",
    "NAT_MODELDEF",
    "NAT_REQUEST",
    "NAT_REQUEST_FRAMEOFDATA",
    "NAT_REQUEST_MODELDEF",
    "NAT_RESPONSE",
    "NAT_SERVERINFO",
    "NAT_UNRECOGNIZED_REQUEST",
    "NATNET_3_1",
    "NATNET_4_1",
    "AnalogDevice",
    "Asset",
    "ConnectRequest",
    "Frame",
    "LabeledMarker",
    "Layout",
    "MarkerSet",
    "NatNetError",
    "RigidBody",
    "RigidBodyDescription",
    "ServerInfo",
    "Skeleton",
    "Version",
    "decode_connect",
    "decode_frame",
    "decode_frame_payload",
    "decode_model_def",
    "decode_packet",
    "decode_server_info",
    "encode_connect",
    "encode_frame",
    "encode_keepalive",
    "encode_model_def",
    "encode_packet",
    "encode_request_model_def",
    "encode_server_info",
    "encode_unrecognized_request",
    "frame_layout",
    "motive_to_world_position",
    "motive_to_world_quaternion",
    "world_to_motive_position",
    "world_to_motive_quaternion",
]

# message ids (NatNet SDK)
NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

MAX_PAYLOAD = 0xFFFF  # the header's uint16 byte count
NAME_BYTES = 256
CONNECT_BYTES = 270  # the SDK's NAT_CONNECT body, before its trailing NUL
SERVER_INFO_BYTES = 279  # sSender_Server
SENDER_BYTES = 264  # sSender: name, version, NatNet version

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class NatNetError(ValueError):
    """A NatNet packet that is truncated, malformed, or of an unsupported version."""


class Version(NamedTuple):
    """A NatNet (or Motive) version ``major.minor.build.revision`` (uint8 each on the wire)."""

    major: int
    minor: int
    build: int = 0
    revision: int = 0

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.build}.{self.revision}"


NATNET_3_1 = Version(3, 1, 0, 0)
NATNET_4_1 = Version(4, 1, 0, 0)


@dataclass(frozen=True, slots=True)
class Layout:
    """What a NatNet version's NAT_FRAMEOFDATA holds beyond the 3.0 layout."""

    sized: bool  # an int32 byte count after every section's count (4.1+)
    assets: bool  # the asset section after the skeletons (4.1+)
    precision_timestamp: bool  # two uint32 before the suffix params (4.1+)


_LAYOUT_3 = Layout(sized=False, assets=False, precision_timestamp=False)
_LAYOUT_41 = Layout(sized=True, assets=True, precision_timestamp=True)


def frame_layout(version: Sequence[int]) -> Layout:
    """The frame layout of a NatNet version (3.x, 4.0: 3.0 layout; 4.1 and later 4.x: 4.1).

    Raises :class:`NatNetError` for versions before 3.0 or after 4.x.
    """
    major, minor = int(version[0]), int(version[1])
    if major == 3 or (major == 4 and minor == 0):
        return _LAYOUT_3
    if major == 4:
        return _LAYOUT_41
    raise NatNetError(f"NatNet {major}.{minor} is not supported (3.0 to 4.x are)")


# ---------------------------------------------------------------------------------------------
# decoded data


@dataclass(frozen=True, slots=True)
class RigidBody:
    """A rigid body in a frame: position (m) and orientation (x, y, z, w) in Motive's frame."""

    id: int
    position: Vec3
    orientation: Quat
    mean_error: float = 0.0  # m, mean marker error
    params: int = 1  # int16 bit field, bit 0: tracking valid

    @property
    def valid(self) -> bool:
        """Motive tracked the body in this frame (params bit 0)."""
        return bool(self.params & 0x01)


@dataclass(frozen=True, slots=True)
class MarkerSet:
    """A named marker set's marker positions (m)."""

    name: str
    markers: tuple[Vec3, ...] = ()


@dataclass(frozen=True, slots=True)
class LabeledMarker:
    """A labeled marker (also the layout of an asset's markers)."""

    id: int  # model id << 16 | marker id
    position: Vec3
    size: float = 0.0  # m
    params: int = 0  # bit 0 occluded, 1 point-cloud solved, 2 model solved, ...
    residual: float = 0.0  # m


@dataclass(frozen=True, slots=True)
class Skeleton:
    """A skeleton: its bones, as rigid bodies."""

    id: int
    rigid_bodies: tuple[RigidBody, ...] = ()


@dataclass(frozen=True, slots=True)
class Asset:
    """A NatNet 4.1 asset (trained markerset): rigid bodies and markers."""

    id: int
    rigid_bodies: tuple[RigidBody, ...] = ()
    markers: tuple[LabeledMarker, ...] = ()


@dataclass(frozen=True, slots=True)
class AnalogDevice:
    """A force plate or another analog device: per channel, the samples of this frame."""

    id: int
    channels: tuple[tuple[float, ...], ...] = ()


@dataclass(frozen=True, slots=True)
class Frame:
    """One NAT_FRAMEOFDATA.

    ``timestamp`` is Motive's own time in seconds (since its clock started). The camera
    timestamps are in ticks of the server's high-resolution clock
    (:attr:`ServerInfo.clock_frequency` ticks/s).
    """

    frame_number: int
    rigid_bodies: tuple[RigidBody, ...] = ()
    marker_sets: tuple[MarkerSet, ...] = ()
    legacy_markers: tuple[Vec3, ...] = ()
    skeletons: tuple[Skeleton, ...] = ()
    assets: tuple[Asset, ...] = ()
    labeled_markers: tuple[LabeledMarker, ...] = ()
    force_plates: tuple[AnalogDevice, ...] = ()
    devices: tuple[AnalogDevice, ...] = ()
    timecode: int = 0
    timecode_sub: int = 0
    timestamp: float = 0.0
    stamp_camera_mid_exposure: int = 0
    stamp_data_received: int = 0
    stamp_transmit: int = 0
    precision_timestamp_secs: int = 0  # NatNet 4.1+ (PTP), else 0
    precision_timestamp_frac_secs: int = 0
    params: int = 0  # bit 0 recording, bit 1 tracked models changed

    def rigid_body(self, body_id: int) -> RigidBody | None:
        """The frame's rigid body with streaming id ``body_id``, or None."""
        for rb in self.rigid_bodies:
            if rb.id == body_id:
                return rb
        return None


@dataclass(frozen=True, slots=True)
class ServerInfo:
    """NAT_SERVERINFO. A 264-byte legacy answer leaves the last four fields at their defaults."""

    app_name: str
    server_version: Version
    natnet_version: Version
    clock_frequency: int = 0  # ticks/s of the camera timestamps
    data_port: int = 0
    is_multicast: bool = False
    multicast_group: str = "0.0.0.0"


@dataclass(frozen=True, slots=True)
class ConnectRequest:
    """NAT_CONNECT: the client's name and the bitstream version it asks for (None: any)."""

    app_name: str
    requested_version: Version | None


@dataclass(frozen=True, slots=True)
class RigidBodyDescription:
    """A rigid body's model description (NAT_MODELDEF, dataset type 1)."""

    id: int
    name: str
    parent_id: int = -1
    offset: Vec3 = (0.0, 0.0, 0.0)
    orientation: Quat = (0.0, 0.0, 0.0, 1.0)  # NatNet 4.2+ only; identity otherwise
    markers: tuple[Vec3, ...] = ()
    active_labels: tuple[int, ...] = ()
    marker_names: tuple[str, ...] = ()  # NatNet 4.0+


# ---------------------------------------------------------------------------------------------
# packets

_HEADER = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_2I32 = struct.Struct("<ii")
_VEC3 = struct.Struct("<3f")
_QUAT = struct.Struct("<4f")
_RIGID_BODY = struct.Struct("<i3f4ffH")  # 38 bytes
_MARKER = struct.Struct("<i3ffHf")  # 26 bytes
_SUFFIX_HEAD = struct.Struct("<IIdQQQ")  # 40 bytes
_PRECISION = struct.Struct("<II")
_SUFFIX_TAIL = struct.Struct("<Hi")  # params, end-of-data tag
_SERVER_TAIL = struct.Struct("<QHB4B")  # 15 bytes


def encode_packet(message_id: int, payload: bytes = b"") -> bytes:
    """A packet: the 4-byte header and ``payload`` (at most 65535 bytes)."""
    if len(payload) > MAX_PAYLOAD:
        raise NatNetError(f"payload of {len(payload)} bytes exceeds NatNet's {MAX_PAYLOAD}")
    return _HEADER.pack(message_id, len(payload)) + payload


def decode_packet(data: bytes) -> tuple[int, bytes]:
    """(message id, payload) of a packet; bytes after the declared payload are ignored."""
    if len(data) < _HEADER.size:
        raise NatNetError(f"truncated packet: {len(data)} bytes, the header needs 4")
    message_id, n = _HEADER.unpack_from(data, 0)
    if len(data) - _HEADER.size < n:
        raise NatNetError(
            f"truncated packet (message {message_id}): header declares {n} payload bytes, "
            f"got {len(data) - _HEADER.size}"
        )
    return message_id, bytes(data[_HEADER.size : _HEADER.size + n])


def _expect(data: bytes, message_id: int, what: str) -> bytes:
    got, payload = decode_packet(data)
    if got != message_id:
        raise NatNetError(f"expected {what} (message {message_id}), got message {got}")
    return payload


def _fixed_name(name: str, size: int) -> bytes:
    raw = name.encode("utf-8")
    if len(raw) >= size or b"\0" in raw:
        raise NatNetError(f"name {name!r} does not fit {size - 1} bytes without NUL")
    return raw.ljust(size, b"\0")


def _read_fixed_name(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("utf-8", errors="replace")


def _version_bytes(version: Sequence[int]) -> bytes:
    if len(version) != 4 or not all(0 <= int(v) <= 255 for v in version):
        raise NatNetError(f"a version is 4 numbers 0..255, got {tuple(version)!r}")
    return bytes(int(v) for v in version)


def encode_connect(version: Sequence[int] = NATNET_4_1, app_name: str = "Ping") -> bytes:
    """NAT_CONNECT asking for bitstream ``version`` (as the SDK's sample sends it)."""
    body = bytearray(CONNECT_BYTES)
    body[0:NAME_BYTES] = _fixed_name(app_name, NAME_BYTES)
    body[265:269] = _version_bytes(version)
    return encode_packet(NAT_CONNECT, bytes(body) + b"\0")


def decode_connect(data: bytes) -> ConnectRequest:
    """NAT_CONNECT: an SDK 4.x request (>= 269 payload bytes) or a legacy empty one."""
    payload = _expect(data, NAT_CONNECT, "NAT_CONNECT")
    if len(payload) < 269:
        name = _read_fixed_name(payload[:NAME_BYTES]) if payload else ""
        return ConnectRequest(name, None)
    requested = Version(*payload[265:269])
    return ConnectRequest(
        _read_fixed_name(payload[:NAME_BYTES]), requested if requested.major else None
    )


def encode_keepalive() -> bytes:
    """NAT_KEEPALIVE (sent by a unicast client), with the SDK's trailing NUL."""
    return encode_packet(NAT_KEEPALIVE) + b"\0"


def encode_request_model_def() -> bytes:
    """NAT_REQUEST_MODELDEF, with the SDK's trailing NUL."""
    return encode_packet(NAT_REQUEST_MODELDEF) + b"\0"


def encode_unrecognized_request() -> bytes:
    """NAT_UNRECOGNIZED_REQUEST, the server's answer to a message it does not handle."""
    return encode_packet(NAT_UNRECOGNIZED_REQUEST)


def encode_server_info(info: ServerInfo) -> bytes:
    """NAT_SERVERINFO, the full 279-byte ``sSender_Server``."""
    group = tuple(int(x) for x in info.multicast_group.split("."))
    if len(group) != 4 or not all(0 <= x <= 255 for x in group):
        raise NatNetError(f"multicast group {info.multicast_group!r} is not an IPv4 address")
    payload = (
        _fixed_name(info.app_name, NAME_BYTES)
        + _version_bytes(info.server_version)
        + _version_bytes(info.natnet_version)
        + _SERVER_TAIL.pack(
            info.clock_frequency, info.data_port, 1 if info.is_multicast else 0, *group
        )
    )
    return encode_packet(NAT_SERVERINFO, payload)


def decode_server_info(data: bytes) -> ServerInfo:
    """NAT_SERVERINFO: 279 bytes (NatNet 3+), or the legacy 264 (name and versions only)."""
    payload = _expect(data, NAT_SERVERINFO, "NAT_SERVERINFO")
    if len(payload) < SENDER_BYTES:
        raise NatNetError(f"truncated NAT_SERVERINFO: {len(payload)} bytes, needs 264")
    name = _read_fixed_name(payload[:NAME_BYTES])
    server = Version(*payload[256:260])
    natnet = Version(*payload[260:264])
    if len(payload) == SENDER_BYTES:
        return ServerInfo(name, server, natnet)
    if len(payload) < SERVER_INFO_BYTES:
        raise NatNetError(f"truncated NAT_SERVERINFO: {len(payload)} bytes, needs 264 or 279")
    freq, port, multicast, *group = _SERVER_TAIL.unpack_from(payload, SENDER_BYTES)
    return ServerInfo(
        name, server, natnet, freq, port, bool(multicast), ".".join(str(g) for g in group)
    )


# ---------------------------------------------------------------------------------------------
# NAT_FRAMEOFDATA decoding


class _Reader:
    """Bounds-checked little-endian reads from ``buf[pos:end]``; errors name the section."""

    __slots__ = ("buf", "end", "pos", "section")

    def __init__(self, buf: bytes, pos: int = 0, end: int | None = None) -> None:
        self.buf = buf
        self.pos = pos
        self.end = len(buf) if end is None else end
        self.section = "frame number"

    def need(self, n: int) -> int:
        """The current offset, after checking that ``n`` bytes follow it."""
        pos = self.pos
        if pos + n > self.end:
            raise NatNetError(
                f"truncated NAT_FRAMEOFDATA in {self.section}: needs {n} bytes at payload "
                f"offset {pos}, {self.end - pos} left"
            )
        self.pos = pos + n
        return pos

    def i32(self) -> int:
        (v,) = _I32.unpack_from(self.buf, self.need(4))
        return int(v)

    def count(self, item_min_bytes: int) -> int:
        """A non-negative int32 count whose items (each >= ``item_min_bytes``) can fit."""
        n = self.i32()
        if n < 0:
            raise NatNetError(f"malformed NAT_FRAMEOFDATA: {self.section} count {n} < 0")
        if n * item_min_bytes > self.end - self.pos:
            raise NatNetError(
                f"truncated NAT_FRAMEOFDATA in {self.section}: {n} items need at least "
                f"{n * item_min_bytes} bytes, {self.end - self.pos} left"
            )
        return n

    def string(self) -> str:
        i = self.buf.find(b"\0", self.pos, self.end)
        if i < 0:
            raise NatNetError(f"truncated NAT_FRAMEOFDATA in {self.section}: unterminated name")
        s = self.buf[self.pos : i].decode("utf-8", errors="replace")
        self.pos = i + 1
        return s


def _section_start(
    r: _Reader, layout: Layout, section: str, item_min_bytes: int
) -> tuple[int, int]:
    """(count, where the section's items must end, or -1) of a section header."""
    r.section = section
    if not layout.sized:
        return r.count(item_min_bytes), -1
    n = r.i32()
    if n < 0:
        raise NatNetError(f"malformed NAT_FRAMEOFDATA: {section} count {n} < 0")
    size = r.i32()
    if size < 0:
        raise NatNetError(f"malformed NAT_FRAMEOFDATA: {section} byte count {size} < 0")
    if r.pos + size > r.end:
        raise NatNetError(
            f"truncated NAT_FRAMEOFDATA in {section}: declares {size} bytes, {r.end - r.pos} left"
        )
    if n * item_min_bytes > size:
        raise NatNetError(
            f"malformed NAT_FRAMEOFDATA: {n} {section} need at least {n * item_min_bytes} "
            f"bytes, the section declares {size}"
        )
    return n, r.pos + size


def _section_end(r: _Reader, section: str, expected_end: int) -> None:
    if expected_end >= 0 and r.pos != expected_end:
        raise NatNetError(
            f"malformed NAT_FRAMEOFDATA: {section} declares its items end at payload offset "
            f"{expected_end}, they end at {r.pos}"
        )


def _rigid_body(r: _Reader) -> RigidBody:
    i, x, y, z, qx, qy, qz, qw, err, params = _RIGID_BODY.unpack_from(
        r.buf, r.need(_RIGID_BODY.size)
    )
    return RigidBody(i, (x, y, z), (qx, qy, qz, qw), err, params)


def _marker(r: _Reader) -> LabeledMarker:
    i, x, y, z, size, params, residual = _MARKER.unpack_from(r.buf, r.need(_MARKER.size))
    return LabeledMarker(i, (x, y, z), size, params, residual)


def _vec3(r: _Reader) -> Vec3:
    x, y, z = _VEC3.unpack_from(r.buf, r.need(12))
    return (x, y, z)


def _analog(r: _Reader) -> AnalogDevice:
    dev_id = r.i32()
    n_channels = r.count(4)
    channels = []
    for _ in range(n_channels):
        n = r.count(4)
        pos = r.need(4 * n)
        channels.append(struct.unpack_from(f"<{n}f", r.buf, pos))
    return AnalogDevice(dev_id, tuple(channels))


def decode_frame(data: bytes, version: Sequence[int]) -> Frame:
    """A NAT_FRAMEOFDATA packet (header included) of NatNet ``version``.

    Raises :class:`NatNetError` when the packet is another message, is truncated, is
    malformed (negative counts, a 4.1 section whose byte count disagrees with its items,
    bytes left after the end-of-data tag), or has an unsupported version.
    """
    return decode_frame_payload(_expect(data, NAT_FRAMEOFDATA, "NAT_FRAMEOFDATA"), version)


def decode_frame_payload(payload: bytes, version: Sequence[int]) -> Frame:
    """A NAT_FRAMEOFDATA payload (after the 4-byte header); see :func:`decode_frame`."""
    layout = frame_layout(version)
    r = _Reader(payload)
    frame_number = r.i32()

    n, end = _section_start(r, layout, "marker sets", 5)
    marker_sets = []
    for _ in range(n):
        name = r.string()
        m = r.count(12)
        marker_sets.append(MarkerSet(name, tuple(_vec3(r) for _ in range(m))))
    _section_end(r, "marker sets", end)

    n, end = _section_start(r, layout, "legacy markers", 12)
    legacy = tuple(_vec3(r) for _ in range(n))
    _section_end(r, "legacy markers", end)

    n, end = _section_start(r, layout, "rigid bodies", _RIGID_BODY.size)
    rigid_bodies = tuple(_rigid_body(r) for _ in range(n))
    _section_end(r, "rigid bodies", end)

    n, end = _section_start(r, layout, "skeletons", 8)
    skeletons = []
    for _ in range(n):
        sk_id = r.i32()
        m = r.count(_RIGID_BODY.size)
        skeletons.append(Skeleton(sk_id, tuple(_rigid_body(r) for _ in range(m))))
    _section_end(r, "skeletons", end)

    assets: list[Asset] = []
    if layout.assets:
        n, end = _section_start(r, layout, "assets", 12)
        for _ in range(n):
            asset_id = r.i32()
            m = r.count(_RIGID_BODY.size)
            bodies = tuple(_rigid_body(r) for _ in range(m))
            k = r.count(_MARKER.size)
            assets.append(Asset(asset_id, bodies, tuple(_marker(r) for _ in range(k))))
        _section_end(r, "assets", end)

    n, end = _section_start(r, layout, "labeled markers", _MARKER.size)
    labeled = tuple(_marker(r) for _ in range(n))
    _section_end(r, "labeled markers", end)

    n, end = _section_start(r, layout, "force plates", 8)
    plates = tuple(_analog(r) for _ in range(n))
    _section_end(r, "force plates", end)

    n, end = _section_start(r, layout, "devices", 8)
    devices = tuple(_analog(r) for _ in range(n))
    _section_end(r, "devices", end)

    r.section = "suffix"
    timecode, timecode_sub, timestamp, mid, received, transmit = _SUFFIX_HEAD.unpack_from(
        r.buf, r.need(_SUFFIX_HEAD.size)
    )
    prec_s = prec_frac = 0
    if layout.precision_timestamp:
        prec_s, prec_frac = _PRECISION.unpack_from(r.buf, r.need(_PRECISION.size))
    params, _eod = _SUFFIX_TAIL.unpack_from(r.buf, r.need(_SUFFIX_TAIL.size))
    if r.pos != r.end:
        raise NatNetError(
            f"malformed NAT_FRAMEOFDATA: {r.end - r.pos} bytes after the end-of-data tag "
            f"(not a NatNet {version[0]}.{version[1]} frame?)"
        )
    return Frame(
        frame_number=frame_number,
        rigid_bodies=rigid_bodies,
        marker_sets=tuple(marker_sets),
        legacy_markers=legacy,
        skeletons=tuple(skeletons),
        assets=tuple(assets),
        labeled_markers=labeled,
        force_plates=plates,
        devices=devices,
        timecode=timecode,
        timecode_sub=timecode_sub,
        timestamp=timestamp,
        stamp_camera_mid_exposure=mid,
        stamp_data_received=received,
        stamp_transmit=transmit,
        precision_timestamp_secs=prec_s,
        precision_timestamp_frac_secs=prec_frac,
        params=params,
    )


# ---------------------------------------------------------------------------------------------
# NAT_FRAMEOFDATA encoding (the emulator's and the tests')


def _pack_rigid_body(out: bytearray, rb: RigidBody) -> None:
    out += _RIGID_BODY.pack(rb.id, *rb.position, *rb.orientation, rb.mean_error, rb.params)


def _pack_marker(out: bytearray, m: LabeledMarker) -> None:
    out += _MARKER.pack(m.id, *m.position, m.size, m.params, m.residual)


def _pack_analog(out: bytearray, dev: AnalogDevice) -> None:
    out += _2I32.pack(dev.id, len(dev.channels))
    for ch in dev.channels:
        out += _I32.pack(len(ch))
        out += struct.pack(f"<{len(ch)}f", *ch)


def _pack_name(out: bytearray, name: str) -> None:
    raw = name.encode("utf-8")
    if b"\0" in raw:
        raise NatNetError(f"name {name!r} contains NUL")
    out += raw + b"\0"


class _Section:
    """Writes a section's count and, in 4.1, a byte-count placeholder patched on close."""

    def __init__(self, out: bytearray, layout: Layout, count: int) -> None:
        self.out = out
        out += _I32.pack(count)
        self.size_at = len(out) if layout.sized else -1
        if layout.sized:
            out += b"\0\0\0\0"

    def close(self) -> None:
        if self.size_at >= 0:
            size = len(self.out) - self.size_at - 4
            self.out[self.size_at : self.size_at + 4] = _I32.pack(size)


def encode_frame(frame: Frame, version: Sequence[int]) -> bytes:
    """The NAT_FRAMEOFDATA packet (header included) of ``frame`` in NatNet ``version``.

    Assets and precision timestamps need NatNet 4.1+; a frame with either set for an older
    version raises :class:`NatNetError` rather than dropping them.
    """
    layout = frame_layout(version)
    if not layout.assets and frame.assets:
        raise NatNetError(f"assets need NatNet 4.1, not {version[0]}.{version[1]}")
    if not layout.precision_timestamp and (
        frame.precision_timestamp_secs or frame.precision_timestamp_frac_secs
    ):
        raise NatNetError(f"precision timestamps need NatNet 4.1, not {version[0]}.{version[1]}")
    out = bytearray(_I32.pack(frame.frame_number))

    s = _Section(out, layout, len(frame.marker_sets))
    for ms in frame.marker_sets:
        _pack_name(out, ms.name)
        out += _I32.pack(len(ms.markers))
        for p in ms.markers:
            out += _VEC3.pack(*p)
    s.close()

    s = _Section(out, layout, len(frame.legacy_markers))
    for p in frame.legacy_markers:
        out += _VEC3.pack(*p)
    s.close()

    s = _Section(out, layout, len(frame.rigid_bodies))
    for rb in frame.rigid_bodies:
        _pack_rigid_body(out, rb)
    s.close()

    s = _Section(out, layout, len(frame.skeletons))
    for sk in frame.skeletons:
        out += _2I32.pack(sk.id, len(sk.rigid_bodies))
        for rb in sk.rigid_bodies:
            _pack_rigid_body(out, rb)
    s.close()

    if layout.assets:
        s = _Section(out, layout, len(frame.assets))
        for asset in frame.assets:
            out += _2I32.pack(asset.id, len(asset.rigid_bodies))
            for rb in asset.rigid_bodies:
                _pack_rigid_body(out, rb)
            out += _I32.pack(len(asset.markers))
            for m in asset.markers:
                _pack_marker(out, m)
        s.close()

    s = _Section(out, layout, len(frame.labeled_markers))
    for m in frame.labeled_markers:
        _pack_marker(out, m)
    s.close()

    for devices in (frame.force_plates, frame.devices):
        s = _Section(out, layout, len(devices))
        for dev in devices:
            _pack_analog(out, dev)
        s.close()

    out += _SUFFIX_HEAD.pack(
        frame.timecode,
        frame.timecode_sub,
        frame.timestamp,
        frame.stamp_camera_mid_exposure,
        frame.stamp_data_received,
        frame.stamp_transmit,
    )
    if layout.precision_timestamp:
        out += _PRECISION.pack(frame.precision_timestamp_secs, frame.precision_timestamp_frac_secs)
    out += _SUFFIX_TAIL.pack(frame.params, 0)
    return encode_packet(NAT_FRAMEOFDATA, bytes(out))


# ---------------------------------------------------------------------------------------------
# NAT_MODELDEF (rigid bodies only)

_DATASET_RIGID_BODY = 1


def _description_flags(version: Sequence[int]) -> tuple[bool, bool, bool]:
    """(sized datasets (4.1+), marker names (4.0+), orientation (4.2+)) of a version."""
    major, minor = int(version[0]), int(version[1])
    if major < 3 or major > 4:
        raise NatNetError(f"NatNet {major}.{minor} is not supported (3.0 to 4.x are)")
    return (major == 4 and minor >= 1, major == 4, major == 4 and minor >= 2)


def encode_model_def(bodies: Sequence[RigidBodyDescription], version: Sequence[int]) -> bytes:
    """NAT_MODELDEF holding the rigid body descriptions ``bodies``."""
    sized, names, orientation = _description_flags(version)
    out = bytearray(_I32.pack(len(bodies)))
    for rb in bodies:
        n = len(rb.markers)
        if len(rb.active_labels) != n or (names and len(rb.marker_names) != n):
            raise NatNetError(f"rigid body {rb.id}: markers, labels and names differ in length")
        body = bytearray()
        _pack_name(body, rb.name)
        body += _2I32.pack(rb.id, rb.parent_id) + _VEC3.pack(*rb.offset)
        if orientation:
            body += _QUAT.pack(*rb.orientation)
        body += _I32.pack(n)
        for p in rb.markers:
            body += _VEC3.pack(*p)
        for label in rb.active_labels:
            body += _I32.pack(label)
        if names:
            for marker_name in rb.marker_names:
                _pack_name(body, marker_name)
        out += _I32.pack(_DATASET_RIGID_BODY)
        if sized:
            out += _I32.pack(len(body))
        out += body
    return encode_packet(NAT_MODELDEF, bytes(out))


def decode_model_def(data: bytes, version: Sequence[int]) -> tuple[RigidBodyDescription, ...]:
    """The rigid body descriptions of a NAT_MODELDEF packet.

    In NatNet 4.1+ other dataset types are skipped by their byte count; before 4.1 they
    cannot be skipped and raise :class:`NatNetError`.
    """
    sized, names, orientation = _description_flags(version)
    r = _Reader(_expect(data, NAT_MODELDEF, "NAT_MODELDEF"))
    r.section = "model definitions"
    out = []
    for _ in range(r.count(4)):
        kind = r.i32()
        end = -1
        if sized:
            size = r.i32()
            if size < 0 or r.pos + size > r.end:
                raise NatNetError(f"truncated NAT_MODELDEF: dataset declares {size} bytes")
            end = r.pos + size
        if kind != _DATASET_RIGID_BODY:
            if end < 0:
                raise NatNetError(f"NAT_MODELDEF dataset type {kind} cannot be skipped before 4.1")
            r.pos = end
            continue
        name = r.string()
        rb_id = r.i32()
        parent = r.i32()
        offset = _vec3(r)
        quat: Quat = (0.0, 0.0, 0.0, 1.0)
        if orientation:
            qx, qy, qz, qw = _QUAT.unpack_from(r.buf, r.need(16))
            quat = (qx, qy, qz, qw)
        n = r.count(16)
        markers = tuple(_vec3(r) for _ in range(n))
        labels = tuple(r.i32() for _ in range(n))
        marker_names = tuple(r.string() for _ in range(n)) if names else ()
        if end >= 0 and r.pos != end:
            raise NatNetError(f"malformed NAT_MODELDEF: rigid body {rb_id} size mismatch")
        out.append(
            RigidBodyDescription(rb_id, name, parent, offset, quat, markers, labels, marker_names)
        )
    if r.pos != r.end:
        raise NatNetError(f"malformed NAT_MODELDEF: {r.end - r.pos} trailing bytes")
    return tuple(out)


# ---------------------------------------------------------------------------------------------
# Motive's Y-up axes <-> the Z-up world (see the module docstring)


def motive_to_world_position(p: Sequence[float]) -> Vec3:
    """A Y-up Motive position -> the Z-up world: (x, -z, y)."""
    return (float(p[0]), -float(p[2]), float(p[1]))


def motive_to_world_quaternion(q: Sequence[float]) -> Quat:
    """A Y-up Motive orientation (x, y, z, w) -> the Z-up world: (qx, -qz, qy, qw)."""
    return (float(q[0]), -float(q[2]), float(q[1]), float(q[3]))


def world_to_motive_position(p: Sequence[float]) -> Vec3:
    """A Z-up world position -> Y-up Motive: (x, z, -y)."""
    return (float(p[0]), float(p[2]), -float(p[1]))


def world_to_motive_quaternion(q: Sequence[float]) -> Quat:
    """A Z-up world orientation (x, y, z, w) -> Y-up Motive: (qx, qz, -qy, qw)."""
    return (float(q[0]), float(q[2]), -float(q[1]), float(q[3]))
