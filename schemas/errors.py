"""The one exception root of the message layer."""

from __future__ import annotations


class SchemaError(Exception):
    """Root of every error raised by `leafbot.schemas`."""


class DecodeError(SchemaError):
    """Bytes that are not a valid message of the expected type.

    Raised for garbage, truncated bytes, a message of another type, a missing or ill-typed
    field, or a `schema_version` newer than this code understands.
    """

    def __init__(self, type_name: str, problem: str, key: str | None = None) -> None:
        self.type_name = type_name
        self.problem = problem
        self.key = key
        where = f" on key {key!r}" if key else ""
        super().__init__(f"cannot decode {type_name}{where}: {problem}")


class EncodeError(SchemaError):
    """A message that cannot be encoded (an array of an unsupported dtype, for example)."""
