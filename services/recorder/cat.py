"""`leafbot mcap cat`: recorded msgpack messages decoded, as text or JSON lines.

The official MCAP tool cannot decode msgpack; this can. Arrays (depth images) are shown as
their dtype, shape and byte count unless `arrays="base64"` asks for the bytes.
"""

from __future__ import annotations

import base64
import json
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Literal

import msgspec

from .errors import MessageError, RecorderError
from .reading import Recorded, Recording, decode_recorded, parse_time

ArrayMode = Literal["summary", "base64"]


def to_jsonable(value: object, arrays: ArrayMode = "summary") -> object:
    """A decoded message as JSON-ready builtins; bytes per `arrays`."""
    raw = msgspec.to_builtins(value, builtin_types=(bytes,))

    def walk(v: object) -> object:
        if isinstance(v, bytes):
            return {"bytes": len(v)} if arrays == "summary" else base64.b64encode(v).decode()
        if isinstance(v, dict):
            return {k: walk(x) for k, x in v.items()}
        if isinstance(v, list):
            return [walk(x) for x in v]
        return v

    return walk(raw)


def record_to_json(rec: Recorded, path: str | Path, arrays: ArrayMode = "summary") -> dict:
    return {
        "key": rec.key,
        "log_time_ns": rec.log_time_ns,
        "publish_time_ns": rec.publish_time_ns,
        "sequence": rec.sequence,
        "type": rec.channel.type_name,
        "message": to_jsonable(decode_recorded(rec, path), arrays),
    }


def iter_json(
    path: str | Path,
    keys: Iterable[str] | None = None,
    exclude: Iterable[str] | None = None,
    start: str | None = None,
    end: str | None = None,
    arrays: ArrayMode = "summary",
    errors: list[MessageError] | None = None,
) -> Iterator[dict]:
    """Every matching message as a JSON-ready dict; undecodable ones go to `errors`.

    With `errors` None an undecodable message raises `MessageError` (naming the file,
    chunk offset and channel); with a list it is appended there and the walk goes on.
    """
    with Recording(path) as rec:
        first = _first_log_time(rec) if (start or end) else None
        t0 = parse_time(start, first) if start else None
        t1 = parse_time(end, first) if end else None
        # (with `errors`: past a corrupt chunk too, each one noted there)
        for r in rec.messages(keys, exclude, t0, t1, skip_corrupt=errors is not None):
            try:
                yield record_to_json(r, path, arrays)
            except MessageError as exc:
                if errors is None:
                    raise
                errors.append(exc)
        if errors is not None:
            errors.extend(rec.skipped)
        if rec.damage is not None and errors is not None:
            errors.append(rec.damage)


def _first_log_time(rec: Recording) -> int | None:
    for r in rec.messages():
        return r.log_time_ns
    return None


def cat_command(
    path: str,
    keys: list[str] | None,
    exclude: list[str] | None = None,
    as_json: bool = False,
    start: str | None = None,
    end: str | None = None,
    limit: int | None = None,
    arrays: ArrayMode = "summary",
    out: IO[str] | None = None,
) -> int:
    out = out or sys.stdout
    errors: list = []
    count = 0
    t_first: int | None = None
    try:
        for d in iter_json(path, keys, exclude, start, end, arrays, errors):
            if limit is not None and count >= limit:
                break
            count += 1
            if as_json:
                out.write(json.dumps(d, separators=(",", ":")) + "\n")
            else:
                t_first = d["log_time_ns"] if t_first is None else t_first
                body = json.dumps(d["message"], separators=(",", ":"))
                if len(body) > 160:
                    body = body[:157] + "..."
                t = (d["log_time_ns"] - t_first) / 1e9
                out.write(f"{t:10.3f}  {d['key']:<36} {d['type']:<18} {body}\n")
    except BrokenPipeError:
        return 0
    except RecorderError as exc:
        print(f"leafbot mcap cat: {exc}", file=sys.stderr)
        return 1
    for exc in errors[:20]:
        print(f"leafbot mcap cat: {exc}", file=sys.stderr)
    if len(errors) > 20:
        print(f"leafbot mcap cat: ... {len(errors) - 20} more", file=sys.stderr)
    return 1 if errors else 0
