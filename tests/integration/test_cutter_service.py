"""The cutter service on the bus, backed by the firmware's host build behind a real pty."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from leafbot.demo import free_port
from leafbot.router import open_router
from leafbot.schemas import CutterCommand, CutterReply, CutterStatus, OrchestratorState, keys
from leafbot.services.bus import Bus, ZenohSettings

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(shutil.which("g++") is None, reason="g++ builds the firmware host"),
]


#: The firmware's open pulse (firmware/cutter: CutterConfig.open_us; its READY says it).
FIRMWARE_OPEN_US = 1000


def _stop(procs: list[subprocess.Popen]) -> None:
    """Terminate the test's processes, newest first; kill one that outstays 10 s."""
    for p in reversed(procs):
        p.terminate()
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()


def _wait(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def test_service_over_the_firmware_pty(tmp_path: Path) -> None:
    link = tmp_path / "cutter"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    emu = subprocess.Popen(
        [sys.executable, "-m", "leafbot", "cutter", "emulate", "--link", str(link)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    procs = [emu]
    bus = Bus.open(ZenohSettings(mode="client", connect=(endpoint,)), "r1", "orchestrator")
    try:
        _wait(link.exists, 30, "the pty link")
        probe = subprocess.run(
            [sys.executable, "-m", "leafbot", "cutter", "status", "--port", str(link), "--json"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert probe.returncode == 0, probe.stderr
        first = json.loads(probe.stdout)
        assert first["state"] == "SAFE" and first["armed"] is False and first["switch"] == "armed"

        statuses: list[CutterStatus] = []
        bus.subscribe(keys.CUTTER_STATUS, CutterStatus, statuses.append)
        token = bus.declare_alive()  # the cutter disarms when this goes
        # ... or when the orchestrator's state stops arriving: feed it as the orchestrator does
        feeding, stop_feed = threading.Event(), threading.Event()
        feeding.set()
        state_pub = bus.publisher(keys.ORCHESTRATOR_STATE)

        def feed() -> None:
            while not stop_feed.wait(0.2):
                if feeding.is_set():
                    state_pub.put(
                        OrchestratorState(
                            header=state_pub.header(), state="CUT", trial=1, attempt=1
                        )
                    )

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        svc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "leafbot",
                "cutter",
                "--port",
                str(link),
                "--set",
                f'zenoh.connect=["{endpoint}"]',
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        procs.append(svc)
        _wait(lambda: statuses and statuses[-1].link_ok, 30, "status from the service")

        sent = [0]

        def gates_open_at_rest() -> bool:
            # (the firmware's open pulse; a cut before the gates get there is refused)
            return bool(statuses) and statuses[-1].gate_pulse_us == FIRMWARE_OPEN_US

        def cmd(kind: str, command_id: str = "") -> CutterReply:
            sent[0] += 1  # a new id per command: a repeated id is a repeat of its command
            return bus.request(
                keys.CUTTER_CMD,
                CutterCommand(
                    header=bus.header(), command_id=command_id or f"{kind}-{sent[0]}", kind=kind
                ),
                CutterReply,
                timeout_s=3.0,
            )

        refused = cmd("cut")
        assert not refused.accepted and "not_armed" in refused.reason
        assert cmd("arm").accepted
        # after power-up the firmware first drives the gates open (~1/3 s): it refuses a cut
        # until they are, with a reason
        first_cut = cmd("cut")
        if not first_cut.accepted:
            assert first_cut.reason == "gates_not_open"
            _wait(gates_open_at_rest, 5, "the gates open")
            assert cmd("cut").accepted
        done = _wait(
            lambda: statuses[-1].cut_count == 1 and statuses[-1].gates_closed and statuses[-1],
            5,
            "the gates closed",
        )
        assert done.state == "ARMED"
        # a command sent again with its id (a reply lost on the way) is answered as the
        # first was and not done twice: one more cut, not two
        assert cmd("open").accepted
        _wait(gates_open_at_rest, 5, "the gates open")
        once = cmd("cut", "cut-again")
        twice = cmd("cut", "cut-again")
        assert once.accepted and (twice.accepted, twice.reason) == (once.accepted, once.reason)
        _wait(lambda: statuses[-1].cut_count == 2 and statuses[-1].gates_closed, 5, "closed")
        time.sleep(0.5)
        assert statuses[-1].cut_count == 2
        # ... also when it comes late, after another command
        assert cmd("open").accepted
        _wait(gates_open_at_rest, 5, "the gates open")
        late = cmd("cut", "cut-again")
        assert (late.accepted, late.reason) == (once.accepted, once.reason)
        time.sleep(0.5)
        assert statuses[-1].cut_count == 2 and not statuses[-1].gates_closed
        # status at >= 10 Hz
        n0, t0 = len(statuses), time.monotonic()
        time.sleep(1.0)
        assert (len(statuses) - n0) / (time.monotonic() - t0) >= 10
        # the orchestrator falls silent (its token still there): disarmed after ~1 s
        feeding.clear()
        t_silent = time.monotonic()
        _wait(lambda: statuses[-1].state == "SAFE", 3, "SAFE after the orchestrator fell silent")
        assert 0.8 < time.monotonic() - t_silent < 2.5
        # it comes back and re-arms; then its liveliness token goes: disarmed at once
        feeding.set()
        time.sleep(0.3)
        assert cmd("arm").accepted
        _wait(lambda: statuses[-1].state == "ARMED", 2, "ARMED again")
        t_gone = time.monotonic()
        token.undeclare()
        _wait(lambda: statuses[-1].state == "SAFE", 3, "SAFE after the orchestrator left")
        assert time.monotonic() - t_gone < 0.8  # the liveliness path, not the silence timeout
    finally:
        stop_feed.set()
        _stop(procs)
        bus.close()
        router.close()


def test_a_cutter_not_there_at_start_is_served_disconnected_until_it_comes(
    tmp_path: Path,
) -> None:
    """The board unplugged when the service starts: it stays up, reports DISCONNECTED,
    refuses commands with a reason, and takes the board when it appears (here the firmware
    host build behind a pty, started afterwards on the same path)."""
    link = tmp_path / "cutter"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    bus = Bus.open(ZenohSettings(mode="client", connect=(endpoint,)), "r1", "orchestrator")
    statuses: list[CutterStatus] = []
    bus.subscribe(keys.CUTTER_STATUS, CutterStatus, statuses.append)
    log = tmp_path / "cutter.log"
    svc = subprocess.Popen(
        [sys.executable, "-m", "leafbot", "cutter", "--port", str(link),
         "--set", f'zenoh.connect=["{endpoint}"]'],
        stdout=log.open("wb"), stderr=subprocess.STDOUT,
    )  # fmt: skip
    procs = [svc]
    try:
        down = _wait(lambda: statuses and statuses[-1], 30, "a status without the board")
        assert down.state == "DISCONNECTED" and not down.link_ok and not down.armed
        reply = bus.request(
            keys.CUTTER_CMD,
            CutterCommand(header=bus.header(), command_id="a1", kind="arm"),
            CutterReply,
            timeout_s=3.0,
        )
        assert not reply.accepted and reply.reason.startswith("link:"), reply.reason
        assert svc.poll() is None
        assert f"no cutter on {link} yet" in log.read_text()
        emu = subprocess.Popen(
            [sys.executable, "-m", "leafbot", "cutter", "emulate", "--link", str(link)],
            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
        )  # fmt: skip
        procs.append(emu)
        up = _wait(lambda: statuses[-1].link_ok and statuses[-1], 30, "the board taken")
        assert up.state == "SAFE" and up.firmware_version
        _wait(lambda: "cutter link up" in log.read_text(), 5, "the link's return logged")
    finally:
        _stop(procs)
        bus.close()
        router.close()
