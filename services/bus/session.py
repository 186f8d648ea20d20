"""Open a Zenoh session from a standard Zenoh JSON5 config plus leafbot's overrides."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from .errors import BusConfigError

MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class ZenohSettings:
    """What leafbot sets on top of a Zenoh config file (every field optional).

    `config_file` is a standard Zenoh JSON5 file (see ``config/zenoh/``); the other fields
    override it. Multicast scouting is off unless asked for, so that a service only talks to
    the endpoints it was given.
    """

    config_file: str = ""
    mode: str = ""
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    extra: dict[str, object] = field(default_factory=dict)  # JSON5 path -> value

    def __post_init__(self) -> None:
        if self.mode and self.mode not in MODES:
            raise BusConfigError(f"zenoh mode {self.mode!r} is not one of {MODES}")
        for ep in (*self.connect, *self.listen):
            if "/" not in ep:
                raise BusConfigError(f"zenoh endpoint {ep!r} is not of the form proto/address")


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """Build the `zenoh.Config` for these settings (file first, then overrides)."""
    if settings.config_file:
        path = Path(settings.config_file)
        if not path.is_file():
            raise BusConfigError(f"zenoh config file {path} does not exist")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own ZError for bad JSON5
            raise BusConfigError(f"zenoh config file {path} is not valid: {exc}") from exc
    else:
        conf = zenoh.Config()
    try:
        if settings.mode:
            conf.insert_json5("mode", json.dumps(settings.mode))
        if settings.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
        if settings.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
        for path, value in settings.extra.items():
            conf.insert_json5(path, json.dumps(value))
    except Exception as exc:
        raise BusConfigError(f"cannot apply zenoh settings {settings}: {exc}") from exc
    return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a session; a refused or unreachable endpoint is a `BusConfigError` saying which."""
    conf = zenoh_config(settings)
    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise BusConfigError(
            f"cannot open a zenoh session (mode={settings.mode or 'from file'}, "
            f"connect={list(settings.connect)}, listen={list(settings.listen)}): {exc}"
        ) from exc
