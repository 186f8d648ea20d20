"""`leafbot bench NAME`: the benchmarks under `bench/`, one sub-choice each.

Add a benchmark by adding its name and module to `BENCHES`: the module provides
`add_arguments(parser)` and `run(args) -> int` (and its own `main(argv)`).
"""

from __future__ import annotations

import argparse
import importlib

BENCHES: dict[str, tuple[str, str]] = {
    "perception": ("leafbot.bench.perception", "both perception methods on simulated canopies"),
    "record": ("leafbot.bench.record", "recorder throughput, replay speed, loss"),
    "bus": ("leafbot.bench.bus", "depth frames through a router: Bus vs raw zenoh"),
    "cutter": ("leafbot.bench.cutter", "command round trip over the pty, cut to gates closed"),
    "arm": ("leafbot.bench.arm", "IK, viability check against a cloud, retrieval motion time"),
    "camera": ("leafbot.bench.camera", "synthetic D435i frames per second, moving and at rest"),
    "capture": ("leafbot.bench.capture", "first views' viable leaves judged: captured or why not"),
}


def register(subparsers: argparse._SubParsersAction, mcap_subparsers: object) -> None:
    p = subparsers.add_parser("bench", help="run a benchmark (see `leafbot bench -h`)")
    bsub = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    for name, (module, help_text) in BENCHES.items():
        bp = bsub.add_parser(name, help=help_text)
        # Arguments come from the module itself, imported only when its bench runs,
        # except for the cheap argument definitions below.
        importlib.import_module(module).add_arguments(bp)
        bp.set_defaults(func=_runner(module))


def _runner(module: str):
    def run(args: argparse.Namespace) -> int:
        return int(importlib.import_module(module).run(args))

    return run
