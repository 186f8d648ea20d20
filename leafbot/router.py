"""A Zenoh router in a Python process: `leafbot router` and the demo's embedded router."""

from __future__ import annotations

import json
import logging
import signal
import threading
from collections.abc import Sequence

import zenoh

from leafbot.services.bus import ZenohSettings, open_session
from leafbot.services.bus.session import zenoh_config

log = logging.getLogger("leafbot.router")

#: Where `leafbot router` listens when neither --listen nor its config file says.
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def router_settings(
    listen: str | Sequence[str] | None, config_file: str | None = None
) -> ZenohSettings:
    """A router's settings: multicast scouting off; listening on `listen` (one endpoint
    or several), else on the config file's `listen.endpoints`, else on DEFAULT_LISTEN."""
    endpoints = (listen,) if isinstance(listen, str) else tuple(listen or ())
    if not endpoints and not config_file:
        endpoints = (DEFAULT_LISTEN,)
    return ZenohSettings(config_file=config_file or "", mode="router", listen=endpoints)


def open_router(
    listen: str | Sequence[str] | None, config_file: str | None = None
) -> zenoh.Session:
    """A router session (see `router_settings`)."""
    return open_session(router_settings(listen, config_file))


def listen_endpoints(settings: ZenohSettings) -> list[str]:
    """The endpoints a router with these settings listens on."""
    value = json.loads(zenoh_config(settings).get_json("listen/endpoints"))
    return value.get("router", []) if isinstance(value, dict) else list(value)


def run_router(listen: Sequence[str] | None, config_file: str | None = None) -> int:
    from leafbot.runtime import setup_logging

    setup_logging("info", "router")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    settings = router_settings(listen, config_file)
    session = open_session(settings)
    log.info(
        "zenoh router %s listening on %s", session.zid(), ", ".join(listen_endpoints(settings))
    )
    stop.wait()
    session.close()
    return 0
