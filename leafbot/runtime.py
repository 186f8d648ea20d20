"""What every service process shares: logging, the bus from configuration, stop signals, a clock."""

from __future__ import annotations

import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from leafbot.config import Config
from leafbot.services.bus import Bus, ZenohSettings

log = logging.getLogger("leafbot")


def setup_logging(level: str = "info", service: str = "leafbot") -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s {service:>12s} %(levelname)-7s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
        force=True,
    )


def zenoh_settings(config: Config, connect_timeout_s: float | None = None) -> ZenohSettings:
    """The configuration's Zenoh settings; `connect_timeout_s`: a session that gives up
    reaching its router after this long (a tool's; a service's config may retry for ever)."""
    z = config.zenoh
    extra: dict[str, object] = {}
    if connect_timeout_s is not None:
        extra["connect/timeout_ms"] = max(1, round(1000 * connect_timeout_s))
    return ZenohSettings(
        config_file=z.config_file,
        mode=z.mode,
        connect=tuple(z.connect),
        listen=tuple(z.listen),
        multicast_scouting=z.multicast_scouting,
        extra=extra,
    )


class SimClock:
    """Robot time for simulated hardware: `time_scale` robot seconds per real second."""

    def __init__(self, time_scale: float = 1.0, now: Callable[[], float] = time.monotonic) -> None:
        if time_scale <= 0:
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        self.time_scale = time_scale
        self._now = now
        self._t0 = now()

    def robot_s(self) -> float:
        return (self._now() - self._t0) * self.time_scale

    def sleep_robot(self, robot_s: float, stop: threading.Event | None = None) -> bool:
        """Sleep `robot_s` robot seconds; False if `stop` was set meanwhile."""
        real = max(0.0, robot_s / self.time_scale)
        if stop is None:
            time.sleep(real)
            return True
        return not stop.wait(real)


@dataclass
class ServiceContext:
    name: str
    config: Config
    bus: Bus
    stop: threading.Event
    clock: SimClock


def install_stop_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set `stop` (the service then shuts down in order)."""

    def handler(signum: int, _frame: object) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


@contextmanager
def service_context(name: str, config: Config) -> Iterator[ServiceContext]:
    """Open the bus, declare this service alive, and close everything on exit."""
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        install_stop_signals(stop)
    bus = Bus.open(zenoh_settings(config), config.robot, name)
    try:
        ctx = ServiceContext(name, config, bus, stop, SimClock(config.sim.time_scale))
        yield ctx
    finally:
        bus.close()


#: A failing loop logs one traceback, and one "works again", at most this often.
LOOP_LOG_EVERY_S = 5.0


class RateLoop:
    """Calls `tick()` at `rate_hz` real time until `stop` is set; overruns do not accumulate.

    A tick that raises costs that tick, not the service: the failure is counted in
    `failures` and logged with its traceback (at most one every `LOOP_LOG_EVERY_S`, with
    the count since the last), and the loop goes on. `on_failure(exc)` (a safety action:
    disarm, stop) runs at the first failure after a good tick. When at least
    `give_up_fraction` of the ticks in a window of `give_up_s` failed, the loop raises the
    last failure and the service ends: a service that cannot do its step had better go
    (its liveliness with it, which the orchestrator acts on) than stay alive and silent.
    SystemExit and KeyboardInterrupt end it at once."""

    def __init__(
        self,
        rate_hz: float,
        stop: threading.Event,
        give_up_s: float = 5.0,
        on_failure: Callable[[Exception], None] | None = None,
        give_up_fraction: float = 0.9,
    ) -> None:
        self.rate_hz = rate_hz
        self.period_s = 1.0 / rate_hz
        self.stop = stop
        self.give_up_s = give_up_s
        self.give_up_fraction = give_up_fraction
        self.on_failure = on_failure
        self.overruns = 0
        self.failures = 0

    def run(self, tick: Callable[[], None]) -> None:
        next_t = time.monotonic()
        window_start, window_ticks, window_failed = next_t, 0, 0
        in_a_row = unlogged = 0
        logged_failure = logged_recovery = -math.inf
        failure: Exception | None = None  # the last one
        while not self.stop.is_set():
            now = time.monotonic()
            window_ticks += 1
            try:
                tick()
            except Exception as exc:
                failure = exc
                self.failures += 1
                window_failed += 1
                in_a_row += 1
                unlogged += 1
                if in_a_row == 1 and self.on_failure is not None:
                    try:
                        self.on_failure(exc)
                    except Exception:
                        log.exception("the %g Hz loop's failure action failed too", self.rate_hz)
                if now - logged_failure >= LOOP_LOG_EVERY_S:
                    log.exception(
                        "a step of the %g Hz loop failed (%d since the last report); going on",
                        self.rate_hz,
                        unlogged,
                    )
                    logged_failure, unlogged = now, 0
            else:
                if in_a_row and now - logged_recovery >= LOOP_LOG_EVERY_S:
                    log.info("the %g Hz loop works again after %d failures", self.rate_hz, in_a_row)
                    logged_recovery = now
                in_a_row = 0
            if now - window_start >= self.give_up_s:
                if failure is not None and window_failed >= self.give_up_fraction * window_ticks:
                    log.error(
                        "%d of the %g Hz loop's %d steps in %.1f s failed: giving up",
                        window_failed,
                        self.rate_hz,
                        window_ticks,
                        now - window_start,
                    )
                    raise failure
                window_start, window_ticks, window_failed = now, 0, 0
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay < 0:
                self.overruns += 1
                next_t = time.monotonic()
                delay = 0
            if self.stop.wait(delay):
                break
