"""Fixtures shared by the integration tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from leafbot.demo import free_port
from leafbot.router import open_router


@pytest.fixture
def router() -> Iterator[str]:
    """An in-process Zenoh router on a free loopback port; yields its endpoint."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    session = open_router(ep)
    yield ep
    session.close()
