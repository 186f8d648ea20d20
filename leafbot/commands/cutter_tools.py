"""`leafbot cutter emulate` and `leafbot cutter status`: the firmware behind a pty, and a probe.

`leafbot cutter` without a tool runs the cutter service (see `leafbot.cli`).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading


def add_tools(cutter_parser: argparse.ArgumentParser) -> None:
    """Add the `emulate` and `status` tools under the `cutter` service's parser."""
    tools = cutter_parser.add_subparsers(dest="cutter_tool", metavar="TOOL")
    p = tools.add_parser(
        "emulate", help="run the firmware's host build behind a pseudo-terminal until stopped"
    )
    p.add_argument(
        "--link", required=True, help="path of the symlink to the pty (e.g. /tmp/cutter)"
    )
    p.add_argument(
        "--switch",
        choices=("armed", "safe"),
        default="armed",
        help="the safe/armed switch at start (default armed)",
    )
    p.set_defaults(func=emulate)
    p = tools.add_parser("status", help="connect to a cutter, read one status and print it")
    p.add_argument("--port", required=True, help="serial port path, or a USB id such as 2341:003d")
    p.add_argument("--json", action="store_true")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait (default 3)")
    p.set_defaults(func=status)


def emulate(args: argparse.Namespace) -> int:
    from leafbot.services.cutter.firmware_host import FirmwareHost, FirmwareHostError

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        with FirmwareHost(args.link, switch=args.switch) as fw:
            print(
                f"cutter firmware (host build, pid {fw.pid}) on {args.link}; "
                f"switch {args.switch}; Ctrl-C to stop",
                flush=True,
            )
            while not stop.wait(0.5):
                if not fw.alive:
                    print("leafbot cutter emulate: the firmware process exited", file=sys.stderr)
                    return 1
    except FirmwareHostError as exc:
        print(f"leafbot cutter emulate: {exc}", file=sys.stderr)
        return 1
    return 0


def status(args: argparse.Namespace) -> int:
    from leafbot.services.cutter.driver_backend import SerialBackend
    from leafbot.services.cutter.protocol import CutterProtocolError

    try:
        backend = SerialBackend.open(args.port)
    except (CutterProtocolError, OSError) as exc:
        print(f"leafbot cutter status: {args.port}: {exc}", file=sys.stderr)
        return 1
    try:
        s = backend.link.get_status(timeout_s=args.timeout)
        core = backend.poll()
    except CutterProtocolError as exc:
        print(f"leafbot cutter status: {args.port}: {exc}", file=sys.stderr)
        return 1
    finally:
        backend.close()
    out = {
        "armed": s.state.name in ("ARMED", "CUTTING"),
        "state": s.state.name,
        "cuts": s.cut_count,
        "switch": "armed" if s.switch_armed else "safe",
        "fault": s.fault.name.lower(),
        "estop": s.estop_pressed,
        "gate_us": s.gate_us,
        "gates_closed": bool(core and core.gates_closed),
        "firmware": backend.firmware_version,
    }
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:<13}{v}")
    return 0
