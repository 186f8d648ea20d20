"""`leafbot bench cutter`: command round trip over the pty, and cut -> gates closed.

Runs the firmware's host build behind a pseudo-terminal and talks to it through the real
driver (`CutterLink`), as the service does with the Arduino. The baseline, measured in the
same run, is a raw echo through a bare pty pair (the OS floor under any protocol).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path


def _p99(values: list[float]) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, round(0.99 * (len(s) - 1)))]


def raw_pty_round_trip_ms(n: int) -> list[float]:
    """Write one byte into a pty and read it back through an echoing thread."""
    master, slave = os.openpty()
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            try:
                data = os.read(slave, 64)
            except OSError:
                return
            os.write(slave, data)

    import tty

    tty.setraw(slave)
    t = threading.Thread(target=echo, daemon=True)
    t.start()
    out = []
    try:
        for _ in range(n):
            t0 = time.perf_counter()
            os.write(master, b"x")
            os.read(master, 64)
            out.append((time.perf_counter() - t0) * 1000)
    finally:
        stop.set()
        os.close(master)
        os.close(slave)
    return out


def firmware_figures(n: int, cuts: int) -> tuple[list[float], list[float]]:
    from leafbot.services.cutter.driver import CutterLink
    from leafbot.services.cutter.firmware_host import FirmwareHost
    from leafbot.services.cutter.protocol import Ack

    rtt, close = [], []
    with tempfile.TemporaryDirectory() as tmp:
        link_path = Path(tmp) / "cutter"
        with FirmwareHost(link_path, switch="armed"), CutterLink(str(link_path)) as link:
            for i in range(n):
                t0 = time.perf_counter()
                link.get_status()
                rtt.append((time.perf_counter() - t0) * 1000)
                if i % 50 == 0:
                    print(f"  round trips {i}/{n}", file=sys.stderr, flush=True)
            open_us = link.ready.open_us if link.ready else 1000
            for k in range(cuts):
                link.open_gates()
                link.wait_status(lambda s: s.gate_us == open_us, 2.0)
                link.arm()
                t0 = time.perf_counter()
                reply = link.cut()
                if not isinstance(reply, Ack):
                    raise RuntimeError(f"the firmware refused cut {k + 1}: {reply}")
                link.wait_status(lambda s, c=k: s.cut_count > c, 3.0)
                close.append((time.perf_counter() - t0) * 1000)
                print(f"  cuts {k + 1}/{cuts}", file=sys.stderr, flush=True)
            link.disarm()
    return rtt, close


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--commands", type=int, default=200, help="round trips (default 200)")
    p.add_argument("--cuts", type=int, default=5, help="cuts to time (default 5)")


def run(args: argparse.Namespace) -> int:
    base = raw_pty_round_trip_ms(args.commands)
    rtt, close = firmware_figures(args.commands, args.cuts)
    b50, r50 = statistics.median(base), statistics.median(rtt)
    print(f"{'':<34}{'median ms':>10}{'p99 ms':>10}")
    print(f"{'raw pty echo (baseline)':<34}{b50:>10.3f}{_p99(base):>10.3f}")
    print(f"{'command round trip (GET_STATUS)':<34}{r50:>10.3f}{_p99(rtt):>10.3f}")
    print(
        f"{'cut -> gates closed (STATUS)':<34}{statistics.median(close):>10.1f}{max(close):>10.1f}"
    )
    print(f"round trip / raw pty: {r50 / b50:.1f}x   (the servo model's travel time is 333 ms)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="leafbot bench cutter", description=__doc__)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
