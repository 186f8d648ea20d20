"""The `leafbot` command: one entry point for every service and tool."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import logging
import os
import sys
from collections.abc import Sequence

from leafbot import __version__, commands
from leafbot import config as config_mod

SERVICES = {
    "world": "leafbot.services.world.service",
    "camera": "leafbot.services.camera.service",
    "perception": "leafbot.services.perception.service",
    "arm": "leafbot.services.arm.service",
    "cutter": "leafbot.services.cutter.service",
    "orchestrator": "leafbot.services.orchestrator.service",
    "recorder": "leafbot.services.recorder.service",
}


def _config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="a TOML file over the shipped defaults")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one value, e.g. --set perception.method=paper (repeatable)",
    )
    p.add_argument("--robot", help="robot id: keys live under leafbot/<robot>/")
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to, e.g. tcp/192.168.1.10:7447",
    )
    p.add_argument("--mode", choices=("peer", "client", "router"), help="zenoh mode")


def load_config(args: argparse.Namespace, extra: Sequence[str] = ()) -> config_mod.Config:
    overrides = list(args.overrides) + list(extra)
    if getattr(args, "robot", None):
        overrides.append(f"robot={json.dumps(args.robot)}")
    if getattr(args, "connect", None):
        overrides.append(f"zenoh.connect={json.dumps(args.connect)}")
    if getattr(args, "mode", None):
        overrides.append(f"zenoh.mode={json.dumps(args.mode)}")
    return config_mod.load(args.config, overrides)


def run_service(name: str, args: argparse.Namespace, extra: Sequence[str] = ()) -> int:
    from leafbot.runtime import service_context, setup_logging
    from leafbot.services.bus import BusError

    cfg = load_config(args, extra)
    setup_logging(cfg.log_level, name)
    module = importlib.import_module(SERVICES[name])
    check = getattr(module, "check_config", None)  # what only the service can check
    if check is not None:
        try:
            check(cfg)
        except config_mod.ConfigError as exc:
            logging.getLogger("leafbot").error("%s", exc)
            return 2
    try:
        with service_context(name, cfg) as ctx:
            module.run(ctx)
    except BusError as exc:
        logging.getLogger("leafbot").error("%s", exc)
        return 2
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="leafbot",
        description="Detect, localize and cut leaves at the stem: services and tools.",
    )
    parser.add_argument("--version", action="version", version=f"leafbot {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    for name in SERVICES:
        p = sub.add_parser(name, help=f"run the {name} service")
        _config_args(p)
        if name == "recorder":
            p.add_argument("--out", help="the MCAP file to write")
        if name == "world":
            from leafbot.commands.world_tools import add_tools as add_world_tools

            add_world_tools(p)
        if name == "arm":
            from leafbot.commands.arm_tools import add_tools as add_arm_tools

            add_arm_tools(p)
        if name == "cutter":
            p.add_argument("--port", help="serial port path or USB id (serial backend)")
            from leafbot.commands.cutter_tools import add_tools

            add_tools(p)
    p = sub.add_parser("record", help="record bus traffic to MCAP (the recorder service)")
    _config_args(p)
    p.add_argument("--out", help="the MCAP file to write (default runs/session.mcap)")
    p.add_argument("--keys", nargs="+", metavar="PATTERN", help="key expressions to record")
    p.add_argument("--exclude", nargs="+", metavar="PATTERN", default=None)
    p.add_argument("--split-size", type=int, metavar="BYTES", help="new file past this size")
    p.add_argument("--split-duration", type=float, metavar="S", help="new file past this time")

    p = sub.add_parser("router", help="run a Zenoh router (for running services by hand)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable); default: the --zenoh-config "
                   "file's listen.endpoints, else tcp/127.0.0.1:7447")  # fmt: skip
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 router config")

    p = sub.add_parser("demo", help="the whole simulated system on this machine")
    _config_args(p)
    p.add_argument("--trials", type=int, default=3, help="number of trials (default 3)")
    p.add_argument("--seed", type=int, default=11, help="scene seed of the first trial")
    p.add_argument(
        "--time-scale",
        type=float,
        default=None,
        help="simulated hardware runs K times faster than real time (default 5, or the "
        "configuration's sim.time_scale where it sets one)",
    )
    p.add_argument("--out", help="run folder (default runs/<timestamp>/)")
    p.add_argument("--method", choices=("paper", "default"), help="perception method")
    p.add_argument("--no-record", action="store_true", help="do not record the session")
    p.add_argument("--quiet", action="store_true", help="no service logs on the console")

    p = sub.add_parser("config", help="print the merged configuration as JSON")
    _config_args(p)

    p = sub.add_parser("mcap", help="inspect MCAP recordings")
    msub = p.add_subparsers(dest="mcap_command", required=True, metavar="SUBCOMMAND")
    pi = msub.add_parser("info", help="channels, counts, rates, duration, schemas")
    pi.add_argument("file")
    pi.add_argument("--json", action="store_true")
    pi.set_defaults(func=lambda a: _mcap_info(a))
    for name in commands.COMMANDS:
        importlib.import_module(f"leafbot.commands.{name}").register(sub, msub)
    return parser


def _mcap_info(args: argparse.Namespace) -> int:
    from leafbot.services.recorder.inspect import info_command

    return info_command(args.file, as_json=args.json)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _dispatch(args)
    except config_mod.ConfigError as exc:
        print(f"leafbot: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # the reader went away (`leafbot mcap cat ... | head`)
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as exc:  # a file or folder a tool cannot use: say which, no traceback
        if args.command in SERVICES or args.command in ("record", "router", "demo"):
            raise  # (in a service or the demo: a bug or a device, its traceback is wanted)
        print(f"leafbot: {exc}", file=sys.stderr)
        return 1


def _dispatch(args: argparse.Namespace) -> int:
    cmd = args.command
    if any(getattr(args, t, None) for t in ("cutter_tool", "arm_tool", "world_tool")):
        return int(args.func(args))
    if cmd in SERVICES:
        extra = []
        if cmd == "recorder" and args.out:
            extra.append(f"recorder.out={json.dumps(args.out)}")
        if cmd == "cutter" and args.port:
            extra += ["cutter.backend=serial", f"cutter.port={json.dumps(args.port)}"]
        return run_service(cmd, args, extra)
    if cmd == "record":
        extra = []
        if args.out:
            extra.append(f"recorder.out={json.dumps(args.out)}")
        if args.keys:
            extra.append(f"recorder.keys={json.dumps(args.keys)}")
        if args.exclude:
            extra.append(f"recorder.exclude={json.dumps(args.exclude)}")
        if args.split_size is not None:
            extra.append(f"recorder.split_size_bytes={args.split_size}")
        if args.split_duration is not None:
            extra.append(f"recorder.split_duration_s={args.split_duration}")
        return run_service("recorder", args, extra)
    if cmd == "router":
        from leafbot.router import run_router

        return run_router(args.listen, args.zenoh_config)
    if cmd == "demo":
        from leafbot.demo import run_demo

        return run_demo(args)
    if cmd == "config":
        cfg = load_config(args)
        from leafbot.services.perception.service import check_config

        check_config(cfg)  # the detector's parameters too (a ConfigError: exit 2)
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    func = getattr(args, "func", None)
    if func is not None:
        return int(func(args))
    raise AssertionError(cmd)


if __name__ == "__main__":
    sys.exit(main())
