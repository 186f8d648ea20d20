"""`leafbot bench arm`: IK time, the viability check against a point cloud, retrieval motion time.

A seeded simulated canopy is rendered from the home pose (the D435i model) and each visible
leaf's ideal retrieval (from the world's truth) is checked against the cloud, as the
orchestrator asks the arm. Baselines measured in the same run: IK from a nearby seed versus
from home, and the check without a cloud versus with it. Motion times are robot seconds of
home -> offset -> cut -> back (`arm.retreat_back_m` or to the offset pose) -> home at both
speed presets, next to the paper's 10.6 s mean actuation.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Sequence

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=7, help="scene seed (default 7)")
    p.add_argument("--poses", type=int, default=200, help="IK poses (default 200)")
    p.add_argument("--leaves", type=int, default=40, help="leaves to check (default 40)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a configuration value, e.g. arm.check_approaches=24 (repeatable)",
    )


def _ms(values: list[float]) -> str:
    return f"{statistics.median(values) * 1000:8.2f}"


def run(args: argparse.Namespace) -> int:
    from leafbot import config
    from leafbot.schemas import DepthFrame, Header, Intrinsics, LeafCandidate, NDArray, Pose
    from leafbot.services.arm.clearance import exclude_leaf
    from leafbot.services.arm.service import SPEEDS, CloudCache, Planner, blade_outline
    from leafbot.services.orchestrator.retrieval import plan_retrieval
    from leafbot.services.world.layout import arm_model, make_canopy
    from leafbot.services.world.render import DepthRenderer, intrinsics_d435

    cfg = config.load(overrides=args.set)
    model = arm_model(cfg)
    rng = np.random.default_rng(args.seed)
    lo, hi = model.joint_limits
    lo, hi = np.maximum(lo, -np.pi), np.minimum(hi, np.pi)
    near, home = [], []
    print(f"IK: {args.poses} random reachable poses", file=sys.stderr, flush=True)
    for _ in range(args.poses):
        q = rng.uniform(lo, hi)
        if model.self_collision(q):
            continue
        target = model.fk(q, "cutter")
        seed = q + rng.normal(0.0, 0.05, 6)
        t0 = time.perf_counter()
        model.ik(target.position, target.quat_xyzw, "cutter", seed)
        near.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        model.ik(target.position, target.quat_xyzw, "cutter", None)
        home.append(time.perf_counter() - t0)

    canopy = make_canopy(cfg, args.seed, model)
    cam = model.fk(model.home_q, "camera")
    k = intrinsics_d435(848)
    depth = DepthRenderer(canopy).render(cam.position, cam.quat_xyzw, k, rng)
    frame = DepthFrame(
        header=Header(stamp_ns=0, seq=1, frame_id="camera", source="bench"),
        depth=NDArray.from_numpy(np.round(depth.depth_m * 1000).astype(np.uint16)),
        intrinsics=Intrinsics(fx=k[0], fy=k[1], cx=k[2], cy=k[3], width=k[4], height=k[5]),
        camera_pose=Pose.from_arrays(cam.position, cam.quat_xyzw),
    )
    cache = CloudCache()
    cache.set_frame(frame)
    cloud = cache.points()
    visible = set(np.unique(depth.leaf_id[depth.leaf_id >= 0]).tolist())
    leaves = [leaf for leaf in canopy.leaves if leaf.leaf_id in visible][: args.leaves]
    speeds = {name: Planner.from_config(model, cfg.arm, name) for name in SPEEDS}
    planner = speeds[cfg.arm.speed]
    with_cloud, without, motion = [], [], {name: [] for name in speeds}
    viable = viable_kinematic = 0
    print(f"checks: {len(leaves)} leaves, cloud {len(cloud)} points", file=sys.stderr, flush=True)
    for leaf in leaves:
        c = LeafCandidate(
            candidate_id=leaf.leaf_id,
            pose_camera=Pose(position=(0.0, 0.0, 0.0)),
            pose_base=Pose.from_arrays(leaf.centre_m, leaf.quat_xyzw),
            size_m=(leaf.length_m, leaf.width_m, 0.003),
            stem_base=tuple(float(v) for v in leaf.blade_start_m),
            points=0,
            score=1.0,
        )
        plan = plan_retrieval(c)
        obstacles = exclude_leaf(
            cloud,
            leaf.centre_m,
            leaf.quat_xyzw,
            c.size_m,
            leaf.blade_start_m,
            plan.cut_pose.position_array(),
        )
        # the blade as the service passes it: only approaches that keep it in the chamber
        blade = blade_outline(
            leaf.centre_m,
            leaf.quat_xyzw,
            c.size_m,
            leaf.blade_start_m,
            turn_rad=planner.capture_turn_rad,
        )
        t0 = time.perf_counter()
        kinematic = planner.check(model.home_q, plan.cut_pose, plan.offset_pose, None, blade)
        without.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        res = planner.check(model.home_q, plan.cut_pose, plan.offset_pose, obstacles, blade)
        with_cloud.append(time.perf_counter() - t0)
        viable += res.viable
        viable_kinematic += kinematic.viable
        res = res if res.viable else kinematic  # motion time of a reachable retrieval
        if not res.viable:
            continue
        for name, p in speeds.items():
            # the orchestrator moves to the joints the check validated
            to_offset = p.joint_move(model.home_q, res.offset_joints_rad)
            approach = p.linear_move(to_offset.goal, res.cut_pose, "cutter")
            # the way back: the short line where the check found one, else to the offset pose
            back_to = res.retreat_pose if res.retreat_pose is not None else res.offset_pose
            back = p.linear_move(approach.goal, back_to, "cutter")
            home_move = p.joint_move(back.goal, model.home_q)
            motion[name].append(sum(t.duration_s for t in (to_offset, approach, back, home_move)))

    print(f"{'':<44}{'median ms':>9}")
    print(f"{'IK, seed near the answer':<44}{_ms(near)}")
    ratio = statistics.median(home) / statistics.median(near)
    print(f"{'IK, from home (baseline)':<44}{_ms(home)}   ratio {ratio:.1f}x")
    print(f"{'viability check, no cloud (baseline)':<44}{_ms(without)}")
    print(
        f"{f'viability check, {len(cloud)}-point cloud':<44}{_ms(with_cloud)}   ratio "
        f"{statistics.median(with_cloud) / statistics.median(without):.2f}x"
    )
    print(
        f"viable: {viable} of {len(leaves)} visible leaves with the cloud, "
        f"{viable_kinematic} on kinematics alone"
    )
    print(f"{'retrieval motion (robot s)':<44}{'median':>9}{'mean':>8}   paper mean 10.6")
    for name, values in motion.items():
        if values:
            print(
                f"{'  ' + name:<44}{statistics.median(values):9.2f}{statistics.fmean(values):8.2f}"
                f"   ratio to paper {statistics.fmean(values) / 10.6:.2f}"
            )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="leafbot bench arm", description=__doc__)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
