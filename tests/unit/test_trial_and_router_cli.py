"""`leafbot trial`'s reading of a trial's end, and where `leafbot router` listens."""

from __future__ import annotations

from pathlib import Path

import pytest

from leafbot.commands.trial import _stopped, ended_badly
from leafbot.router import DEFAULT_LISTEN, listen_endpoints, router_settings, run_router

ZENOH_DIR = Path(__file__).resolve().parents[2] / "config" / "zenoh"


def test_a_trial_is_over_at_an_e_stop_or_a_reset_but_not_at_idle_after_done() -> None:
    assert _stopped(None) == ""
    assert _stopped(("APPROACH", "E-STOP")).startswith("e-stop")
    assert _stopped(("PAUSED", "IDLE")) == "reset" and _stopped(("FAULT", "IDLE")) == "reset"
    assert _stopped(("DONE", "IDLE")) == ""  # a trial's own end: its summary comes
    assert _stopped(("CHECK", "FAULT")) == ""  # a fault may resume: follow on
    assert ended_badly("fault: lost arm") and ended_badly("fault: estop")
    assert ended_badly("fault: lost link; then e-stop")
    assert not ended_badly("leaf cut") and not ended_badly("queue empty")


def test_the_router_listens_where_its_file_says_else_on_loopback(tmp_path: Path) -> None:
    secure = str(ZENOH_DIR / "robot-router-secure.json5")
    assert listen_endpoints(router_settings(None, secure)) == [
        "tls/0.0.0.0:7443",
        "tcp/127.0.0.1:7447",
    ]
    assert listen_endpoints(router_settings(["tcp/127.0.0.1:7000"], secure)) == [
        "tcp/127.0.0.1:7000"
    ]
    # a file that names no endpoints (or none at all): loopback, not Zenoh's default for a
    # router (tcp/[::]:7447, every interface)
    for i, text in enumerate(['{ mode: "router" }', "{ listen: { endpoints: [] } }"]):
        path = tmp_path / f"r{i}.json5"
        path.write_text(text)
        assert listen_endpoints(router_settings(None, str(path))) == [DEFAULT_LISTEN]
    assert listen_endpoints(router_settings(None, None)) == [DEFAULT_LISTEN]


def test_a_router_that_cannot_start_says_why_and_exits_2(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    assert run_router(None, str(tmp_path / "missing.json5")) == 2
    assert "missing.json5 does not exist" in capfd.readouterr().err
