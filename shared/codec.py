"""msgpack encoding of the wire messages (``shared.messages``), with clear errors.

- :func:`encode`: a message -> bytes (a msgpack map, the field ``schema`` first).
- :func:`decode`: bytes -> the message type asked for, or :class:`MessageError` saying what is
  wrong (not msgpack, not a map, wrong schema, a missing or bad field) in one line.
"""

from __future__ import annotations

from typing import Any, TypeVar

import msgpack
from pydantic import ValidationError

from shared.messages import Message

__all__ = [
    "MessageError",
    "decode",
    "decode_map",
    "encode",
    "encode_map",
    "set_max_message_bytes",
]

M = TypeVar("M", bound=Message)

MAX_MESSAGE_BYTES = 256 * 1024 * 1024  # the default of [zenoh] max_message_bytes
_max_bytes = MAX_MESSAGE_BYTES


def set_max_message_bytes(n: int) -> None:
    """The largest payload :func:`decode_map` accepts (a service sets its deployment's)."""
    global _max_bytes
    if n < 1:
        raise ValueError(f"max message bytes must be positive, not {n}")
    _max_bytes = int(n)


class MessageError(ValueError):
    """A payload that is not a valid message of the expected type; ``str`` says why."""


def encode_map(data: dict[str, Any]) -> bytes:
    """A plain dict as msgpack (bytes stay bin, str stay str)."""
    return msgpack.packb(data, use_bin_type=True)


def encode(message: Message) -> bytes:
    """A message as a msgpack map (field names as on the wire: ``schema``, not ``schema_``)."""
    return encode_map(message.model_dump(by_alias=True, mode="python"))


def decode_map(payload: bytes) -> dict[str, Any]:
    """A msgpack map; :class:`MessageError` for anything else."""
    if len(payload) > _max_bytes:
        raise MessageError(f"payload of {len(payload)} bytes is larger than {_max_bytes}")
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise MessageError(f"not msgpack: {exc}") from None
    if not isinstance(data, dict):
        raise MessageError(f"not a msgpack map but {type(data).__name__}")
    return data


def _problems(exc: ValidationError) -> str:
    out = []
    for err in exc.errors()[:5]:
        loc = ".".join(str(x) for x in err["loc"]) or "(message)"
        out.append(f"{loc}: {err['msg']}")
    more = len(exc.errors()) - 5
    return "; ".join(out) + (f" (and {more} more)" if more > 0 else "")


def decode(payload: bytes, kind: type[M]) -> M:
    """``payload`` as a ``kind`` message; :class:`MessageError` naming the problem."""
    data = decode_map(payload)
    schema = data.get("schema")
    if schema != kind.SCHEMA:
        raise MessageError(f"schema is {schema!r}, expected {kind.SCHEMA!r}")
    try:
        return kind.model_validate(data)
    except ValidationError as exc:
        raise MessageError(f"{kind.SCHEMA}: {_problems(exc)}") from None
