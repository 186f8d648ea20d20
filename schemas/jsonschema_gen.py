"""JSON Schemas generated from the message definitions (`make schemas`).

The files under ``schemas/jsonschema/`` are committed; a test fails when they are stale.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import msgspec

from .messages import ALL_MESSAGES, Message

SCHEMA_DIR = Path(__file__).resolve().parent / "jsonschema"


def schema_for(message_type: type[Message]) -> dict:
    """The JSON Schema (draft 2020-12) of one message type, self-contained."""
    schema = msgspec.json.schema(message_type)
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = message_type.__name__
    return schema


def schema_text(message_type: type[Message]) -> str:
    return json.dumps(schema_for(message_type), indent=2, sort_keys=True) + "\n"


def write_all(directory: Path = SCHEMA_DIR) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for t in ALL_MESSAGES:
        path = directory / f"{t.__name__}.json"
        path.write_text(schema_text(t))
        written.append(path)
    return written


def stale(directory: Path = SCHEMA_DIR) -> list[str]:
    """Names of message types whose committed schema differs from the code (or is missing)."""
    out = []
    for t in ALL_MESSAGES:
        path = directory / f"{t.__name__}.json"
        if not path.exists() or path.read_text() != schema_text(t):
            out.append(t.__name__)
    return out


if __name__ == "__main__":
    for p in write_all():
        print(p)
    sys.exit(0)
