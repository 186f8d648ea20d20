"""The cutter's firmware logic in Python: the emulator the simulated system runs.

It follows the same rules as the Arduino firmware (`firmware/cutter/`): states SAFE, ARMED,
CUTTING, FAULT; arming needs the switch on armed, a host command and a live heartbeat; a
heartbeat gap, the switch going to safe, an e-stop or a fault disarms at once, opens the
gates (their safe position) and latches until re-armed. Time is passed in; nothing here
reads a clock.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class CutterState(StrEnum):
    SAFE = "SAFE"
    ARMED = "ARMED"
    CUTTING = "CUTTING"
    FAULT = "FAULT"


@dataclass(frozen=True)
class ServoConfig:
    """Pulse widths of the FT5335M (FACTS.md: 900-2100 us, centre 1500; *unverified*)."""

    open_pulse_us: int = 2000
    closed_pulse_us: int = 1000
    # 0.20 s / 60 deg at ~ 10 us/deg: about 1000 us in 0.33 s; the gates close in `close_time_s`.
    close_time_s: float = 0.25


@dataclass(frozen=True)
class CoreStatus:
    state: CutterState
    switch_armed: bool
    estop: bool
    gate_pulse_us: int
    gates_closed: bool
    cut_count: int
    fault: str

    @property
    def armed(self) -> bool:
        return self.state in (CutterState.ARMED, CutterState.CUTTING)


class CutterCore:
    FIRMWARE_VERSION = "emu-1.0"

    def __init__(
        self,
        servo: ServoConfig | None = None,
        heartbeat_timeout_s: float = 0.3,
        switch_armed: bool = True,
        now_s: float = 0.0,
    ) -> None:
        self.servo = servo or ServoConfig()
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.state = CutterState.SAFE
        self.switch_armed = switch_armed
        self.estop = False
        self.gate_pulse_us = float(self.servo.open_pulse_us)
        self.target_pulse_us = float(self.servo.open_pulse_us)
        self.cut_count = 0
        self.fault = ""
        self.last_disarm_reason = ""
        self._last_heartbeat_s: float | None = None
        self._last_tick_s = now_s

    # --- inputs -----------------------------------------------------------------------
    def heartbeat(self, now_s: float) -> None:
        self._last_heartbeat_s = now_s

    def set_switch(self, armed: bool, now_s: float) -> None:
        self.switch_armed = armed
        if not armed:
            self._disarm("switch set to safe", fault=False)
        self.tick(now_s)

    def set_estop(self, pressed: bool, now_s: float) -> None:
        self.estop = pressed
        if pressed:
            self._disarm("e-stop pressed", fault=True)
        self.tick(now_s)

    def command(self, kind: str, now_s: float) -> tuple[bool, str]:
        """Apply a host command; returns (accepted, reason)."""
        self.tick(now_s)
        if kind == "arm":
            if self.estop:
                return False, "e-stop pressed"
            if not self.switch_armed:
                return False, "switch is on safe"
            if not self._heartbeat_alive(now_s):
                return False, "no live heartbeat"
            if self.state == CutterState.FAULT:
                return False, f"faulted ({self.fault}); clear_fault first"
            if self.state == CutterState.CUTTING:
                return False, "busy cutting"
            self.state = CutterState.ARMED
            return True, ""
        if kind == "disarm":
            self._disarm("host disarm", fault=False)
            return True, ""
        if kind == "open":
            if self.state == CutterState.CUTTING:
                return False, "busy cutting"
            self.target_pulse_us = float(self.servo.open_pulse_us)
            return True, ""
        if kind == "cut":
            if self.state != CutterState.ARMED:
                return False, f"not armed (state {self.state.value})"
            self.state = CutterState.CUTTING
            self.target_pulse_us = float(self.servo.closed_pulse_us)
            return True, ""
        if kind == "clear_fault":
            if self.estop:
                return False, "e-stop still pressed"
            if self.state == CutterState.FAULT:
                self.state = CutterState.SAFE
                self.fault = ""
            return True, ""
        return False, f"unknown command {kind!r}"

    # --- time -------------------------------------------------------------------------
    def tick(self, now_s: float) -> CoreStatus:
        dt = max(0.0, now_s - self._last_tick_s)
        self._last_tick_s = now_s
        if self.state in (CutterState.ARMED, CutterState.CUTTING) and not self._heartbeat_alive(
            now_s
        ):
            self._disarm("heartbeat lost", fault=False)
        span = abs(self.servo.open_pulse_us - self.servo.closed_pulse_us)
        step = span * dt / self.servo.close_time_s
        diff = self.target_pulse_us - self.gate_pulse_us
        self.gate_pulse_us += max(-step, min(step, diff))
        if self.state == CutterState.CUTTING and self.gates_closed:
            self.cut_count += 1
            self.state = CutterState.ARMED
        return self.status()

    # --- state ------------------------------------------------------------------------
    @property
    def gates_closed(self) -> bool:
        return abs(self.gate_pulse_us - self.servo.closed_pulse_us) < 1.0

    def status(self) -> CoreStatus:
        return CoreStatus(
            state=self.state,
            switch_armed=self.switch_armed,
            estop=self.estop,
            gate_pulse_us=round(self.gate_pulse_us),
            gates_closed=self.gates_closed,
            cut_count=self.cut_count,
            fault=self.fault,
        )

    def _heartbeat_alive(self, now_s: float) -> bool:
        return (
            self._last_heartbeat_s is not None
            and now_s - self._last_heartbeat_s <= self.heartbeat_timeout_s
        )

    def _disarm(self, why: str, fault: bool) -> None:
        self.target_pulse_us = float(self.servo.open_pulse_us)
        if self.state in (CutterState.ARMED, CutterState.CUTTING):
            self.last_disarm_reason = why
        if fault:
            self.state = CutterState.FAULT
            self.fault = why
        elif self.state != CutterState.FAULT:
            self.state = CutterState.SAFE
