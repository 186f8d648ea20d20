"""A Zenoh router in a Python process: `leafbot router` and the demo's embedded router."""

from __future__ import annotations

import logging
import signal
import threading

import zenoh

from leafbot.services.bus import ZenohSettings, open_session

log = logging.getLogger("leafbot.router")


def open_router(listen: str, config_file: str | None = None) -> zenoh.Session:
    """A router session listening on `listen` (multicast scouting off)."""
    return open_session(
        ZenohSettings(config_file=config_file or "", mode="router", listen=(listen,))
    )


def run_router(listen: str, config_file: str | None = None) -> int:
    from leafbot.runtime import setup_logging

    setup_logging("info", "router")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_router(listen, config_file)
    log.info("zenoh router %s listening on %s", session.zid(), listen)
    stop.wait()
    session.close()
    return 0
