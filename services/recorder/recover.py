"""`leafbot mcap recover`: a finished copy of an unfinished or damaged recording.

A recorder killed with SIGKILL leaves its file without the last chunk, the summary and the
footer. Every record up to the damage is intact (the chunk CRCs say so); recovery copies
schemas, channels, messages and metadata into a new, finished file with a summary and
index. Corrupt chunks in the middle are passed over and named; the input is never changed.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Channel, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.writer import CompressionType, Writer

from .errors import OutputExists, RecorderError, RecordingError
from .reading import Recording, read_summary
from .writer import PROFILE


@dataclass
class RecoverResult:
    out: Path
    messages: int = 0
    channels: int = 0
    metadata: int = 0
    finished_input: bool = False
    damage: RecordingError | None = None
    skipped: list[RecordingError] = field(default_factory=list)
    orphans: int = 0  # messages whose channel record was lost


def default_output(path: Path) -> Path:
    return path.with_name(f"{path.stem}.recovered{path.suffix or '.mcap'}")


def recover(path: str | Path, out: str | Path | None = None) -> RecoverResult:
    """Copy everything readable of `path` into a new finished MCAP file `out`."""
    path = Path(path)
    out = Path(out) if out is not None else default_output(path)
    if out.exists():
        raise OutputExists(out)
    if out.resolve() == path.resolve():
        raise OutputExists(out)
    result = RecoverResult(out)
    with Recording(path) as rec, out.open("xb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library="leafbot mcap recover")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        try:
            # The summary's schemas and channels first, where it is intact: a channel record
            # lost in a damaged chunk is there too, and its messages in later chunks live.
            got = read_summary(path)
            for r in [*got[0].schemas.values(), *got[0].channels.values()] if got else []:
                _register(w, r, schema_ids, channel_ids, result)
            for _, r in rec.records(skip_corrupt=True):
                if isinstance(r, Schema | Channel):
                    _register(w, r, schema_ids, channel_ids, result)
                elif isinstance(r, McapMessage):
                    cid = channel_ids.get(r.channel_id)
                    if cid is None:
                        result.orphans += 1
                        continue
                    w.add_message(cid, r.log_time, r.data, r.publish_time, r.sequence)
                    result.messages += 1
                elif isinstance(r, Metadata):
                    w.add_metadata(r.name, dict(r.metadata))
                    result.metadata += 1
        finally:
            w.add_metadata(
                "recovered",
                {
                    "from": str(path),
                    "damage": str(rec.damage or ""),
                    "skipped": str(len(rec.skipped)),
                },
            )
            w.finish()
        result.finished_input = rec.finished
        result.damage = rec.damage
        result.skipped = list(rec.skipped)
    return result


def _register(
    w: Writer,
    r: Schema | Channel,
    schema_ids: dict[int, int],
    channel_ids: dict[int, int],
    result: RecoverResult,
) -> None:
    """Register a schema or a channel in the output once (by its id in the input)."""
    if isinstance(r, Schema):
        if r.id not in schema_ids:
            schema_ids[r.id] = w.register_schema(r.name, r.encoding, r.data)
    elif r.id not in channel_ids:
        channel_ids[r.id] = w.register_channel(
            r.topic, r.message_encoding, schema_ids.get(r.schema_id, 0), r.metadata
        )
        result.channels += 1


def recover_command(path: str, out: str | None = None) -> int:
    try:
        r = recover(path, out)
    except RecorderError as exc:
        print(f"leafbot mcap recover: {exc}", file=sys.stderr)
        return 1
    if r.finished_input and not r.skipped:
        print(f"{path} was finished and intact; copied it anyway")
    if r.damage is not None:
        print(f"damage: {r.damage}")
    for s in r.skipped:
        print(f"skipped: {s}")
    if r.orphans:
        print(f"dropped {r.orphans} messages whose channel record was lost")
    print(
        f"recovered {r.messages} messages on {r.channels} channels and {r.metadata} metadata "
        f"records into {r.out}"
    )
    return 0
