"""Read MCAP recordings back: `leafbot mcap info`."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .errors import RecorderError, RecordingError
from .reading import Recording, read_summary

__all__ = ["RecordingError", "attempts", "info", "info_command"]


def _channel_entry(ch, messages: int) -> dict:
    return {
        "topic": ch.topic,
        "messages": int(messages),
        "schema": ch.schema_name,
        "schema_encoding": ch.schema_encoding,
        "message_encoding": ch.message_encoding,
        "type": ch.type_name,
    }


def _from_summary(rec: Recording) -> dict | None:
    """Channels and times from the file's summary section (no message is read), if any."""
    got = read_summary(rec.path, with_metadata=True)
    if got is None or got[0].statistics is None:
        return None  # none, or damaged: fall back to reading the data section
    summary, meta = got
    st = summary.statistics
    channels = []
    for cid, ch in summary.channels.items():
        schema = summary.schemas.get(ch.schema_id)
        channels.append(
            {
                "topic": ch.topic,
                "messages": int(st.channel_message_counts.get(cid, 0)),
                "schema": schema.name if schema else "",
                "schema_encoding": schema.encoding if schema else "",
                "message_encoding": ch.message_encoding,
                "type": ch.metadata.get("type", schema.name if schema else ""),
            }
        )
    metadata: dict[str, list[dict[str, str]]] = {}
    for m in meta:
        metadata.setdefault(m.name, []).append(dict(m.metadata))
    return {
        "start_ns": st.message_start_time if st.message_count else None,
        "end_ns": st.message_end_time if st.message_count else None,
        "channels": channels,
        "metadata": metadata,
        "chunks": st.chunk_count,
        "complete": True,
    }


def info(path: str | Path) -> dict:
    """Channels (topic, messages, schema, rate), duration, size and metadata of a recording.

    A finished file is described from its summary; an unfinished one (a killed recorder) by
    reading it to its last complete chunk, with `complete: false` and the `damage` named.
    """
    with Recording(path) as rec:
        data = _from_summary(rec)
        if data is None:
            scan = rec.scan()
            metadata: dict[str, list[dict[str, str]]] = {}
            for m in rec.metadata:
                metadata.setdefault(m.name, []).append(dict(m.metadata))
            data = {
                "start_ns": scan.start_ns,
                "end_ns": scan.end_ns,
                "channels": [
                    _channel_entry(ch, scan.counts.get(cid, 0)) for cid, ch in rec.channels.items()
                ],
                "metadata": metadata,
                "complete": rec.finished,
            }
            if rec.damage is not None:
                data["damage"] = {"offset": rec.damage.offset, "problem": rec.damage.problem}
        size = rec.size_bytes
    start, end = data["start_ns"], data["end_ns"]
    duration_s = (end - start) / 1e9 if start is not None and end is not None else 0.0
    for c in data["channels"]:
        c["rate_hz"] = c["messages"] / duration_s if duration_s > 0 else 0.0
    data["channels"].sort(key=lambda c: c["topic"])
    return {
        "file": str(Path(path)),
        "size_bytes": size,
        "duration_s": duration_s,
        "messages": sum(c["messages"] for c in data["channels"]),
        **data,
        "attempts": len(data["metadata"].get("attempt", [])),
    }


def attempts(path: str | Path) -> list[dict[str, str]]:
    """The retrieval attempts recorded as metadata, in file order."""
    return info(path)["metadata"].get("attempt", [])


def info_command(path: str, as_json: bool = False) -> int:
    try:
        data = info(path)
    except RecorderError as exc:
        print(f"leafbot mcap info: {exc}", file=sys.stderr)
        return 1
    if as_json:
        print(json.dumps(data, indent=2))
        return 0
    print(f"file:      {data['file']}")
    print(f"size:      {data['size_bytes'] / 1e6:.1f} MB")
    print(f"duration:  {data['duration_s']:.1f} s")
    print(f"messages:  {data['messages']}")
    if not data["complete"]:
        dmg = data.get("damage") or {}
        print(f"complete:  no (read up to byte {dmg.get('offset')}: {dmg.get('problem', '')})")
    print(f"{'topic':<40}{'messages':>10}{'rate Hz':>10}  schema")
    for c in data["channels"]:
        print(f"{c['topic']:<40}{c['messages']:>10}{c['rate_hz']:>10.1f}  {c['schema']}")
    lb = data["metadata"].get("leafbot", [])
    if lb:
        m = lb[0]
        print(
            f"robot:     {m.get('robot', '')}  leafbot {m.get('leafbot_version', '')}"
            f"  commit {m.get('git_commit', '')[:12]}"
        )
    if data["attempts"]:
        print(f"attempts:  {data['attempts']} (replay one with --attempt N)")
    return 0
