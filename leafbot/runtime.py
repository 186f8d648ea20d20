"""What every service process shares: logging, the bus from configuration, stop signals, a clock."""

from __future__ import annotations

import logging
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


def zenoh_settings(config: Config) -> ZenohSettings:
    z = config.zenoh
    return ZenohSettings(
        config_file=z.config_file,
        mode=z.mode,
        connect=tuple(z.connect),
        listen=tuple(z.listen),
        multicast_scouting=z.multicast_scouting,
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


class RateLoop:
    """Calls `tick()` at `rate_hz` real time until `stop` is set; overruns do not accumulate."""

    def __init__(self, rate_hz: float, stop: threading.Event) -> None:
        self.period_s = 1.0 / rate_hz
        self.stop = stop
        self.overruns = 0

    def run(self, tick: Callable[[], None]) -> None:
        next_t = time.monotonic()
        while not self.stop.is_set():
            tick()
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay < 0:
                self.overruns += 1
                next_t = time.monotonic()
                delay = 0
            if self.stop.wait(delay):
                break
