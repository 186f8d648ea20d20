from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def leafbot_cmd() -> list[str]:
    """The `leafbot` command of this checkout's interpreter."""
    return [sys.executable, "-m", "leafbot"]


@pytest.fixture
def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    return env
