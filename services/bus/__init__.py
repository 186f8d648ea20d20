"""Zenoh session, typed pub/sub, request/reply and liveliness for every service."""

from .bus import Bus, BusStats, Latest, RecentAnswers, TypedPublisher
from .errors import BusConfigError, BusError, RequestError, RequestTimeout
from .session import ZenohSettings, open_session, zenoh_config

__all__ = [
    "Bus",
    "BusConfigError",
    "BusError",
    "BusStats",
    "Latest",
    "RecentAnswers",
    "RequestError",
    "RequestTimeout",
    "TypedPublisher",
    "ZenohSettings",
    "open_session",
    "zenoh_config",
]
