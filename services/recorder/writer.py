"""Write bus traffic to MCAP: one channel per key, msgpack messages, JSON Schemas.

`SessionWriter` is the recorder's core: it takes (key, payload, receive time) and needs no
Zenoh. The publish time of each message is its header stamp; the log time is when the
recorder received it. Chunks are compressed (lz4 by default, or zstd) and flushed to disk as they
fill, so a recorder killed with SIGKILL leaves a file readable up to its last chunk.

With `split_size_bytes` or `split_duration_s` set, the session is written as a series of
files: the first at `path`, the next ones beside it as ``<stem>_001.mcap``, ... Each part
is a complete MCAP file with its own schemas, channels and `leafbot` metadata (with the
part number), so every part can be replayed or inspected on its own.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import BinaryIO

import msgspec
from mcap.writer import CompressionType, Writer

from leafbot import __version__
from leafbot.schemas import Header, keys
from leafbot.schemas.codec import message_type_by_name
from leafbot.schemas.jsonschema_gen import schema_for

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
PROFILE = "leafbot"

COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


class _Head(msgspec.Struct):
    """Just what the recorder reads of a message: its type and header (the rest is skipped)."""

    type: str = ""
    header: Header | None = None


_head_decoder = msgspec.msgpack.Decoder(_Head)


def git_commit(repo: Path | None = None) -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=repo or Path(__file__).resolve().parents[2],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class SessionWriter:
    """An open MCAP file being written; use as a context manager."""

    def __init__(
        self,
        path: str | Path,
        *,
        robot: str = keys.DEFAULT_ROBOT,
        compression: str = "lz4",
        chunk_size_bytes: int = 4 * 1024 * 1024,
        config: dict | None = None,
        split_size_bytes: int = 0,
        split_duration_s: float = 0.0,
    ) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists; leafbot never overwrites a recording")
        if compression not in COMPRESSION:
            raise ValueError(f"compression {compression!r} is not one of {sorted(COMPRESSION)}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._compression = COMPRESSION[compression]
        self._chunk_size = chunk_size_bytes
        self.split_size_bytes = int(split_size_bytes)
        self.split_duration_ns = int(split_duration_s * 1e9)
        self._meta = {
            "robot": robot,
            "leafbot_version": __version__,
            "git_commit": git_commit(),
            "config": json.dumps(config or {}, sort_keys=True),
        }
        #: Every file written so far, in order (one unless the session is split).
        self.paths: list[Path] = []
        self.messages = 0
        self.bytes = 0
        self.undecodable = 0
        self._closed = False
        self._open_part(self.path)

    def _part_path(self, index: int) -> Path:
        while True:
            p = self.path.with_name(f"{self.path.stem}_{index:03d}{self.path.suffix}")
            if not p.exists():
                return p
            index += 1

    def _open_part(self, path: Path) -> None:
        self._file: BinaryIO = path.open("xb")
        self._writer = Writer(
            self._file, chunk_size=self._chunk_size, compression=self._compression
        )
        self._writer.start(profile=PROFILE, library=f"leafbot {__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._part_start_ns: int | None = None
        meta = dict(self._meta, part=str(len(self.paths)))
        if self.paths:
            meta["previous_part"] = self.paths[-1].name
        self.paths.append(path)
        self._writer.add_metadata("leafbot", meta)

    def _maybe_split(self, receive_ns: int) -> None:
        if self._part_start_ns is None:
            self._part_start_ns = receive_ns
            return
        by_size = self.split_size_bytes and self._file.tell() >= self.split_size_bytes
        by_time = (
            self.split_duration_ns and receive_ns - self._part_start_ns >= self.split_duration_ns
        )
        if by_size or by_time:
            self._writer.finish()
            self._file.close()
            self._open_part(self._part_path(len(self.paths)))
            self._part_start_ns = receive_ns

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _schema_id(self, type_name: str) -> int:
        if type_name in self._schemas:
            return self._schemas[type_name]
        try:
            data = json.dumps(schema_for(message_type_by_name(type_name))).encode()
            sid = self._writer.register_schema(type_name, SCHEMA_ENCODING, data)
        except KeyError:
            sid = 0  # an unknown type: the channel is recorded without a schema
        self._schemas[type_name] = sid
        return sid

    def _channel_id(self, key: str, type_name: str) -> int:
        cid = self._channels.get(key)
        if cid is None:
            known = keys.type_for_key(key)
            name = known.__name__ if known else type_name
            sid = self._schema_id(name) if name else 0
            cid = self._writer.register_channel(key, MESSAGE_ENCODING, sid, {"type": name})
            self._channels[key] = cid
            self._seq[key] = 0
        return cid

    def write(self, key: str, payload: bytes, receive_ns: int) -> None:
        """Record one message. Bytes that are not a leafbot message are kept all the same."""
        try:
            head = _head_decoder.decode(payload)
            type_name, publish_ns = head.type, head.header.stamp_ns if head.header else receive_ns
        except (msgspec.DecodeError, msgspec.ValidationError):
            self.undecodable += 1
            type_name, publish_ns = "", receive_ns
        if self.split_size_bytes or self.split_duration_ns or self._part_start_ns is None:
            self._maybe_split(receive_ns)
        cid = self._channel_id(key, type_name)
        self._seq[key] += 1
        self._writer.add_message(cid, receive_ns, payload, max(0, publish_ns), self._seq[key])
        self.messages += 1
        self.bytes += len(payload)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        self._file.close()
