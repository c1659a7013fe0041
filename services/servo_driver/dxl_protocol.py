"""DYNAMIXEL protocol 2.0 on the wire, as pure functions (no I/O).

Packet layout (all multi-byte fields little-endian)::

    instruction: FF FF FD 00 | ID | LEN_L LEN_H | INST | params...      | CRC_L CRC_H
    status:      FF FF FD 00 | ID | LEN_L LEN_H | 0x55 | ERR | params... | CRC_L CRC_H

``LEN`` counts the (stuffed) body after it plus the two CRC bytes. Byte stuffing: wherever
``FF FF FD`` occurs in the body (instruction, error and parameters), an extra ``FD`` follows it
on the wire, so a header never appears inside a packet; ``LEN`` and the CRC cover the stuffed
bytes. The CRC is CRC-16 with polynomial 0x8005, initial value 0, no reflection, no final XOR,
over everything from the first header byte to the last body byte.

Used by the servo emulator (``services.servo_driver.xm430_emulator``) and by tests; the real
driver talks through dynamixel-sdk, which implements the same format.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "BROADCAST_ID",
    "ERR_ACCESS",
    "ERR_ALERT",
    "ERR_CRC",
    "ERR_DATA_LENGTH",
    "ERR_DATA_LIMIT",
    "ERR_DATA_RANGE",
    "ERR_INSTRUCTION",
    "ERR_RESULT_FAIL",
    "HEADER",
    "INST_ACTION",
    "INST_BULK_READ",
    "INST_BULK_WRITE",
    "INST_CLEAR",
    "INST_FACTORY_RESET",
    "INST_FAST_BULK_READ",
    "INST_FAST_SYNC_READ",
    "INST_PING",
    "INST_READ",
    "INST_REBOOT",
    "INST_REG_WRITE",
    "INST_STATUS",
    "INST_SYNC_READ",
    "INST_SYNC_WRITE",
    "INST_WRITE",
    "MAX_ID",
    "MAX_PACKET_LENGTH",
    "Packet",
    "PacketError",
    "PacketStream",
    "build_instruction",
    "build_status",
    "crc16",
    "error_text",
    "parse_packet",
    "stuff",
    "unstuff",
]

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC  # 252, the highest ID a device can have
MAX_PACKET_LENGTH = 1024  # bytes on the wire; the SDK's limit too

# instructions
INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_REG_WRITE = 0x04
INST_ACTION = 0x05
INST_FACTORY_RESET = 0x06
INST_REBOOT = 0x08
INST_CLEAR = 0x10
INST_STATUS = 0x55
INST_SYNC_READ = 0x82
INST_SYNC_WRITE = 0x83
INST_FAST_SYNC_READ = 0x8A
INST_BULK_READ = 0x92
INST_BULK_WRITE = 0x93
INST_FAST_BULK_READ = 0x9A

# the error byte of a status packet: bit 7 = alert (see Hardware Error Status), bits 0-6 a code
ERR_RESULT_FAIL = 0x01
ERR_INSTRUCTION = 0x02
ERR_CRC = 0x03
ERR_DATA_RANGE = 0x04
ERR_DATA_LENGTH = 0x05
ERR_DATA_LIMIT = 0x06
ERR_ACCESS = 0x07
ERR_ALERT = 0x80

_ERROR_TEXT = {
    ERR_RESULT_FAIL: "result fail",
    ERR_INSTRUCTION: "instruction error",
    ERR_CRC: "CRC error",
    ERR_DATA_RANGE: "data range error",
    ERR_DATA_LENGTH: "data length error",
    ERR_DATA_LIMIT: "data limit error",
    ERR_ACCESS: "access error",
}


def error_text(error: int) -> str:
    """A status packet's error byte in words ('' when 0), e.g. 'access error, alert'."""
    parts = []
    code = error & 0x7F
    if code:
        parts.append(_ERROR_TEXT.get(code, f"error code {code}"))
    if error & ERR_ALERT:
        parts.append("alert")
    return ", ".join(parts)


class PacketError(ValueError):
    """Bytes that are not a valid protocol 2.0 packet (bad header, length, CRC or stuffing)."""


def _crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x8005) if c & 0x8000 else (c << 1)
        table.append(c & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16 (poly 0x8005, init ``crc`` = 0, MSB first, no final XOR) of ``data``."""
    table = _CRC_TABLE
    for b in bytes(data):
        crc = ((crc << 8) ^ table[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """``body`` with an ``FD`` added after every ``FF FF FD`` (the wire form)."""
    if b"\xff\xff\xfd" not in body:
        return bytes(body)
    out = bytearray()
    for i, b in enumerate(body):
        out.append(b)
        if b == 0xFD and i >= 2 and body[i - 1] == 0xFF and body[i - 2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(wire: bytes) -> bytes:
    """The inverse of :func:`stuff`; PacketError when an ``FF FF FD`` lacks its extra ``FD``."""
    if b"\xff\xff\xfd" not in wire:
        return bytes(wire)
    out = bytearray()
    drop = False
    for b in wire:
        if drop:
            if b != 0xFD:
                raise PacketError("byte stuffing: FF FF FD not followed by FD")
            drop = False
            continue
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-2] == 0xFF and out[-3] == 0xFF:
            drop = True
    if drop:
        raise PacketError("byte stuffing: FF FF FD at the end of the body")
    return bytes(out)


def _frame(dxl_id: int, body: bytes) -> bytes:
    if not 0 <= dxl_id <= 0xFF:
        raise ValueError(f"id must be 0..255, got {dxl_id}")
    wire = stuff(body)
    length = len(wire) + 2
    head = HEADER + bytes((dxl_id, length & 0xFF, length >> 8))
    if len(head) + length > MAX_PACKET_LENGTH:
        raise ValueError(f"packet of {len(head) + length} bytes exceeds {MAX_PACKET_LENGTH}")
    pkt = head + wire
    crc = crc16(pkt)
    return pkt + bytes((crc & 0xFF, crc >> 8))


def build_instruction(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """An instruction packet for ``dxl_id`` (0..252, or 254 = broadcast), stuffed, with CRC."""
    return _frame(dxl_id, bytes((instruction,)) + bytes(params))


def build_status(dxl_id: int, error: int = 0, params: bytes = b"") -> bytes:
    """A status packet from ``dxl_id`` with error byte ``error``, stuffed, with CRC."""
    return _frame(dxl_id, bytes((INST_STATUS, error & 0xFF)) + bytes(params))


@dataclass(frozen=True)
class Packet:
    """A parsed packet: ``error`` is None for an instruction, the error byte for a status."""

    id: int
    instruction: int
    params: bytes
    error: int | None = None

    @property
    def is_status(self) -> bool:
        return self.instruction == INST_STATUS


def parse_packet(frame: bytes) -> Packet:
    """Exactly one packet from ``frame`` (header to CRC); PacketError when it is not valid."""
    if len(frame) < 10:
        raise PacketError(f"packet too short ({len(frame)} bytes)")
    if frame[:4] != HEADER:
        raise PacketError(f"bad header {frame[:4].hex(' ')}")
    length = frame[5] | (frame[6] << 8)
    if length < 3 or 7 + length != len(frame):
        raise PacketError(f"length field {length} does not match {len(frame)} bytes")
    crc = frame[-2] | (frame[-1] << 8)
    if crc16(frame[:-2]) != crc:
        raise PacketError(f"bad CRC {crc:04x}, expected {crc16(frame[:-2]):04x}")
    body = unstuff(bytes(frame[7:-2]))
    inst = body[0]
    if inst == INST_STATUS:
        if len(body) < 2:
            raise PacketError("status packet without an error byte")
        return Packet(frame[4], inst, body[2:], body[1])
    return Packet(frame[4], inst, body[1:])


class PacketStream:
    """Splits a byte stream into packets: ``feed(data)`` returns what completed.

    Each item is a :class:`Packet` or a :class:`PacketError` (e.g. a bad CRC), in stream order.
    Bytes before a header are skipped; after a bad packet the search resumes one byte past its
    header (stuffing guarantees no header inside a valid packet). :meth:`drop_partial` discards
    an incomplete packet (a receiver's inter-byte timeout).
    """

    def __init__(self, max_length: int = MAX_PACKET_LENGTH) -> None:
        self._buf = bytearray()
        self._max = max_length

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a packet."""
        return len(self._buf)

    def drop_partial(self) -> int:
        """Forget the incomplete packet held back; returns how many bytes were dropped."""
        n = len(self._buf)
        self._buf.clear()
        return n

    def feed(self, data: bytes) -> list[Packet | PacketError]:
        buf = self._buf
        buf.extend(data)
        out: list[Packet | PacketError] = []
        while True:
            start = buf.find(HEADER)
            if start < 0:
                # keep a possible header prefix at the end
                keep = 0
                for k in (3, 2, 1):
                    if len(buf) >= k and bytes(buf[-k:]) == HEADER[:k]:
                        keep = k
                        break
                del buf[: len(buf) - keep]
                return out
            if start:
                del buf[:start]
            if len(buf) < 7:
                return out
            length = buf[5] | (buf[6] << 8)
            total = 7 + length
            if length < 3 or total > self._max:
                out.append(PacketError(f"implausible length field {length}"))
                del buf[:1]
                continue
            if len(buf) < total:
                return out
            frame = bytes(buf[:total])
            try:
                out.append(parse_packet(frame))
            except PacketError as exc:
                out.append(exc)
                del buf[:1]
                continue
            del buf[:total]
