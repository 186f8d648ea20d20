"""The bus over real Zenoh sessions (clients of an in-process router on loopback)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest

from leafbot.schemas import (
    CutterCommand,
    CutterReply,
    OrchestratorState,
    keys,
)
from leafbot.services.bus import Bus, ZenohSettings
from leafbot.services.bus.errors import RequestError, RequestTimeout

pytestmark = pytest.mark.integration


def _bus(ep: str, name: str) -> Bus:
    return Bus.open(ZenohSettings(mode="client", connect=(ep,)), "r1", name)


def _until(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def _state(bus: Bus, state: str) -> OrchestratorState:
    return OrchestratorState(
        header=bus.header("base"), state=state, trial=1, attempt=0, reason="test"
    )


def test_garbage_on_a_key_is_counted_and_the_subscriber_keeps_serving(router: str) -> None:
    with _bus(router, "a") as pub_bus, _bus(router, "b") as sub_bus:
        got: list[str] = []
        sub_bus.subscribe(keys.ORCHESTRATOR_STATE, OrchestratorState, lambda m: got.append(m.state))
        pub = pub_bus.publisher(keys.ORCHESTRATOR_STATE)
        # (the route through the router first: a valid state until one arrives)
        assert _until(lambda: pub.put(_state(pub_bus, "IDLE")) or bool(got))
        pub.put(_state(pub_bus, "HOME"))
        pub.put_bytes(b"\xc1 not msgpack")
        pub.put_bytes(b"")
        pub.put(_state(pub_bus, "PERCEIVE"))
        assert _until(lambda: "PERCEIVE" in got)
        assert [s for s in got if s != "IDLE"] == ["HOME", "PERCEIVE"]
        key = sub_bus.key(keys.ORCHESTRATOR_STATE)
        assert sub_bus.stats.decode_errors[key] == 2
        assert "OrchestratorState" in sub_bus.stats.last_error


def test_a_request_gets_its_reply_an_error_or_a_timeout(router: str) -> None:
    with _bus(router, "cutter") as server, _bus(router, "orchestrator") as client:

        def handle(cmd: CutterCommand) -> CutterReply:
            if cmd.kind == "cut":
                raise RuntimeError("not armed")
            if cmd.kind == "open":
                return object()  # type: ignore[return-value]  # a reply that does not encode
            return CutterReply(header=server.header(), command_id=cmd.command_id, accepted=True)

        server.serve(keys.CUTTER_CMD, CutterCommand, handle)

        def answered() -> bool:  # (the queryable's route through the router first)
            probe = CutterCommand(header=client.header(), command_id="c0", kind="arm")
            try:
                client.request(keys.CUTTER_CMD, probe, CutterReply, timeout_s=0.5)
            except RequestTimeout:
                return False
            return True

        assert _until(answered, 10.0)
        ok = client.request(
            keys.CUTTER_CMD,
            CutterCommand(header=client.header(), command_id="c1", kind="arm"),
            CutterReply,
        )
        assert ok.accepted and ok.command_id == "c1"
        with pytest.raises(RequestError, match="not armed"):
            client.request(
                keys.CUTTER_CMD,
                CutterCommand(header=client.header(), command_id="c2", kind="cut"),
                CutterReply,
            )
        # a reply that does not encode: an error at once, not a wait for the timeout
        with pytest.raises(RequestError, match="failed to handle the request"):
            client.request(
                keys.CUTTER_CMD,
                CutterCommand(header=client.header(), command_id="c4", kind="open"),
                CutterReply,
            )
        with pytest.raises(RequestTimeout):
            client.request(
                keys.ARM_CMD,
                CutterCommand(header=client.header(), command_id="c3", kind="arm"),
                CutterReply,
                timeout_s=0.3,
            )


def test_liveliness_watch_reports_each_service_once_and_reconciles_a_missed_token(
    router: str,
) -> None:
    seen: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def on_alive(name: str, up: bool) -> None:
        with lock:
            seen.append((name, up))

    with _bus(router, "watcher") as watcher_bus:
        early = _bus(router, "arm")
        early.declare_alive()
        time.sleep(0.3)
        watcher = watcher_bus.watch_alive(on_alive, reconcile_s=0)  # reconcile by hand below
        assert _until(lambda: ("arm", True) in seen), seen  # history: alive before the watch
        late = _bus(router, "cutter")
        late.declare_alive()
        assert _until(lambda: ("cutter", True) in seen), seen
        late.close()
        assert _until(lambda: ("cutter", False) in seen), seen
        # a token whose announcement was missed (the history race) is found by reconciling;
        # one that was reported already is not reported again
        with watcher._lock:
            del watcher._alive["arm"]
        before = len(seen)
        watcher.reconcile()
        watcher.reconcile()
        assert seen[before:] == [("arm", True)]
        assert watcher.alive() == {"arm"}
        early.close()
        assert _until(lambda: seen[-1] == ("arm", False)), seen
