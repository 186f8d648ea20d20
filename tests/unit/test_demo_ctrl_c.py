"""The demo's Ctrl-C: the e-stop goes out at once from its own thread, once, and a
KeyboardInterrupt that something swallowed is raised again by the demo's waits."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time

import pytest

from leafbot.demo import CtrlC


def test_the_handler_sends_the_estop_from_a_thread_once_and_raises() -> None:
    ctrl_c = CtrlC()
    sent: list[str] = []
    release = threading.Event()

    def estop() -> None:
        sent.append(threading.current_thread().name)
        release.wait(2.0)  # a slow reply must not hold the main thread

    ctrl_c.estop = estop
    with pytest.raises(KeyboardInterrupt):
        ctrl_c.handle(signal.SIGINT, None)
    # back on the main thread while the e-stop still waits for its (slow) reply
    assert ctrl_c._sender is not None and ctrl_c._sender.is_alive() and not release.is_set()
    ctrl_c.handle(signal.SIGINT, None)  # a second Ctrl-C: no second e-stop, and no raise
    release.set()
    ctrl_c.wait_sent(2.0)
    assert sent == ["estop"]
    assert ctrl_c.pressed.is_set()


def test_a_swallowed_interrupt_is_raised_again_by_check() -> None:
    ctrl_c = CtrlC()
    ctrl_c.check()  # not pressed: nothing
    with contextlib.suppress(KeyboardInterrupt):  # what a finalizer does with it
        ctrl_c.handle(signal.SIGINT, None)
    with pytest.raises(KeyboardInterrupt):
        ctrl_c.check()


def test_a_real_sigint_reaches_the_handler_and_the_estop() -> None:
    ctrl_c = CtrlC()
    sent = threading.Event()
    ctrl_c.estop = sent.set
    previous = signal.signal(signal.SIGINT, ctrl_c.handle)
    try:
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(2.0)  # interrupted long before this ends
        assert sent.wait(1.0)
    finally:
        signal.signal(signal.SIGINT, previous)


def test_without_a_bus_there_is_nothing_to_send() -> None:
    ctrl_c = CtrlC()
    with pytest.raises(KeyboardInterrupt):
        ctrl_c.handle(signal.SIGINT, None)
    ctrl_c.wait_sent(0.1)  # no sender: returns at once
    assert ctrl_c.pressed.is_set()
    assert ctrl_c._sender is None  # no thread was started to send it


def test_the_demos_waits_raise_a_swallowed_interrupt_again() -> None:
    from leafbot.demo import Conductor

    class Bus:  # what Conductor subscribes with, and nothing more
        def watch_alive(self, callback) -> None: ...
        def subscribe(self, key, kind, callback) -> None: ...

    ctrl_c = CtrlC()
    conductor = Conductor(Bus(), ctrl_c)  # type: ignore[arg-type]
    assert conductor.take_retreats(wait_s=0.0) == []
    with contextlib.suppress(KeyboardInterrupt):
        ctrl_c.handle(signal.SIGINT, None)
    with pytest.raises(KeyboardInterrupt):
        conductor.take_retreats({1}, wait_s=5.0)  # would wait 5 s for a way back
