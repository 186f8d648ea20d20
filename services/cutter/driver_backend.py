"""The cutter service's `serial` backend: the Arduino Due (or its host build) over `CutterLink`."""

from __future__ import annotations

import re

from .core import CoreStatus, CutterState
from .driver import CommandTimeoutError, CutterLink, CutterLinkError, LinkLostAfterSendError
from .protocol import Ack, FaultCode, Nack, Ready

_USB_ID = re.compile(r"^[0-9a-fA-F]{4}:[0-9a-fA-F]{4}$")


class SerialBackend:
    """Commands and status through the firmware's framed protocol (see firmware/cutter/)."""

    def __init__(self, link: CutterLink) -> None:
        self.link = link
        self.firmware_version = ""
        self._closed_us = 0

    @classmethod
    def open(
        cls, port: str, heartbeat_timeout_s: float = 0.3, wait_for_device: bool = False
    ) -> SerialBackend:
        """Open a port by path or USB id (2341:003d / 2341:003e); waits for the READY banner
        (`wait_for_device`: not for the board itself, see `CutterLink.open`)."""
        if not port:
            raise CutterLinkError(
                "the serial cutter backend needs cutter.port (a path such as /dev/ttyACM0, "
                "or a USB id such as 2341:003d)"
            )
        kwargs = {"usb_id": port} if _USB_ID.match(port) else {"port": port}
        # heartbeats at a third of the firmware's timeout, so two can be lost in a row
        link = CutterLink(**kwargs, heartbeat_period_s=min(0.1, heartbeat_timeout_s / 3))
        link.open(wait_for_device=wait_for_device)
        return cls(link)

    def command(self, kind: str) -> tuple[bool, str]:
        calls = {
            "arm": self.link.arm,
            "disarm": self.link.disarm,
            "open": self.link.open_gates,
            "cut": self.link.cut,
            "clear_fault": self.link.clear_fault,
        }
        if kind not in calls:
            return False, f"unknown command {kind!r}"
        try:
            reply = calls[kind]()
        except (CommandTimeoutError, LinkLostAfterSendError) as exc:
            if kind == "cut":  # the board may have got it and cut: its STATUS will tell
                return False, f"link: no answer to the cut, outcome unknown ({exc})"
            return False, f"link: {exc}"
        except CutterLinkError as exc:
            return False, f"link: {exc}"
        if isinstance(reply, Nack):
            return False, reply.error.name.lower()
        assert isinstance(reply, Ack)
        return True, ""

    def poll(self) -> CoreStatus | None:
        if not self.link.connected:
            return None
        ready: Ready | None = self.link.ready
        if ready is not None:
            self.firmware_version = f"{ready.fw_version[0]}.{ready.fw_version[1]}"
            self._closed_us = ready.closed_us
        s = self.link.status
        if s is None:
            return None
        return CoreStatus(
            state=CutterState(s.state.name),
            switch_armed=s.switch_armed,
            estop=s.estop_pressed,
            gate_pulse_us=s.gate_us,
            gates_closed=bool(self._closed_us) and abs(s.gate_us - self._closed_us) <= 5,
            cut_count=s.cut_count,
            fault="" if s.fault == FaultCode.NONE else s.fault.name.lower(),
        )

    def close(self) -> None:
        self.link.close()
