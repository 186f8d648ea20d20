"""A Zenoh router in a Python process: `leafbot router` and the demo's embedded router."""

from __future__ import annotations

import dataclasses
import json
import logging
import signal
import threading
from collections.abc import Sequence

import zenoh

from leafbot.services.bus import BusError, ZenohSettings, open_session
from leafbot.services.bus.session import zenoh_config

log = logging.getLogger("leafbot.router")

#: Where `leafbot router` listens when neither --listen nor its config file says.
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def router_settings(
    listen: str | Sequence[str] | None, config_file: str | None = None
) -> ZenohSettings:
    """A router's settings: multicast scouting off; listening on `listen` (one endpoint
    or several), else on the config file's own `listen.endpoints`, else on DEFAULT_LISTEN
    (loopback: not Zenoh's default for a router, every interface)."""
    endpoints = (listen,) if isinstance(listen, str) else tuple(listen or ())
    settings = ZenohSettings(config_file=config_file or "", mode="router", listen=endpoints)
    if not endpoints and not _file_lists_endpoints(settings):
        settings = dataclasses.replace(settings, listen=(DEFAULT_LISTEN,))
    return settings


def _file_lists_endpoints(settings: ZenohSettings) -> bool:
    """Whether the config file names endpoints to listen on (Zenoh's own default, where
    it names none, does not count)."""
    if not settings.config_file:
        return False
    default = zenoh_config(ZenohSettings(mode="router")).get_json("listen/endpoints")
    found = zenoh_config(settings).get_json("listen/endpoints")
    return found != default and bool(_endpoints_of(found))


def _endpoints_of(value_json: str) -> list[str]:
    """A config's `listen/endpoints` (a list, or a map of lists by mode) as a list."""
    value = json.loads(value_json)
    return list(value.get("router", [])) if isinstance(value, dict) else list(value)


def open_router(
    listen: str | Sequence[str] | None, config_file: str | None = None
) -> zenoh.Session:
    """A router session (see `router_settings`)."""
    return open_session(router_settings(listen, config_file))


def listen_endpoints(settings: ZenohSettings) -> list[str]:
    """The endpoints a router with these settings listens on."""
    return _endpoints_of(zenoh_config(settings).get_json("listen/endpoints"))


def run_router(listen: Sequence[str] | None, config_file: str | None = None) -> int:
    from leafbot.runtime import setup_logging

    setup_logging("info", "router")
    stop = threading.Event()
    # (before the session opens: a stop while it opens is not lost)
    previous = [signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)]
    try:
        settings = router_settings(listen, config_file)
        session = open_session(settings)
    except BusError as exc:  # a missing or bad file, a port in use, a bad endpoint
        log.error("%s", exc)
        for s, handler in zip((signal.SIGINT, signal.SIGTERM), previous, strict=True):
            signal.signal(s, handler)
        return 2
    log.info(
        "zenoh router %s listening on %s", session.zid(), ", ".join(listen_endpoints(settings))
    )
    stop.wait()
    session.close()
    return 0
