"""Read MCAP recordings back: `leafbot mcap info`."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader


class RecordingError(Exception):
    """A file that is missing, not MCAP, or damaged; the message names the file and problem."""


def info(path: str | Path) -> dict:
    """Channels (topic, messages, schema, rate), duration, size and metadata of a recording."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    try:
        with path.open("rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            channels: dict[int, dict] = {}
            start = end = None
            metadata: dict[str, list[dict[str, str]]] = {}
            if summary is not None and summary.statistics is not None:
                st = summary.statistics
                start, end = st.message_start_time, st.message_end_time
                for cid, ch in summary.channels.items():
                    schema = summary.schemas.get(ch.schema_id)
                    channels[cid] = {
                        "topic": ch.topic,
                        "messages": int(st.channel_message_counts.get(cid, 0)),
                        "schema": schema.name if schema else "",
                        "message_encoding": ch.message_encoding,
                    }
                for m in reader.iter_metadata():
                    metadata.setdefault(m.name, []).append(dict(m.metadata))
            else:  # no summary (an unfinished file): count by reading every message
                for schema, ch, msg in reader.iter_messages():
                    c = channels.setdefault(
                        ch.id,
                        {
                            "topic": ch.topic,
                            "messages": 0,
                            "schema": schema.name if schema else "",
                            "message_encoding": ch.message_encoding,
                        },
                    )
                    c["messages"] += 1
                    start = msg.log_time if start is None else min(start, msg.log_time)
                    end = msg.log_time if end is None else max(end, msg.log_time)
    except (McapError, ValueError, EOFError, OSError) as exc:
        raise RecordingError(f"{path}: not a readable MCAP file ({exc})") from exc
    duration_s = (end - start) / 1e9 if start is not None and end is not None else 0.0
    for c in channels.values():
        c["rate_hz"] = c["messages"] / duration_s if duration_s > 0 else 0.0
    return {
        "file": str(path),
        "size_bytes": path.stat().st_size,
        "duration_s": duration_s,
        "start_ns": start,
        "end_ns": end,
        "messages": sum(c["messages"] for c in channels.values()),
        "channels": sorted(channels.values(), key=lambda c: c["topic"]),
        "metadata": metadata,
    }


def info_command(path: str, as_json: bool = False) -> int:
    try:
        data = info(path)
    except RecordingError as exc:
        print(f"leafbot mcap info: {exc}", file=sys.stderr)
        return 1
    if as_json:
        print(json.dumps(data, indent=2))
        return 0
    print(f"file:      {data['file']}")
    print(f"size:      {data['size_bytes'] / 1e6:.1f} MB")
    print(f"duration:  {data['duration_s']:.1f} s")
    print(f"messages:  {data['messages']}")
    print(f"{'topic':<40}{'messages':>10}{'rate Hz':>10}  schema")
    for c in data["channels"]:
        print(f"{c['topic']:<40}{c['messages']:>10}{c['rate_hz']:>10.1f}  {c['schema']}")
    attempts = data["metadata"].get("attempt", [])
    if attempts:
        print(f"attempts:  {len(attempts)}")
    return 0
