"""The one exception root of the recorder package, and what each error carries."""

from __future__ import annotations

from pathlib import Path


class RecorderError(Exception):
    """Root of every error raised by `leafbot.services.recorder`."""


class RecordingError(RecorderError):
    """A recording that is missing, not MCAP, or damaged.

    `path` is the file, `offset` the byte offset of the damage when known, `channel` the
    key of the message that could not be read when it is one message's fault.
    """

    def __init__(
        self,
        path: str | Path,
        problem: str,
        *,
        offset: int | None = None,
        channel: str | None = None,
    ) -> None:
        self.path = Path(path)
        self.problem = problem
        self.offset = offset
        self.channel = channel
        where = ""
        if offset is not None:
            where += f" at byte {offset}"
        if channel is not None:
            where += f" on channel {channel!r}"
        super().__init__(f"{self.path}{where}: {problem}")


class TruncatedRecording(RecordingError):
    """A file that ends inside a record (the writer was killed): `leafbot mcap recover` it."""


class MessageError(RecordingError):
    """A recorded message that does not decode: unknown type or a newer schema version."""


class OutputExists(RecorderError):
    """leafbot never overwrites a file: the output named already exists."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        super().__init__(f"{self.path} exists; leafbot never overwrites a file (pick another)")


class UsageError(RecorderError):
    """Arguments that cannot be used (a bad --grid, --remap or time range); says which."""
