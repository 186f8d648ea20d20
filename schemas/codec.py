"""MessagePack encoding of bus messages, with one documented error for every bad input."""

from __future__ import annotations

from functools import cache
from typing import TypeVar

import msgspec

from .errors import DecodeError
from .messages import Message

M = TypeVar("M", bound=Message)

_encoder = msgspec.msgpack.Encoder()

#: The Zenoh encoding string set on every sample leafbot publishes.
ENCODING = "application/msgpack"


def encode(message: Message) -> bytes:
    """MessagePack bytes of a message; a plain `msgpack.unpackb` reads them as a dict."""
    return _encoder.encode(message)


@cache
def _decoder(message_type: type[Message]) -> msgspec.msgpack.Decoder:
    return msgspec.msgpack.Decoder(message_type)


def decode(
    data: bytes | bytearray | memoryview, message_type: type[M], key: str | None = None
) -> M:
    """Decode and validate `data` as `message_type`.

    Raises `DecodeError` (naming the type, the key if given, and the problem) for garbage,
    truncated bytes, a message of another type, a missing or ill-typed field, or a
    `schema_version` newer than `message_type.SCHEMA_VERSION`.
    """
    name = message_type.__name__
    try:
        message = _decoder(message_type).decode(data)
    except msgspec.ValidationError as exc:
        raise DecodeError(name, str(exc), key) from exc
    except msgspec.DecodeError as exc:
        raise DecodeError(name, f"not MessagePack of this type ({exc})", key) from exc
    if message.schema_version > message_type.SCHEMA_VERSION:
        raise DecodeError(
            name,
            f"schema_version {message.schema_version} is newer than this code's "
            f"{message_type.SCHEMA_VERSION}; upgrade leafbot to read it",
            key,
        )
    return message


def message_type_by_name(name: str) -> type[Message]:
    """The message class called `name` (the value of a message's `type` field)."""
    from .messages import ALL_MESSAGES

    for t in ALL_MESSAGES:
        if t.__name__ == name:
            return t
    raise KeyError(f"unknown message type {name!r}")


def decode_any(data: bytes | bytearray | memoryview, key: str | None = None) -> Message:
    """Decode a message whose type is read from its own `type` field."""
    try:
        head = msgspec.msgpack.decode(data)
    except msgspec.DecodeError as exc:
        raise DecodeError("Message", f"not MessagePack ({exc})", key) from exc
    if not isinstance(head, dict) or not isinstance(head.get("type"), str):
        raise DecodeError("Message", "not a map with a string field 'type'", key)
    try:
        message_type = message_type_by_name(head["type"])
    except KeyError as exc:
        raise DecodeError(head["type"], "unknown message type", key) from exc
    return decode(data, message_type, key)
