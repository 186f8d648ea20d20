"""Read leafbot recordings record by record, knowing where every byte came from.

`Recording` walks an MCAP file itself (the `mcap` package parses each record), so that any
damage is reported with the file and the byte offset, a file cut short by a killed
recorder is read up to its last complete chunk (the damage is kept in
`Recording.damage`, not raised), and chunks outside a time range are skipped without
being decompressed. The recorder writes messages in receive order, so file order is log
time order.
"""

from __future__ import annotations

import io
import math
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import zenoh
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import breakup_chunk
from mcap.summary import Summary

from leafbot.schemas import DecodeError, codec
from leafbot.schemas.messages import Message

from .errors import MessageError, RecordingError, TruncatedRecording, UsageError

MAGIC = b"\x89MCAP0\r\n"


def summary_crc_ok(path: Path) -> bool:
    """Whether the summary section matches the footer's CRC32 (MCAP: of the bytes from the
    summary's start through the footer's summary_offset_start; 0: none was written)."""
    with path.open("rb") as f:
        f.seek(0, 2)
        size = f.tell()
        if size < 8 + 29 + 8:  # magic, footer, magic
            return False
        f.seek(size - 8 - 20)
        tail = f.read(20)  # summary_start u64, summary_offset_start u64, summary_crc u32
        start, crc = int.from_bytes(tail[:8], "little"), int.from_bytes(tail[16:], "little")
        if start == 0 or crc == 0:
            return True  # no summary, or no CRC to check it by
        if not 8 <= start <= size - 8 - 12:
            return False
        f.seek(start)
        return zlib.crc32(f.read(size - 12 - start)) == crc


def read_summary(path: Path, with_metadata: bool = False) -> tuple[Summary, list[Metadata]] | None:
    """The file's summary section (and, `with_metadata`, its metadata records) where it is
    there, intact and matches the footer's CRC; None otherwise (a file killed mid-write, a
    damaged or changed summary: only a walk of the data section can be trusted)."""
    try:
        if not summary_crc_ok(path):
            return None
        with path.open("rb") as f:
            reader = SeekingReader(f)
            summary = reader.get_summary()
            if summary is None:
                return None
            return summary, list(reader.iter_metadata()) if with_metadata else []
    except (McapError, ValueError, EOFError, OSError, KeyError, struct.error):
        # (a record length that runs past the end: the mcap reader's struct.error)
        return None


_RECORD_HEAD = struct.Struct("<BQ")


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.title().replace("_", "")
    except ValueError:
        return f"unknown (opcode 0x{opcode:02x})"


class KeyFilter:
    """Which keys pass: any of `keys` (all when empty) and none of `exclude` (Zenoh patterns)."""

    def __init__(self, keys: Iterable[str] | None = None, exclude: Iterable[str] | None = None):
        try:
            self._keys = [zenoh.KeyExpr(k) for k in keys or ()]
            self._exclude = [zenoh.KeyExpr(k) for k in exclude or ()]
        except zenoh.ZError as exc:
            raise UsageError(f"not a Zenoh key expression: {exc}") from exc
        self._cache: dict[str, bool] = {}

    def __call__(self, key: str) -> bool:
        hit = self._cache.get(key)
        if hit is None:
            try:
                ke = zenoh.KeyExpr(key)
            except zenoh.ZError:
                hit = not self._keys  # a channel that is not a key matches no pattern
            else:
                hit = (not self._keys or any(p.intersects(ke) for p in self._keys)) and not any(
                    p.intersects(ke) for p in self._exclude
                )
            self._cache[key] = hit
        return hit


@dataclass(frozen=True)
class ChannelInfo:
    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    type_name: str  # the leafbot message type recorded on it ("" if unknown)


@dataclass(frozen=True)
class Recorded:
    """One recorded message: its key, times and bytes, and the chunk it came from."""

    channel: ChannelInfo
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes
    offset: int  # byte offset of the record (the chunk) holding it

    @property
    def key(self) -> str:
        return self.channel.topic


@dataclass
class ScanResult:
    """Everything a full pass over a file found (for files without a usable summary)."""

    counts: dict[int, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None


class Recording:
    """An MCAP recording opened for reading (a context manager)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise RecordingError(self.path, "a folder, not a recording")
        if not self.path.is_file():
            raise RecordingError(self.path, "no such file")
        self.size_bytes = self.path.stat().st_size
        try:
            self._file: BinaryIO = self.path.open("rb")
        except OSError as exc:  # no permission
            raise RecordingError(self.path, f"cannot be read ({exc.strerror})") from exc
        head = self._file.read(len(MAGIC))
        if head != MAGIC:
            self._file.close()
            what = "an empty file" if not head else f"it starts with {head!r}"
            raise RecordingError(self.path, f"not an MCAP file ({what})", offset=0)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, ChannelInfo] = {}
        self.metadata: list[Metadata] = []
        #: The damage that ended the last pass early (a truncated tail), or None.
        self.damage: RecordingError | None = None
        #: Whether the last pass reached the footer (the file was finished properly).
        self.finished = False
        #: Corrupt chunks passed over by the last pass with `skip_corrupt` (recover).
        self.skipped: list[RecordingError] = []

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._file.close()

    # --- the record walk ---------------------------------------------------------------
    def _raw_records(self) -> Iterator[tuple[int, int, bytes]]:
        """(offset, opcode, body) of every top-level record; a cut-short tail sets `damage`."""
        f = self._file
        f.seek(len(MAGIC))
        self.damage = None
        self.finished = False
        while True:
            offset = f.tell()
            head = f.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                problem = (
                    "the file ends without a footer"
                    if not head
                    else "the file ends inside a record header"
                )
                self.damage = TruncatedRecording(
                    self.path,
                    f"{problem} (the writer did not finish it); everything before this "
                    "offset was read; `leafbot mcap recover` writes a finished copy",
                    offset=offset,
                )
                return
            opcode, length = _RECORD_HEAD.unpack(head)
            left = self.size_bytes - offset - _RECORD_HEAD.size
            if length > left:
                self.damage = TruncatedRecording(
                    self.path,
                    f"a {_opcode_name(opcode)} record of {length} bytes runs past the end of "
                    f"the file ({left} bytes left): the file was cut short; everything before "
                    "this offset was read; `leafbot mcap recover` writes a finished copy",
                    offset=offset,
                )
                return
            body = f.read(length)
            yield offset, opcode, body
            if opcode == Opcode.FOOTER:
                tail = f.read(len(MAGIC))
                if tail != MAGIC:
                    raise RecordingError(
                        self.path, "the footer is not followed by the MCAP magic", offset=f.tell()
                    )
                self.finished = True
                return

    def _parse(self, offset: int, opcode: int, body: bytes, cls: type) -> object:
        try:
            if cls is McapMessage:
                return McapMessage.read(ReadDataStream(io.BytesIO(body)), len(body))
            return cls.read(ReadDataStream(io.BytesIO(body)))
        except (McapError, struct.error, UnicodeDecodeError, ValueError) as exc:
            raise RecordingError(
                self.path, f"a corrupt {_opcode_name(opcode)} record ({exc!r})", offset=offset
            ) from exc

    def _chunk_records(self, offset: int, chunk: Chunk) -> list:
        try:
            return breakup_chunk(chunk, validate_crc=True)
        except (McapError, ValueError, struct.error, UnicodeDecodeError, zlib.error) as exc:
            raise RecordingError(
                self.path,
                f"a corrupt chunk ({exc}); the chunks before it are intact: "
                "`leafbot mcap recover` keeps them",
                offset=offset,
            ) from exc
        except Exception as exc:  # zstd / lz4 raise their own error types
            raise RecordingError(
                self.path, f"a chunk that does not decompress ({exc!r})", offset=offset
            ) from exc

    def _add_schema(self, s: Schema) -> None:
        self.schemas[s.id] = s

    def _add_channel(self, c: Channel) -> None:
        schema = self.schemas.get(c.schema_id)
        self.channels[c.id] = ChannelInfo(
            id=c.id,
            topic=c.topic,
            message_encoding=c.message_encoding,
            schema_name=schema.name if schema else "",
            schema_encoding=schema.encoding if schema else "",
            type_name=c.metadata.get("type") or (schema.name if schema else ""),
        )

    def _decoded(self, offset: int, opcode: int, body: bytes) -> tuple:
        """(offset, opcode, chunk, records | exception) for a chunk; other records as read."""
        if opcode != Opcode.CHUNK:
            return offset, opcode, body, None
        try:
            chunk = self._parse(offset, opcode, body, Chunk)
            return offset, opcode, chunk, self._chunk_records(offset, chunk)
        except RecordingError as exc:
            return offset, opcode, None, exc

    def _pipelined(self, workers: int) -> Iterator[tuple]:
        """`_decoded` of every record in file order, chunks decompressed on `workers`
        threads ahead of the reader (zstd and lz4 release the GIL)."""
        if workers <= 1:
            for item in self._raw_records():
                yield self._decoded(*item)
            return
        from collections import deque
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers, thread_name_prefix="mcap-chunk") as pool:
            pending: deque = deque()
            for item in self._raw_records():
                pending.append(pool.submit(self._decoded, *item))
                while len(pending) > 2 * workers:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()

    def records(
        self,
        start_ns: int | None = None,
        end_ns: int | None = None,
        skip_corrupt: bool = False,
        workers: int = 2,
    ) -> Iterator[tuple[int, object]]:
        """(offset, record) of schemas, channels, messages and metadata, in file order.

        Messages of chunks wholly outside [start_ns, end_ns] are passed over (the chunks
        are still decompressed: they hold the channel records). A corrupt chunk raises
        `RecordingError`, or with `skip_corrupt` is noted in `skipped` and passed over (the
        framing survives it).
        """
        self.skipped = []
        for offset, opcode, body, records in self._pipelined(workers):
            if opcode == Opcode.CHUNK:
                if isinstance(records, RecordingError):
                    if not skip_corrupt:
                        raise records
                    self.skipped.append(records)
                    continue
                chunk = body
                outside = (start_ns is not None and chunk.message_end_time < start_ns) or (
                    end_ns is not None and chunk.message_start_time > end_ns
                )
                for r in records:
                    if isinstance(r, Schema):
                        self._add_schema(r)
                    elif isinstance(r, Channel):
                        self._add_channel(r)
                    elif outside:
                        continue
                    yield offset, r
            elif opcode == Opcode.SCHEMA:
                s = self._parse(offset, opcode, body, Schema)
                self._add_schema(s)
                yield offset, s
            elif opcode == Opcode.CHANNEL:
                c = self._parse(offset, opcode, body, Channel)
                self._add_channel(c)
                yield offset, c
            elif opcode == Opcode.MESSAGE:
                yield offset, self._parse(offset, opcode, body, McapMessage)
            elif opcode == Opcode.METADATA:
                m = self._parse(offset, opcode, body, Metadata)
                self.metadata.append(m)
                yield offset, m
            elif opcode == Opcode.DATA_END:
                return  # the summary section follows: nothing more of the data

    def messages(
        self,
        keys: Iterable[str] | None = None,
        exclude: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
        skip_corrupt: bool = False,
    ) -> Iterator[Recorded]:
        """Recorded messages in file (log time) order, filtered by key and log time
        (`skip_corrupt`: past corrupt chunks, noted in `skipped`, as `records`)."""
        accept = KeyFilter(keys, exclude)
        self.metadata = []
        if skip_corrupt:
            # The channels of an intact summary first: a channel record lost in a corrupt
            # chunk is there too, and its messages in the chunks after it stand.
            got = read_summary(self.path)
            if got is not None:
                for s in got[0].schemas.values():
                    self._add_schema(s)
                for c in got[0].channels.values():
                    self._add_channel(c)
        orphans: dict[int, int] = {}  # channel id -> the offset of its first orphan
        for offset, r in self.records(start_ns, end_ns, skip_corrupt=skip_corrupt):
            if not isinstance(r, McapMessage):
                continue
            ch = self.channels.get(r.channel_id)
            if ch is None:
                if skip_corrupt:  # its channel record was in a chunk passed over
                    if r.channel_id not in orphans:
                        orphans[r.channel_id] = offset
                        self.skipped.append(RecordingError(
                            self.path,
                            f"messages on channel id {r.channel_id}, whose channel record "
                            "was lost (passed over)",
                            offset=offset,
                        ))  # fmt: skip
                    continue
                raise RecordingError(
                    self.path,
                    f"a message on channel id {r.channel_id}, which no channel record defines",
                    offset=offset,
                )
            if start_ns is not None and r.log_time < start_ns:
                continue
            if end_ns is not None and r.log_time > end_ns:
                continue
            if not accept(ch.topic):
                continue
            yield Recorded(ch, r.log_time, r.publish_time, r.sequence, r.data, offset)

    def scan(self) -> ScanResult:
        """Count every channel's messages and the time span by reading the whole file."""
        result = ScanResult()
        self.metadata = []
        for _, r in self.records():
            if isinstance(r, McapMessage):
                result.counts[r.channel_id] = result.counts.get(r.channel_id, 0) + 1
                t = r.log_time
                result.start_ns = t if result.start_ns is None else min(result.start_ns, t)
                result.end_ns = t if result.end_ns is None else max(result.end_ns, t)
        return result

    def metadata_named(self, name: str) -> list[dict[str, str]]:
        """Metadata records called `name` (read by the last full pass; runs one if none)."""
        if not self.metadata:
            for _ in self.records():
                pass
        return [dict(m.metadata) for m in self.metadata if m.name == name]


def decode_recorded(rec: Recorded, path: str | Path) -> Message:
    """The leafbot message in a recorded sample; `MessageError` names the file, chunk, key."""
    ch = rec.channel
    if ch.message_encoding != "msgpack":
        raise MessageError(
            path,
            f"message encoding {ch.message_encoding!r}, not msgpack: not a leafbot channel",
            offset=rec.offset,
            channel=ch.topic,
        )
    try:
        return codec.decode_any(rec.data, key=ch.topic)
    except DecodeError as exc:
        raise MessageError(
            path, exc.problem + f" ({exc.type_name})", offset=rec.offset, channel=ch.topic
        ) from exc


def parse_time(text: str, start_ns: int | None) -> int:
    """A time on the command line: seconds from the recording's start, or absolute UNIX ns.

    ``12.5`` is 12.5 s after the first message; a value above 1e15 is taken as UNIX ns.
    """
    try:
        value = float(text)
    except ValueError as exc:
        raise UsageError(f"time {text!r} is not a number of seconds") from exc
    if not math.isfinite(value):
        raise UsageError(f"time {text!r} is not a finite number of seconds")
    if value > 1e15:
        return int(value)
    if value < 0:
        raise UsageError(f"time {text!r} is negative")
    return int(start_ns or 0) + int(value * 1e9)
