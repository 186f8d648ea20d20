"""Recording tools: `leafbot replay`, `sweep`, `mcap cat|diff|recover|export-foxglove`.

Parsers only; each command's code lives in `leafbot.services.recorder` and is imported when
the command runs.
"""

from __future__ import annotations

import argparse


def _replay(args: argparse.Namespace) -> int:
    from leafbot.services.recorder.replay import replay_command

    return replay_command(args)


def _cat(args: argparse.Namespace) -> int:
    from leafbot.services.recorder.cat import cat_command

    return cat_command(
        args.file,
        args.keys,
        args.exclude,
        as_json=args.json,
        start=args.start,
        end=args.end,
        limit=args.limit,
        arrays=args.arrays,
    )


def _diff(args: argparse.Namespace) -> int:
    from leafbot.services.recorder.diff import diff_command

    return diff_command(args.a, args.b, args.keys, as_json=args.json, match_m=args.match_mm / 1e3)


def _recover(args: argparse.Namespace) -> int:
    from leafbot.services.recorder.recover import recover_command

    return recover_command(args.file, args.out)


def _export(args: argparse.Namespace) -> int:
    from leafbot.services.recorder.foxglove import export_command

    return export_command(args.input, args.output, max_points=args.max_points)


def _sweep(args: argparse.Namespace) -> int:
    from leafbot.services.recorder.sweep import sweep_command

    return sweep_command(
        args.file,
        args.grid,
        method=args.method,
        every=args.every,
        max_frames=args.max_frames,
        heatmap=args.heatmap,
        as_json=args.json,
        match_m=args.match_mm / 1e3,
    )


def register(subparsers, mcap_subparsers) -> None:
    from leafbot.cli import _config_args

    p = subparsers.add_parser("replay", help="republish a recording with its recorded timing")
    _config_args(p)
    p.add_argument("file", help="the MCAP recording")
    speed = p.add_mutually_exclusive_group()
    speed.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1.0)")
    speed.add_argument("--max-speed", action="store_true", help="as fast as possible")
    p.add_argument("--loop", action="store_true", help="start again at the end")
    p.add_argument("--start", metavar="T", help="seconds from the first message (or UNIX ns)")
    p.add_argument("--end", metavar="T", help="seconds from the first message (or UNIX ns)")
    p.add_argument("--keys", nargs="+", metavar="PATTERN", help="only these key expressions")
    p.add_argument("--exclude", nargs="+", metavar="PATTERN", help="not these key expressions")
    p.add_argument(
        "--remap", action="append", metavar="FROM=TO", help="rewrite a key prefix (repeatable)"
    )
    p.add_argument(
        "--attempt", metavar="N", help="only retrieval attempt N (or TRIAL.N) of the recording"
    )
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument(
        "--linger",
        type=float,
        default=1.0,
        metavar="S",
        help="keep the session open this long after the last message, so the router reads "
        "it before the connection closes (default 1.0 s)",
    )
    p.set_defaults(func=_replay)

    p = subparsers.add_parser(
        "sweep", help="re-run perception over recorded frames for a parameter grid"
    )
    p.add_argument("file", help="the MCAP recording with camera/depth frames")
    p.add_argument(
        "--grid",
        nargs="+",
        required=True,
        metavar="KEY=VALUES",
        help="eps_m=0.004,0.006,0.008 or min_points=5:20:5 (one or two keys make the heat map)",
    )
    p.add_argument("--method", default="paper", help="perception method (default paper)")
    p.add_argument("--every", type=int, default=1, help="use every Nth frame (default 1)")
    p.add_argument("--max-frames", type=int, default=None, help="at most this many frames")
    p.add_argument("--heatmap", default=None, help="PNG to write (default <file>.sweep.png)")
    p.add_argument("--match-mm", type=float, default=20.0, help="truth match radius in mm")
    p.add_argument("--json", action="store_true", help="the table as JSON")
    p.set_defaults(func=_sweep)

    p = mcap_subparsers.add_parser("cat", help="messages decoded from msgpack (JSON lines)")
    p.add_argument("file")
    p.add_argument("--keys", nargs="+", metavar="PATTERN")
    p.add_argument("--exclude", nargs="+", metavar="PATTERN")
    p.add_argument("--json", action="store_true", help="one JSON object a line")
    p.add_argument("--start", metavar="T")
    p.add_argument("--end", metavar="T")
    p.add_argument("--limit", type=int, default=None, metavar="N")
    p.add_argument(
        "--arrays",
        choices=("summary", "base64"),
        default="summary",
        help="array bytes as a byte count (default) or base64",
    )
    p.set_defaults(func=_cat)

    p = mcap_subparsers.add_parser("diff", help="compare two recordings message by message")
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--keys", nargs="+", metavar="PATTERN")
    p.add_argument("--match-mm", type=float, default=20.0, help="candidate match radius in mm")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_diff)

    p = mcap_subparsers.add_parser("recover", help="a finished copy of a damaged recording")
    p.add_argument("file")
    p.add_argument("-o", "--out", help="output file (default <file>.recovered.mcap)")
    p.set_defaults(func=_recover)

    p = mcap_subparsers.add_parser("export-foxglove", help="a copy the Foxglove app shows in 3D")
    p.add_argument("input")
    p.add_argument("output")
    p.add_argument("--max-points", type=int, default=60000, help="points per cloud (default 60000)")
    p.set_defaults(func=_export)
