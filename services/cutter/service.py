"""The cutter service: `cutter/cmd` in, `cutter/status` out, over a backend.

Backends: `emulator` (the firmware logic of `core.py`, in process) and `serial` (the Arduino
Due over pyserial, `driver.py`). The service refuses a cut unless the cutter is armed, sends
the heartbeat the firmware needs, and disarms when the orchestrator's liveliness token goes.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Protocol

from leafbot.config import Config, ConfigError
from leafbot.runtime import RateLoop, ServiceContext
from leafbot.schemas import CutterCommand, CutterReply, CutterStatus, OrchestratorState, keys
from leafbot.services.bus import RecentAnswers

from .core import CoreStatus, CutterCore, CutterState, ServoConfig

log = logging.getLogger("leafbot.cutter")


class CutterBackend(Protocol):
    """What the service needs from a cutter, real or emulated."""

    firmware_version: str

    def command(self, kind: str) -> tuple[bool, str]: ...
    def poll(self) -> CoreStatus | None: ...  # None while the link is down
    def close(self) -> None: ...


class EmulatorBackend:
    """The firmware logic run in this process on the simulated robot clock."""

    def __init__(self, core: CutterCore, now_s) -> None:
        self.core = core
        self._now_s = now_s
        self.firmware_version = CutterCore.FIRMWARE_VERSION
        self._lock = threading.Lock()

    def command(self, kind: str) -> tuple[bool, str]:
        with self._lock:
            return self.core.command(kind, self._now_s())

    def poll(self) -> CoreStatus:
        with self._lock:
            now = self._now_s()
            self.core.heartbeat(now)  # the host's heartbeat, as the serial driver sends it
            return self.core.tick(now)

    def close(self) -> None:
        with self._lock:
            self.core.command("disarm", self._now_s())


def _status_message(pub, status: CoreStatus | None, version: str, command_id: str) -> CutterStatus:
    if status is None:
        return CutterStatus(
            header=pub.header("cutter"),
            state="DISCONNECTED",
            armed=False,
            switch_armed=False,
            gate_pulse_us=0,
            gates_closed=False,
            cut_count=0,
            link_ok=False,
            firmware_version=version,
            command_id=command_id,
        )
    return CutterStatus(
        header=pub.header("cutter"),
        state=status.state.value,
        armed=status.armed,
        switch_armed=status.switch_armed,
        estop=status.estop,
        gate_pulse_us=status.gate_pulse_us,
        gates_closed=status.gates_closed,
        cut_count=status.cut_count,
        fault=status.fault,
        firmware_version=version,
        command_id=command_id,
    )


def make_backend(ctx: ServiceContext) -> CutterBackend:
    c = ctx.config.cutter
    if c.backend == "emulator":
        # The firmware logic runs on the robot clock, but the host's heartbeat (`poll`, at
        # 100 Hz) comes on the real one, as the serial driver's does: its timeout is the
        # configured real time, in robot seconds, so that the same process stall (not a
        # K times shorter one) trips it at any time scale
        core = CutterCore(
            ServoConfig(close_time_s=c.close_time_s),
            heartbeat_timeout_s=c.heartbeat_timeout_s * ctx.clock.time_scale,
            switch_armed=c.switch_armed,
            now_s=ctx.clock.robot_s(),
        )
        return EmulatorBackend(core, ctx.clock.robot_s)
    from .driver_backend import SerialBackend  # needs pyserial (the `cutter` extra)

    # A board not there yet (unplugged, not enumerated, not answering) is no reason to stop:
    # the service serves DISCONNECTED and refuses commands until the link comes up.
    backend = SerialBackend.open(c.port, c.heartbeat_timeout_s, wait_for_device=True)
    # (a board that is there answers its HELLO within a few seconds: READY, then the ACK)
    if not backend.link.wait_connected(3.0):
        log.warning(
            "no cutter on %s yet (%s): reporting DISCONNECTED and trying again every 0.1 s",
            c.port, backend.link.stats.last_error or "no answer",
        )  # fmt: skip
    return backend


def check_config(config: Config) -> None:
    """Raise `ConfigError` for a serial backend without a port (before the session opens)."""
    c = config.cutter
    if c.backend == "serial" and not c.port:
        raise ConfigError(
            "cutter.port: the serial backend needs a port (a path such as /dev/ttyACM0, or a "
            "USB id such as 2341:003d): --port or --set cutter.port=..."
        )


def run(ctx: ServiceContext) -> None:
    backend = make_backend(ctx)
    pub = ctx.bus.publisher(keys.CUTTER_STATUS)
    period_s = 1.0 / ctx.config.cutter.status_rate_hz  # real time: the rate on the wire
    last: dict[str, object] = {"status": None, "command_id": "", "next_due": 0.0}
    lock = threading.Lock()
    # The answers to the last cuts, by id: a cut sent again with its id is answered the
    # same and not done twice. The other commands are idempotent (arm, disarm, open,
    # clear_fault): a repeat is done again, which also answers for what happened since (a
    # disarm by the heartbeat).
    cuts: RecentAnswers[tuple[bool, str]] = RecentAnswers()
    handling = threading.Lock()  # one command at a time: a repeat's lookup and the cut

    def handle(cmd: CutterCommand) -> CutterReply:
        with handling:
            again = cuts.get(cmd.command_id) if cmd.kind == "cut" else None
            if again is not None:
                log.info("cut %s again: answered as before", cmd.command_id)
                accepted, reason = again
            else:
                accepted, reason = backend.command(cmd.kind)
                if not accepted:
                    log.info("refused %s: %s", cmd.kind, reason)
                if cmd.kind == "cut":
                    cuts.put(cmd.command_id, (accepted, reason))
        with lock:
            last["command_id"] = cmd.command_id
        publish(force=True)
        return CutterReply(
            header=pub.header("cutter"), command_id=cmd.command_id, accepted=accepted, reason=reason
        )

    def publish(force: bool = False) -> None:
        status = backend.poll()
        with lock:
            changed = status != last["status"]
            now = time.monotonic()
            due = now >= float(last["next_due"])
            if not (force or changed or due):
                return
            if (status is None) != (last["status"] is None) and last["next_due"]:
                if status is None:
                    log.warning("cutter link down: reporting DISCONNECTED")
                else:
                    log.info("cutter link up (firmware %s)", backend.firmware_version or "?")
            last["status"] = status
            if due:  # keep the schedule (no drift), but never fall behind by more than a period
                last["next_due"] = max(float(last["next_due"]) + period_s, now)
            cid = str(last["command_id"])
        pub.put(_status_message(pub, status, backend.firmware_version, cid))

    def on_alive(service: str, alive: bool) -> None:
        if service == "orchestrator" and not alive:
            log.warning("orchestrator's liveliness lost: disarming")
            backend.command("disarm")
            publish(force=True)

    ctx.bus.serve(keys.CUTTER_CMD, CutterCommand, handle)
    # The orchestrator's state is its heartbeat to the cutter: liveliness alone is only as
    # quick as the Zenoh lease (seconds on a dropped Wi-Fi link), so an armed cutter also
    # disarms when no orchestrator state has arrived for `orchestrator_timeout_s`.
    orchestrator_seen = [time.monotonic()]
    timeout_s = ctx.config.cutter.orchestrator_timeout_s

    def on_orchestrator(_state: OrchestratorState) -> None:
        orchestrator_seen[0] = time.monotonic()

    def tick() -> None:
        status = last["status"]
        silent_s = time.monotonic() - orchestrator_seen[0]
        if isinstance(status, CoreStatus) and status.armed and silent_s > timeout_s:
            log.warning("no orchestrator state for %.1f s while armed: disarming", silent_s)
            backend.command("disarm")
            publish(force=True)
        publish()

    ctx.bus.subscribe(keys.ORCHESTRATOR_STATE, OrchestratorState, on_orchestrator)
    ctx.bus.watch_alive(on_alive)
    ctx.bus.declare_alive()
    log.info("cutter ready (backend %s)", ctx.config.cutter.backend)

    def on_tick_failure(exc: Exception) -> None:
        log.warning("the cutter's loop failed (%s): disarming", exc)
        backend.command("disarm")

    try:
        # poll fast (100 Hz) so a cut's end is seen promptly; publish at the status rate. A
        # loop that fails disarms at once, and ends the service after 1 s of failures.
        RateLoop(100.0, ctx.stop, give_up_s=1.0, on_failure=on_tick_failure).run(tick)
    finally:
        backend.close()
        publish(force=True)


__all__ = ["CutterBackend", "CutterState", "EmulatorBackend", "run"]
