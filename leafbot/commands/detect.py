"""`leafbot detect INPUT...`: run a perception method on depth archives, clouds, recordings."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction, mcap_subparsers: object) -> None:
    p = subparsers.add_parser(
        "detect",
        help="detect leaves in .npz depth archives, .ply/.pcd clouds or .mcap recordings",
    )
    p.add_argument("inputs", nargs="+", metavar="INPUT")
    p.add_argument("--method", choices=("paper", "default"), default="default")
    p.add_argument(
        "--set",
        dest="params",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a parameter of the method, e.g. --set min_score=0.5 (repeatable)",
    )
    p.add_argument(
        "--service-params",
        action="store_true",
        help="start from the parameters the perception service runs the method with "
        "(perception.max_points and [perception.<method>] of the configuration) instead of "
        "the detector's own defaults; --set goes over them",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="the configuration for --service-params (default: the shipped one)",
    )
    p.add_argument("--out", metavar="DIR", help="write <input stem>.json (and .png) here")
    p.add_argument("--image", action="store_true", help="also write <stem>.png (needs --out)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from leafbot.services.perception import io
    from leafbot.services.perception.errors import PerceptionError
    from leafbot.services.perception.leafseg import parse_params
    from leafbot.services.perception.service import make_detector

    if args.config and not args.service_params:
        print("leafbot detect: --config is for --service-params", file=sys.stderr)
        return 2
    try:
        params = parse_params(args.params)
        if args.service_params:
            from leafbot.config import ConfigError, load
            from leafbot.services.perception.service import service_params

            try:
                cfg = load(args.config)
            except ConfigError as exc:
                print(f"leafbot detect: {exc}", file=sys.stderr)
                return 2
            params = {**service_params(cfg, args.method), **params}
        detector = make_detector(args.method, params)
    except PerceptionError as exc:
        print(f"leafbot detect: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else None
    if out is None and len(args.inputs) > 1:
        print("leafbot detect: several inputs need --out DIR", file=sys.stderr)
        return 2
    if args.image and out is None:
        print("leafbot detect: --image needs --out DIR", file=sys.stderr)
        return 2
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}  # output stem -> the input that wrote it
    failures = 0
    for name in args.inputs:
        try:
            frames = io.read_input(name)
        except PerceptionError as exc:
            print(f"leafbot detect: {exc}", file=sys.stderr)
            failures += 1
            continue
        if out is None and len(frames) != 1:
            print(f"leafbot detect: {name} holds {len(frames)} frames; use --out DIR",
                  file=sys.stderr)  # fmt: skip
            failures += 1
            continue
        source = Path(name).resolve()
        for frame in frames:
            if out is not None and written.get(frame.name, source) != source:
                # (an .mcap's frames are <stem>_NNNNN: another input's stem may be one)
                print(f"leafbot detect: {name}: not written: {written[frame.name]} wrote "
                      f"{out / frame.name}.json already; give them different names",
                      file=sys.stderr)  # fmt: skip
                failures += 1
                continue
            try:
                if frame.depth_m is not None:
                    result = detector.detect(frame.depth_m, frame.intrinsics)
                else:
                    result = detector.detect_points(frame.points_m)
            except (PerceptionError, ValueError) as exc:
                print(f"leafbot detect: {name}: {exc}", file=sys.stderr)
                failures += 1
                continue
            data = io.result_to_dict(result, frame.depth_m, frame.intrinsics)
            if out is None:
                print(json.dumps(data, indent=2))
                continue
            io.write_json(out / f"{frame.name}.json", data)
            written[frame.name] = source
            if args.image:
                io.write_png(out / f"{frame.name}.png", frame, result)
    return 1 if failures else 0
