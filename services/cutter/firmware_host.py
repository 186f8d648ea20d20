"""Build and run the cutter firmware's host build behind a pseudo-terminal.

``firmware/cutter/build/cutter_host`` runs the same C++ core as the Arduino Due sketch and
serves the protocol on a pty whose slave is symlinked at ``link_path``; open that path with
:class:`~leafbot.services.cutter.driver.CutterLink`. The test side channel is the
process's stdin (see ``firmware/cutter/host_main.cpp``): one command a line (``switch
armed|safe``, ``estop on|off``, ``unplug``, ``replug``, ``status``, ``quit``), each answered
on stdout with ``ok ...``, ``err ...`` or a ``status ...`` line.

    with FirmwareHost(tmp_path / "cutter", switch="armed") as fw:
        with CutterLink(str(fw.link_path)) as link:
            ...
            fw.set_switch("safe")
"""

from __future__ import annotations

import queue
import shutil
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Literal

from .protocol import CutterProtocolError

FIRMWARE_DIR = Path(__file__).resolve().parents[2] / "firmware" / "cutter"
HOST_BINARY = "build/cutter_host"

SwitchPosition = Literal["armed", "safe"]


class FirmwareHostError(CutterProtocolError):
    """The host build could not be built, started, or did not answer its side channel."""


@dataclass(frozen=True, slots=True)
class HostStatus:
    """The core's state as the host build reports it on its side channel (not the link)."""

    state: str
    switch: str
    estop: bool
    fault: int
    reason: str
    gate_us: int
    target_us: int
    cuts: int
    connected: bool
    session: bool
    rx_errors: int
    tx_dropped: int


def build_host(firmware_dir: Path = FIRMWARE_DIR) -> Path:
    """Run ``make host`` (it rebuilds only if a source changed) and return the binary."""
    if shutil.which("make") is None or shutil.which("g++") is None:
        raise FirmwareHostError("building the cutter host firmware needs make and g++")
    if not (firmware_dir / "Makefile").is_file():
        raise FirmwareHostError(f"no firmware sources at {firmware_dir} (not a source checkout?)")
    proc = subprocess.run(
        ["make", "-C", str(firmware_dir), "host"], capture_output=True, text=True, check=False
    )
    if proc.returncode != 0:
        raise FirmwareHostError(f"make host failed:\n{proc.stdout}\n{proc.stderr}")
    return firmware_dir / HOST_BINARY


class FirmwareHost:
    """The host build as a context-managed child process with a test side channel."""

    def __init__(
        self,
        link_path: str | Path,
        switch: SwitchPosition = "armed",
        *,
        estop: bool = False,
        boot_delay_ms: int = 50,
        binary: Path | None = None,
        build: bool = True,
        reply_timeout_s: float = 2.0,
    ) -> None:
        if switch not in ("armed", "safe"):
            raise FirmwareHostError(f"switch must be 'armed' or 'safe', not {switch!r}")
        self.link_path = Path(link_path)
        self._switch = switch
        self._estop = estop
        self._boot_delay_ms = boot_delay_ms
        self._binary = binary
        self._build = build
        self._reply_timeout_s = reply_timeout_s
        self._proc: subprocess.Popen[str] | None = None
        self._replies: queue.Queue[str] = queue.Queue()
        self._events: list[str] = []
        self._events_cv = threading.Condition()
        self._cmd_lock = threading.Lock()
        self._reader: threading.Thread | None = None

    # --- lifecycle ----------------------------------------------------------------------

    def start(self) -> FirmwareHost:
        binary = self._binary
        if binary is None:
            binary = build_host() if self._build else FIRMWARE_DIR / HOST_BINARY
        if not binary.is_file():
            raise FirmwareHostError(
                f"no host firmware binary at {binary}; run make -C {FIRMWARE_DIR} host"
            )
        args = [
            str(binary),
            "--link",
            str(self.link_path),
            "--switch",
            self._switch,
            "--boot-delay-ms",
            str(self._boot_delay_ms),
            "--exit-on-stdin-eof",
        ]
        if self._estop:
            args.append("--estop")
        self._proc = subprocess.Popen(
            args,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self._reader = threading.Thread(
            target=self._read_stdout, name="cutter-host-stdout", daemon=True
        )
        self._reader.start()
        self.wait_event(lambda line: line.startswith("link "), timeout_s=5.0)
        return self

    def stop(self) -> None:
        proc = self._proc
        if proc is None:
            return
        if proc.poll() is None:
            try:
                assert proc.stdin is not None
                proc.stdin.write("quit\n")
                proc.stdin.flush()
                proc.stdin.close()
                proc.wait(timeout=2.0)
            except (OSError, subprocess.TimeoutExpired):
                proc.kill()
                proc.wait(timeout=2.0)
        if self._reader is not None:
            self._reader.join(timeout=2.0)
        self._proc = None

    def __enter__(self) -> FirmwareHost:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    @property
    def pid(self) -> int:
        if self._proc is None:
            raise FirmwareHostError("host firmware is not running")
        return self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    # --- side channel -------------------------------------------------------------------

    def set_switch(self, position: SwitchPosition) -> None:
        """Move the simulated safe/armed switch."""
        if position not in ("armed", "safe"):
            raise FirmwareHostError(f"switch must be 'armed' or 'safe', not {position!r}")
        self._command(f"switch {position}")

    def estop(self, pressed: bool = True) -> None:
        """Press (or release) the simulated e-stop."""
        self._command(f"estop {'on' if pressed else 'off'}")

    def unplug(self) -> None:
        """Close the pty master and remove the link: the driver sees EIO, like a USB unplug."""
        self._command("unplug")

    def replug(self) -> None:
        """A new pty behind the same link path; the core powers up SAFE."""
        self._command("replug")

    def status(self) -> HostStatus:
        """The core's state, read through the side channel (independent of the link)."""
        line = self._command("status")
        fields = dict(item.split("=", 1) for item in line.split()[1:])
        return HostStatus(
            state=fields["state"],
            switch=fields["switch"],
            estop=fields["estop"] == "on",
            fault=int(fields["fault"]),
            reason=fields["reason"],
            gate_us=int(fields["gate_us"]),
            target_us=int(fields["target_us"]),
            cuts=int(fields["cuts"]),
            connected=fields["connected"] == "1",
            session=fields["session"] == "1",
            rx_errors=int(fields["rx_errors"]),
            tx_dropped=int(fields["tx_dropped"]),
        )

    def events(self) -> list[str]:
        """Asynchronous lines so far ("event state=...", "connected", ...)."""
        with self._events_cv:
            return list(self._events)

    def wait_event(self, predicate: Callable[[str], bool], timeout_s: float) -> str:
        """Wait for an asynchronous line satisfying ``predicate`` (a callable on the line)."""
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._events_cv:
            while True:
                for line in self._events[seen:]:
                    if predicate(line):
                        return line
                seen = len(self._events)
                left = deadline - time.monotonic()
                if left <= 0 or not self.alive:
                    raise FirmwareHostError(f"host firmware: no matching line in {timeout_s} s")
                self._events_cv.wait(min(left, 0.1))

    def _command(self, line: str) -> str:
        proc = self._proc
        if proc is None or proc.poll() is not None or proc.stdin is None:
            raise FirmwareHostError("host firmware is not running")
        with self._cmd_lock:
            proc.stdin.write(line + "\n")
            proc.stdin.flush()
            try:
                reply = self._replies.get(timeout=self._reply_timeout_s)
            except queue.Empty:
                raise FirmwareHostError(f"host firmware did not answer {line!r}") from None
        if reply.startswith("err"):
            raise FirmwareHostError(f"host firmware refused {line!r}: {reply}")
        return reply

    def _read_stdout(self) -> None:
        proc = self._proc
        assert proc is not None and proc.stdout is not None
        for raw in proc.stdout:
            line = raw.rstrip("\n")
            if line.startswith(("ok ", "err ", "status ")):
                self._replies.put(line)
            else:
                with self._events_cv:
                    self._events.append(line)
                    self._events_cv.notify_all()
        with self._events_cv:
            self._events_cv.notify_all()
