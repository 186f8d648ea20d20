"""Errors of the bus layer."""

from __future__ import annotations


class BusError(Exception):
    """Root of every error raised by `leafbot.services.bus`."""


class BusConfigError(BusError):
    """A Zenoh configuration that cannot be loaded or opened."""


class RequestError(BusError):
    """A request that got no usable reply."""

    def __init__(self, key: str, problem: str) -> None:
        self.key = key
        self.problem = problem
        super().__init__(f"request on {key!r} failed: {problem}")


class RequestTimeout(RequestError):
    """No reply arrived within the timeout (nobody serves the key, or it is too slow)."""
