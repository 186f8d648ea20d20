"""The services' rate loop: a step that raises costs that step, not the service."""

from __future__ import annotations

import logging
import threading

import pytest

from leafbot.runtime import RateLoop


def test_a_failing_step_is_logged_and_the_loop_goes_on(caplog) -> None:
    stop = threading.Event()
    calls: list[int] = []

    def tick() -> None:
        calls.append(len(calls))
        if len(calls) in (2, 3):
            raise IndexError("a defect in one step")
        if len(calls) == 6:
            stop.set()

    loop = RateLoop(1000.0, stop)
    with caplog.at_level(logging.INFO, logger="leafbot"):
        loop.run(tick)
    assert len(calls) == 6 and loop.failures == 2
    failed = [r for r in caplog.records if "failed" in r.getMessage()]
    assert len(failed) == 1 and failed[0].exc_info is not None  # the first of the run, traced
    assert any("works again after 2 failures" in r.getMessage() for r in caplog.records)


def test_system_exit_still_ends_the_loop() -> None:
    def tick() -> None:
        raise SystemExit(2)

    with pytest.raises(SystemExit):
        RateLoop(1000.0, threading.Event()).run(tick)


def test_a_step_that_always_fails_ends_the_loop_after_give_up_s(caplog) -> None:
    def tick() -> None:
        raise RuntimeError("the device is gone for good")

    loop = RateLoop(200.0, threading.Event(), give_up_s=0.2)
    with caplog.at_level(logging.ERROR, logger="leafbot"), pytest.raises(RuntimeError):
        loop.run(tick)
    assert loop.failures > 10
    assert any("giving up" in r.getMessage() for r in caplog.records)
