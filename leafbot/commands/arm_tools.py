"""`leafbot arm fk` and `leafbot arm ik`: the arm model from the command line.

Joints in radians (the kinova-ros convention); poses of the cutter frame by default, in the
arm's base frame, position [x, y, z] m and quaternion [x, y, z, w]. `leafbot arm` without a
tool runs the arm service.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_tools(arm_parser: argparse.ArgumentParser) -> None:
    tools = arm_parser.add_subparsers(dest="arm_tool", metavar="TOOL")
    p = tools.add_parser("fk", help="forward kinematics: joints -> pose")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--joints", help="q1,...,q6 in radians")
    g.add_argument("--joints-file", help="a JSON list of joint vectors")
    p.add_argument("--frame", default="tool", choices=("tool", "cutter", "camera"))
    p.add_argument("--variant", default="j2n6s300", choices=("j2n6s300", "j2s6s300"))
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=fk_command)
    p = tools.add_parser(
        "ik", help="inverse kinematics (joint limits, no collisions): pose -> joints"
    )
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--position", help="x,y,z in metres")
    g.add_argument("--poses-file", help='a JSON list of {"position": [...], "orientation": [...]}')
    p.add_argument("--orientation", default="0,0,0,1", help="qx,qy,qz,qw (default identity)")
    p.add_argument("--frame", default="tool", choices=("tool", "cutter", "camera"))
    p.add_argument("--variant", default="j2n6s300", choices=("j2n6s300", "j2s6s300"))
    p.add_argument("--seed", help="q1,...,q6 to start from (default home)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=ik_command)


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError as exc:
        raise ValueError(f"{what}: {text!r} is not {n} comma-separated numbers") from exc
    if len(values) != n:
        raise ValueError(f"{what}: expected {n} numbers, got {len(values)}")
    return values


def _load_json(path: str) -> object:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: {exc}") from exc


def _model(args: argparse.Namespace):
    from leafbot import config
    from leafbot.services.world.layout import arm_model

    cfg = config.replace(config.load(), arm={"variant": args.variant})
    return arm_model(cfg)


def fk_command(args: argparse.Namespace) -> int:
    from leafbot.services.arm.errors import ArmError

    try:
        if args.joints is not None:
            batch, single = [_floats(args.joints, 6, "--joints")], True
        else:
            data = _load_json(args.joints_file)
            if not isinstance(data, list):
                raise ValueError(f"{args.joints_file}: expected a JSON list of joint vectors")
            batch, single = data, False
        model = _model(args)
        out = []
        for q in batch:
            p = model.fk(q, args.frame)
            out.append(
                {
                    "position": [float(v) for v in p.position],
                    "orientation": [float(v) for v in p.quat_xyzw],
                }
            )
    except (ValueError, ArmError) as exc:
        print(f"leafbot arm fk: {exc}", file=sys.stderr)
        return 2
    result = out[0] if single else out
    if args.json or not single:
        print(json.dumps(result))
    else:
        print("position    " + " ".join(f"{v:.6f}" for v in out[0]["position"]))
        print("orientation " + " ".join(f"{v:.6f}" for v in out[0]["orientation"]))
    return 0


def ik_command(args: argparse.Namespace) -> int:
    from leafbot.services.arm.errors import ArmError

    try:
        if args.position is not None:
            poses = [
                {
                    "position": _floats(args.position, 3, "--position"),
                    "orientation": _floats(args.orientation, 4, "--orientation"),
                }
            ]
            single = True
        else:
            poses = _load_json(args.poses_file)
            if not isinstance(poses, list):
                raise ValueError(f"{args.poses_file}: expected a JSON list of poses")
            single = False
        seed = _floats(args.seed, 6, "--seed") if args.seed else None
        model = _model(args)
    except (ValueError, ArmError) as exc:
        print(f"leafbot arm ik: {exc}", file=sys.stderr)
        return 2
    out = []
    for pose in poses:
        try:
            if not isinstance(pose, dict) or "position" not in pose:
                raise ValueError(f"{pose!r} is not {{'position': [...], 'orientation': [...]}}")
            res = model.ik(
                pose["position"], pose.get("orientation", [0, 0, 0, 1]), args.frame, seed
            )
            if res.joints is None:
                out.append({"joints": None, "reason": str(res.reason)})
            else:
                out.append({"joints": [float(v) for v in res.joints]})
        except (ValueError, ArmError) as exc:  # a bad pose: its own answer, the rest go on
            out.append({"joints": None, "reason": str(exc)})
    result = out[0] if single else out
    if args.json or not single:
        print(json.dumps(result))
    elif out[0]["joints"] is None:
        print(f"no solution: {out[0]['reason']}")
    else:
        print("joints " + " ".join(f"{v:.6f}" for v in out[0]["joints"]))
    return 0 if not single or out[0]["joints"] is not None else 1
