"""The services' rate loop: a step that raises costs that step, not the service; a loop
whose steps keep failing ends; failures are logged, but not once per tick."""

from __future__ import annotations

import logging
import threading

import pytest

from leafbot.runtime import RateLoop


def _records(caplog, text: str) -> list[logging.LogRecord]:
    return [r for r in caplog.records if text in r.getMessage()]


def test_a_failing_step_is_logged_and_the_loop_goes_on(caplog) -> None:
    stop = threading.Event()
    calls: list[int] = []
    actions: list[str] = []

    def tick() -> None:
        calls.append(len(calls))
        if len(calls) in (2, 3, 5):
            raise IndexError("a defect in one step")
        if len(calls) == 6:
            stop.set()

    loop = RateLoop(1000.0, stop, on_failure=lambda exc: actions.append(str(exc)))
    with caplog.at_level(logging.INFO, logger="leafbot"):
        loop.run(tick)
    assert len(calls) == 6 and loop.failures == 3
    # the safety action at the first failure of each run of them
    assert actions == ["a defect in one step"] * 2
    failed = _records(caplog, "failed")
    assert len(failed) == 1 and failed[0].exc_info is not None  # one traceback per 5 s
    assert len(_records(caplog, "works again after 2 failures")) == 1


def test_intermittent_failures_neither_flood_the_log_nor_end_the_loop(caplog) -> None:
    stop = threading.Event()
    n = [0]

    def tick() -> None:
        n[0] += 1
        if n[0] % 2:
            raise RuntimeError("every other step")

    timer = threading.Timer(0.5, stop.set)
    timer.start()
    loop = RateLoop(500.0, stop, give_up_s=0.1)
    with caplog.at_level(logging.INFO, logger="leafbot"):
        loop.run(tick)  # half of the steps fail: under the give-up fraction
    timer.join()
    assert loop.failures >= 2
    assert len(caplog.records) <= 2  # one traceback and one "works again" in 0.5 s


def test_a_step_that_keeps_failing_ends_the_loop(caplog) -> None:
    def tick() -> None:
        raise RuntimeError("the device is gone for good")

    loop = RateLoop(200.0, threading.Event(), give_up_s=0.2)
    with caplog.at_level(logging.ERROR, logger="leafbot"), pytest.raises(RuntimeError):
        loop.run(tick)
    assert loop.failures >= 2
    assert len(_records(caplog, "giving up")) == 1


def test_system_exit_still_ends_the_loop() -> None:
    def tick() -> None:
        raise SystemExit(2)

    with pytest.raises(SystemExit):
        RateLoop(1000.0, threading.Event()).run(tick)


def test_recent_answers_keep_the_last_few_by_id() -> None:
    """A service answers a repeated command id with the first answer, for its last `size`
    commands; an empty id is never remembered."""
    from leafbot.services.bus import RecentAnswers

    answers: RecentAnswers[int] = RecentAnswers(size=3)
    for i in range(4):
        answers.put(f"c{i}", i)
    answers.put("", 99)
    assert answers.get("c0") is None  # the oldest went
    assert [answers.get(f"c{i}") for i in (1, 2, 3)] == [1, 2, 3]
    assert answers.get("") is None


def test_a_put_that_waits_on_the_link_is_logged(caplog) -> None:
    """A blocking put that waits (a full or lost link) says so with the key and the wait; a
    quick one says nothing. Either way the message counts as published."""
    import logging
    import time
    from types import SimpleNamespace

    from leafbot.services.bus import bus as busmod

    class Publisher:
        def __init__(self, wait_s: float) -> None:
            self.wait_s = wait_s

        def put(self, payload: bytes, encoding: object) -> None:
            time.sleep(self.wait_s)

    stats = busmod.BusStats()
    fake_bus = SimpleNamespace(key=lambda suffix: f"leafbot/r1/{suffix}", stats=stats)
    slow = busmod.TypedPublisher(
        fake_bus, "perception/candidates", Publisher(busmod.SLOW_PUT_S + 0.1)
    )
    quick = busmod.TypedPublisher(fake_bus, "camera/depth", Publisher(0.0))
    with caplog.at_level(logging.WARNING, logger="leafbot.bus"):
        quick.put_bytes(b"x" * 10)
        assert not caplog.records
        slow.put_bytes(b"x" * 1234)
    (said,) = [r.getMessage() for r in caplog.records]
    assert said.startswith("a put on leafbot/r1/perception/candidates waited ")
    assert "s (1234 bytes): the link is congested or down" in said
    assert stats.published["leafbot/r1/perception/candidates"] == 1
    assert stats.published["leafbot/r1/camera/depth"] == 1


def test_renew_declares_a_typed_subscription_afresh_with_the_same_handler() -> None:
    """After `renew` the handler gets each message once (the old subscriber is gone, the
    new one delivers); other keys' subscriptions are left alone."""
    import json
    import time

    import zenoh

    from leafbot.schemas import OrchestratorCommand, keys
    from leafbot.services.bus import Bus

    conf = zenoh.Config.from_json5(
        json.dumps({"mode": "peer", "scouting": {"multicast": {"enabled": False}}})
    )
    got: list[int] = []
    other: list[int] = []
    with Bus(zenoh.open(conf), "r1", "t") as bus:
        msg = OrchestratorCommand
        bus.subscribe(keys.ORCHESTRATOR_CMD, msg, lambda m: got.append(m.header.seq))
        bus.subscribe(keys.ARM_STATE, msg, lambda m: other.append(m.header.seq))
        pub = bus.publisher(keys.ORCHESTRATOR_CMD)

        def send() -> None:
            pub.put(msg(header=pub.header("base"), command_id="c", kind="reset"))

        send()
        assert bus.renew(keys.ORCHESTRATOR_CMD) == 1
        send()
        assert bus.renew(keys.ORCHESTRATOR_STATE) == 0  # nothing subscribed there
        deadline = time.monotonic() + 5
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        assert got == [1, 2] and other == []
        assert len(bus._typed_subs[bus.key(keys.ARM_STATE)]) == 1
