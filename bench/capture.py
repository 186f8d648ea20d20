"""`leafbot bench capture`: would the robot capture the leaves it calls viable?

A quick stand-in for `leafbot demo` when tuning perception or the viability check: for each
seeded scene (the demo's canopy in front of the home camera), one noisy frame is rendered,
perception runs on it (the perception service's conversion, blade pixels and hidden
outlines), every leaf is checked as the orchestrator checks it (size, the arm's check
against the cloud, the hidden outline), and every viable leaf is judged by the world's
rules at the cut pose the check chose, swept along the move there (the joint move from
home, then the line). No processes and no re-perception: a first view's every viable leaf
on a canopy nothing has touched yet, not the ones a trial would pick in turn; its rate is
not a demo's (on seeds 41-80 it ran above the demo's on 11-40: a trial's later attempts, on
a canopy already pushed and cut, do worse), so compare settings with it and check the
winner with `leafbot demo`.

Each `--set` (repeatable, `key=value`, or several separated by spaces) is run against the
defaults on the same scenes (the baseline); it prints viable, captured (and the rate), cut
clean, the reachable leaves left out as partly hidden ("hidden"), those of them judged as
the orchestrator's fallback would try them, in a view where no leaf seen whole was
captured, until one is ("fallback", orchestrator.fallback_hidden_outline; they count as
viable), the leaves left out for an unsure stem end ("unsure",
orchestrator.min_stem_confidence), the scenes with at least one leaf captured ("scenes": a
trial that drains its first view gets a leaf there), collisions, and why the others failed:
a collision, the blade not in the chamber past its side ("width"), through its slot
("slot") or out of its opening ("base out": the cut pose lies inside the blade), or a
reversed midrib ("flip"); and the mean robot seconds of a viable leaf's moves, as the
orchestrator makes them: out to the offset pose, in along the line, back home.

`--collisions` also prints a line per collision of the defaults: the branch hit (its radius),
on which move (the joint move "out" or the line "in"), how many points of its hit part the
camera saw, how many points of the frame's cloud, of that cloud less the blades and of the
cloud the check tested (less the target's own box and petiole too) lie near that part, how
many of those seen pixels lie in perception's blade mask or in its margin, how far the
target's petiole base is from the branch, and why the check let the move through
(`collision_cause`), then a count of those causes. It says whether a collision was
perception's (a branch seen but left out with a blade), the check's, or the camera's (a
branch not seen).

`--images DIR` also writes a picture per scene of the defaults, `capture-<seed>.png`: the
home camera's frame with perception's blade pixels tinted, every candidate's stem point (a
cyan circle), and each viable leaf's cut point as a ring coloured by how it was judged
(`JUDGED_COLOURS`: captured, or why not), labelled with its candidate id and that; the part
of a branch a collision hit is drawn as red dots.

`--bound` also prints, per viable leaf, the quickest the joint moves could be at all: out
to the offset pose and home from the retreat pose (the short line back from the cut) over
all of the check's 50 approaches and every IK branch found from 24 random seeds, with no
clearance asked ("out_min_s", "home_min_s"), and the floor of a retrieval's actuation: those
two, the line in as planned, the cutter's close and the short line back ("floor_s"). It
says how much a better choice of approach could still win, and where the time goes that
no choice wins back (the reorientation from home's view to the approach along the leaf).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from leafbot.config import Config
    from leafbot.services.arm.kinematics import ArmModel
    from leafbot.services.arm.service import Planner
    from leafbot.services.perception.types import LeafDetector

FAILURES = ("collision", "flip", "width", "slot", "base out", "deep")
# mean robot seconds per viable leaf: the joint move out, the line in, the way back home
MOVES = ("out_s", "in_s", "back_s")
# with --bound: the quickest joint moves out and home over every approach and IK branch,
# and the floor of the retrieval's actuation (robot seconds, mean per viable leaf)
BOUNDS = ("out_min_s", "home_min_s", "floor_s")
#: --images: each viable leaf's cut point, by how it was judged (FAILURES and "captured")
JUDGED_COLOURS: dict[str, tuple[int, int, int]] = {
    "captured": (40, 220, 40),
    "collision": (235, 30, 30),
    "flip": (170, 80, 255),
    "width": (230, 60, 220),
    "slot": (230, 60, 220),
    "base out": (255, 150, 0),
    "deep": (160, 160, 160),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=41, help="first scene seed (default 41)")
    p.add_argument("--count", type=int, default=20, help="scenes (default 20)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a configuration to compare with the defaults, e.g. arm.capture_margin_m=0.005 "
        "(repeatable: each is one configuration; several KEY=VALUE separated by spaces in "
        "one --set are one configuration)",
    )
    p.add_argument(
        "--collisions",
        action="store_true",
        help="also a line per collision of the defaults: which branch, on which move, and "
        "whether the camera saw it and the check's cloud held it",
    )
    p.add_argument(
        "--bound",
        action="store_true",
        help="also the quickest moves any approach and IK branch allows (slow: about a "
        "second per viable leaf)",
    )
    p.add_argument(
        "--images",
        metavar="DIR",
        help="also a picture per scene of the defaults here: capture-<seed>.png",
    )


class View(NamedTuple):
    """One scene as the robot's check saw it: the world, the frame, what perception
    published from it, and the arm's cloud of it."""

    canopy: Any
    frame: Any
    leaves: Any
    cache: Any


@dataclass
class Judged:
    """What `--images` draws of one view: what perception published from it (set by
    `judge_view`), and per viable leaf {"candidate", "cut", "why", "hit_m"} (`judge_leaf`)."""

    leaves: Any = None
    viable: list[dict] = field(default_factory=list)


class Setup(NamedTuple):
    """What one configuration judges with: made once, used on every scene."""

    cfg: Config
    model: ArmModel
    planner: Planner
    detector: LeafDetector
    bound: bool = False


def setup(cfg: Config, bound: bool = False) -> Setup:
    from leafbot.services.arm.service import Planner
    from leafbot.services.perception.service import make_detector, service_params
    from leafbot.services.world.layout import arm_model

    model = arm_model(cfg)
    detector = make_detector(cfg.perception.method, service_params(cfg))  # as the service runs it
    return Setup(cfg, model, Planner.from_config(model, cfg.arm), detector, bound)


def move_floor(
    s: Setup, cut, travel_m: float, seeds_out: list[np.ndarray], seeds_home: list[np.ndarray]
) -> tuple[float, float]:
    """(out, home): the quickest joint moves from home to the offset pose `travel_m` back
    along the approach and from the retreat pose (`arm.retreat_back_m` back) home, over all
    of the check's approaches about `cut` and every IK branch found, with no clearance. The
    descents start from the given seeds too (the check's own joints: its moves are among
    those compared), home and 24 random vectors."""
    from scipy.spatial.transform import Rotation

    from leafbot.services.arm.service import turned_approach

    model, planner = s.model, s.planner
    home = model.home_q
    r_cut = Rotation.from_quat(cut.quat_array())
    best = {"out": np.inf, "home": np.inf}
    for variant in planner.approach_variants:
        r = turned_approach(r_cut, variant)
        z = r.as_matrix()[:, 2]
        for which, back_m, seeds in (
            ("out", travel_m, seeds_out),
            ("home", s.cfg.arm.retreat_back_m, seeds_home),
        ):
            position = cut.position_array() - z * back_m
            for q in model.ik_solutions(
                position, r.as_quat(), "cutter", seeds, home, n_random_seeds=24
            ):
                best[which] = min(best[which], planner.joint_move(home, q).duration_s)
    return best["out"], best["home"]


def scene_frames(s: Setup, seeds: range):
    """(seed, canopy, DepthFrame) of the home camera's first view of each scene."""
    from leafbot.schemas import DepthFrame, Header, Intrinsics, NDArray, Pose
    from leafbot.services.world.layout import make_canopy
    from leafbot.services.world.render import DepthRenderer, intrinsics_d435

    cam = s.model.fk(s.model.home_q, "camera")
    k = intrinsics_d435(s.cfg.camera.width)
    for seed in seeds:
        canopy = make_canopy(s.cfg, seed, s.model)
        rng = np.random.default_rng([seed, 3])
        depth = DepthRenderer(canopy).render(cam.position, cam.quat_xyzw, k, rng).depth_m
        yield (
            seed,
            canopy,
            DepthFrame(
                header=Header(stamp_ns=0, seq=seed, frame_id="camera", source="bench"),
                depth=NDArray.from_numpy(np.round(depth * 1000).astype(np.uint16)),
                intrinsics=Intrinsics(fx=k[0], fy=k[1], cx=k[2], cy=k[3], width=k[4], height=k[5]),
                camera_pose=Pose.from_arrays(cam.position, cam.quat_xyzw),
            ),
        )


def judge_view(
    s: Setup,
    canopy,
    frame,
    collisions: list[dict] | None = None,
    judged: Judged | None = None,
) -> Counter:
    """Check every leaf of one view as the orchestrator does (what perception publishes,
    the size filter, the arm's check, the hidden outline); judge the viable ones. With
    `collisions`, each collision's account (`explain_collision`) is appended to it; with
    `judged`, the view's candidates and each viable leaf's judgement go there."""
    from leafbot.schemas import Header
    from leafbot.services.arm.service import CloudCache, check_leaf
    from leafbot.services.orchestrator.retrieval import (
        plan_retrieval,
        reachable_verdict,
        reason_kind,
        size_ok,
    )
    from leafbot.services.perception.service import process

    cfg, model, planner = s.cfg, s.model, s.planner
    header = Header(stamp_ns=0, seq=frame.header.seq, frame_id="camera", source="bench")
    leaves = process(s.detector, frame, header, 0)
    cache = CloudCache.from_config(cfg.arm)
    cache.set_frame(frame)
    cache.set_leaves(leaves)
    view = View(canopy, frame, leaves, cache)
    out: Counter = Counter()
    if judged is not None:
        judged.leaves = leaves
    o = cfg.orchestrator
    # the reachable leaves seen only in part that the orchestrator's fallback would try
    # (orchestrator.fallback_hidden_outline): judged only if no leaf seen whole was captured
    fallback: list = []
    for c in leaves.candidates:
        if not size_ok(c, o.min_leaf_length_m, o.max_leaf_length_m)[0]:
            continue
        plan = plan_retrieval(c, o.petiole_margin_m, o.offset_beyond_tip_m)
        res = check_leaf(
            planner,
            cache,
            model.home_q,
            plan.cut_pose,
            plan.offset_pose,
            c.pose_base,
            c.size_m,
            c.stem_base,
        )
        if not res.viable:
            continue
        viable, why, is_fallback = reachable_verdict(
            c, o.max_hidden_outline, o.fallback_hidden_outline, o.min_stem_confidence
        )
        if not viable:
            out["partly hidden" if reason_kind(why) == "partly hidden" else "unsure stem"] += 1
            if is_fallback:
                fallback.append((c, plan, res))
            continue
        judge_leaf(s, view, c, plan, res, out, collisions, judged)
    if fallback and not out["captured"]:
        for c, plan, res in fallback:  # until one is captured: then the trial has its leaf
            out["partly hidden"] -= 1
            out["fallback"] += 1
            judge_leaf(s, view, c, plan, res, out, collisions, judged)
            if out["captured"]:
                break
    out["a leaf"] = int(out["captured"] > 0)
    return out


def judge_leaf(
    s: Setup, view: View, c, plan, res, out: Counter, collisions, judged: Judged | None = None
) -> None:
    """Judge one viable leaf at the cut pose the check chose, swept along the moves there;
    count it (and how it failed, and its moves' robot seconds) in `out`, and with `judged`
    add {"candidate", "cut", "why", "hit_m"} (the branch axis points a collision hit) to
    its viable leaves."""
    from scipy.spatial.transform import Rotation

    from leafbot.schemas import Pose
    from leafbot.services.arm.errors import PlanningError
    from leafbot.services.world.judge import judge_cut

    cfg, model, planner = s.cfg, s.model, s.planner
    out["viable"] += 1
    to_offset = planner.joint_move(model.home_q, np.asarray(res.offset_joints_rad))
    line = planner.linear_move(to_offset.goal, res.cut_pose, "cutter")
    sweeps: dict[str, list] = {"out": [], "in": []}
    for name, traj, dt in (("out", to_offset, 0.05), ("in", line, 0.02)):
        for q in traj.sampled(dt)[1]:
            pose = model.fk(q, "cutter")
            sweeps[name].append((pose.position, pose.quat_xyzw))
    sweep = sweeps["out"] + sweeps["in"]
    # the robot time of the retrieval's moves, as the orchestrator makes them: out to
    # the offset pose, the line on to the cut pose, and back (the short line and home
    # where the check found that clear, else back along the line and home; where that
    # line cannot be planned, home from the cut pose, as the orchestrator goes)
    back_s, back_goal = 0.0, line.goal
    try:
        to = res.offset_pose if res.retreat_pose is None else res.retreat_pose
        back = planner.linear_move(line.goal, to, "cutter")
        back_s, back_goal = back.duration_s, back.goal
    except PlanningError:
        out["home direct"] += 1
    home = planner.joint_move(back_goal, model.home_q)
    out["out_s"] += to_offset.duration_s
    out["in_s"] += line.duration_s
    out["back_s"] += back_s + home.duration_s
    if s.bound:
        travel = float(
            np.linalg.norm(plan.offset_pose.position_array() - plan.cut_pose.position_array())
        )
        # the short line back from the cut pose the check chose (no clearance asked)
        z_cut = Rotation.from_quat(cut_q := res.cut_pose.quat_array()).as_matrix()[:, 2]
        back_at = res.cut_pose.position_array() - z_cut * cfg.arm.retreat_back_m
        short = planner.linear_move(line.goal, Pose.from_arrays(back_at, cut_q), "cutter")
        out_min, home_min = move_floor(s, plan.cut_pose, travel, [to_offset.goal], [short.goal])
        out["out_min_s"] += out_min
        out["home_min_s"] += home_min
        out["floor_s"] += (
            out_min + line.duration_s + cfg.cutter.close_time_s + short.duration_s + home_min
        )
    # the leaf the robot was after: the one whose stem (or centre) is nearest its stem
    aim = c.pose_base.position_array() if c.stem_base is None else np.asarray(c.stem_base)
    canopy = view.canopy
    target = min(canopy.leaves, key=lambda leaf: np.linalg.norm(leaf.blade_start_m - aim))
    cut = res.cut_pose
    j = judge_cut(
        canopy,
        canopy.leaf_ids,
        cut.position_array(),
        cut.quat_array(),
        sweep,
        target_id=target.leaf_id,
    )
    if target.leaf_id in j.captured_ids:
        out["captured"] += 1
        out["clean"] += j.category == "clean"
        if judged is not None:
            judged.viable.append({"candidate": c, "cut": cut, "why": "captured", "hit_m": None})
        return
    r = Rotation.from_quat(cut.quat_array()).as_matrix()
    local = (target.blade_vertices_m - cut.position_array()) @ r
    midrib = Rotation.from_quat(c.pose_base.quat_array()).as_matrix()[:, 0]
    if j.collision:
        why = "collision"
        if collisions is not None:
            collisions += explain_collision(view, c, cut, sweeps, target, j.collision_branch_ids)
    elif float(midrib @ target.axis) < 0:
        why = "flip"
    elif np.abs(local[:, 0]).max() > planner.box.width_m / 2:
        why = "width"
    elif np.abs(local[:, 1]).max() > planner.box.height_m / 2:
        why = "slot"
    elif local[:, 2].max() > 0:
        why = "base out"
    else:
        why = "deep"
    out[why] += 1
    if judged is not None:
        hit = None
        if j.collision:
            from leafbot.services.world.judge import touched_branch_points

            hit_ids = set(j.collision_branch_ids)
            branches = [b for b in canopy.branches if b.branch_id in hit_ids]
            hit = np.concatenate(
                [np.zeros((0, 3))] + [touched_branch_points(b, sweep) for b in branches]
            )
        judged.viable.append({"candidate": c, "cut": cut, "why": why, "hit_m": hit})


def capture_picture(frame, judged: Judged, title: str) -> Any:
    """A PIL image of one scene's judgement (see the module docs): `judged` as
    `judge_view` fills it."""
    from PIL import Image, ImageDraw
    from scipy.spatial.transform import Rotation

    from leafbot.images import depth_rgb, project_px
    from leafbot.services.perception.service import frame_depth_m

    depth_m = frame_depth_m(frame)
    k = frame.intrinsics
    rgb = depth_rgb(depth_m)
    leaves = judged.leaves
    if leaves is not None and leaves.blade_mask_bits is not None:
        try:
            blade = leaves.blade_mask_bits.to_mask(depth_m.shape)
        except ValueError:
            blade = None
        if blade is not None:
            tint = np.array([40, 90, 160], np.uint16)
            rgb[blade] = ((rgb[blade].astype(np.uint16) + tint) // 2).astype(np.uint8)
    band = 16
    image = Image.new("RGB", (depth_m.shape[1], depth_m.shape[0] + band))
    image.paste(Image.fromarray(rgb), (0, band))
    draw = ImageDraw.Draw(image)
    r_cam = Rotation.from_quat(frame.camera_pose.quat_array())
    p_cam = frame.camera_pose.position_array()

    def uv(p_base: np.ndarray) -> tuple[float, float] | None:
        q = project_px(r_cam.inv().apply(np.asarray(p_base) - p_cam), k.fx, k.fy, k.cx, k.cy)
        return None if q is None else (q[0], q[1] + band)

    if leaves is not None:
        for c in leaves.candidates:
            p = c.pose_base.position_array() if c.stem_base is None else np.asarray(c.stem_base)
            if (q := uv(p)) is not None:
                draw.ellipse([q[0] - 4, q[1] - 4, q[0] + 4, q[1] + 4], outline=(0, 220, 255))
    counts: Counter = Counter()
    for entry in judged.viable:
        why, colour = entry["why"], JUDGED_COLOURS[entry["why"]]
        counts[why] += 1
        if entry["hit_m"] is not None:
            for p in entry["hit_m"]:
                if (q := uv(p)) is not None:
                    draw.ellipse([q[0] - 2, q[1] - 2, q[0] + 2, q[1] + 2], fill=colour)
        if (q := uv(entry["cut"].position_array())) is not None:
            draw.ellipse([q[0] - 9, q[1] - 9, q[0] + 9, q[1] + 9], outline=colour, width=3)
            draw.text((q[0] + 11, q[1] - 6), f"{entry['candidate'].candidate_id} {why}",
                      fill=colour)  # fmt: skip
    summary = ", ".join(f"{n} {why}" for why, n in counts.items()) or "no viable leaf"
    draw.text((4, 2), f"{title}: {summary}", fill=(255, 255, 255))
    return image


def explain_collision(view: View, candidate, cut, sweeps, target, branch_ids) -> list[dict]:
    """One account per branch a viable leaf's retrieval hit (see the module docs)."""
    from scipy import ndimage
    from scipy.spatial.transform import Rotation

    from leafbot.services.world.judge import chamber_collisions, touched_branch_points

    c = candidate
    canopy, frame, leaves, cache = view
    phase = {name: set(chamber_collisions(canopy, sw)) for name, sw in sweeps.items()}
    depth = frame.depth.to_numpy() * frame.depth_scale_m
    k, cam_pose = frame.intrinsics, frame.camera_pose
    r_cam = Rotation.from_quat(cam_pose.quat_array())
    seen_cloud = cache._cloud(frame)
    tested = unmasked = cache.obstacles()
    if tested is not None:
        stem = None if c.stem_base is None else np.asarray(c.stem_base)
        tested = cache.without_target(tested, c.pose_base, c.size_m, stem, cut)
    blade = None if leaves.blade_mask_bits is None else leaves.blade_mask_bits.to_mask(depth.shape)
    to_mask = None if blade is None else ndimage.distance_transform_cdt(~blade, "taxicab")
    poses = [*sweeps["out"], *sweeps["in"], (cut.position_array(), cut.quat_array())]
    out = []
    for bid in branch_ids:
        b = next(b for b in canopy.branches if b.branch_id == bid)
        hp = touched_branch_points(b, poses)  # the part of its axis the chamber hit
        cam = r_cam.inv().apply(hp - cam_pose.position_array())
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(cam[:, 0] / cam[:, 2] * k.fx + k.cx)
            v = np.round(cam[:, 1] / cam[:, 2] * k.fy + k.cy)
        inside = (cam[:, 2] > 0) & (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
        ui, vi = u[inside].astype(int), v[inside].astype(int)
        d = depth[vi, ui]
        seen = (d > 0) & (np.abs(d - cam[inside, 2]) < b.radius_m + 0.006)

        in_mask = in_margin = 0
        if to_mask is not None and seen.any():
            dist = to_mask[vi[seen], ui[seen]]
            in_mask = int(np.count_nonzero(dist == 0))
            in_margin = int(np.count_nonzero((dist > 0) & (dist <= cache.blade_margin_px)))
        move = "+".join(name for name in ("out", "in") if bid in phase[name]) or "final"
        out.append({
            "seed": frame.header.seq, "leaf": target.leaf_id, "branch": bid,
            "radius_mm": round(b.radius_m * 1000, 1), "move": move,
            "hit_points": len(hp), "seen": int(seen.sum()),
            "frame_cloud_near": _points_near(seen_cloud, hp, b.radius_m + 0.004),
            "blade_free_cloud_near": _points_near(unmasked, hp, b.radius_m + 0.004),
            "tested_cloud_near": _points_near(tested, hp, b.radius_m + 0.004),
            "seen_in_blade_mask": in_mask, "seen_in_margin": in_margin,
            "petiole_base_to_branch_mm": round(1000 * _to_segment(target.petiole_base_m, b)),
        })  # fmt: skip
        out[-1]["cause"] = collision_cause(out[-1], b.radius_m)
    return out


#: Why the check let a move through a branch (`collision_cause`), in the order printed.
CAUSES = ("unseen", "left out with the blades", "left out with the target", "in the tested cloud")


def collision_cause(account: dict, radius_m: float) -> str:
    """Why the check let the move through the branch of one `explain_collision` account:
    no point of the frame's cloud near the part hit ("unseen"); some, but none left once
    the blades' pixels were taken out ("left out with the blades"), or once the target's
    own box and petiole were too ("left out with the target"); or some in the cloud the
    check tested, too few to block ("in the tested cloud"). Where the target's petiole
    hangs on that branch, " (its own twig)" is added."""
    if account["frame_cloud_near"] == 0:
        cause = CAUSES[0]
    elif account["blade_free_cloud_near"] == 0:
        cause = CAUSES[1]
    elif account["tested_cloud_near"] == 0:
        cause = CAUSES[2]
    else:
        cause = CAUSES[3]
    own = account["petiole_base_to_branch_mm"] <= 1000 * radius_m + 2.0
    return cause + (" (its own twig)" if own else "")


def _to_segment(p: np.ndarray, branch) -> float:
    """The distance from `p` to the branch's axis (a segment)."""
    ab = branch.end_m - branch.start_m
    t = float(np.clip((p - branch.start_m) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(branch.start_m + t * ab - p))


def _points_near(cloud: np.ndarray | None, axis_m: np.ndarray, within_m: float) -> int:
    """How many points of `cloud` lie within `within_m` of the axis points (every 4th)."""
    if cloud is None or len(cloud) == 0 or len(axis_m) == 0:
        return 0
    gap = np.linalg.norm(cloud[:, None, :] - axis_m[None, ::4, :], axis=2).min(axis=1)
    return int(np.count_nonzero(gap < within_m))


def run(args: argparse.Namespace) -> int:
    from leafbot import config

    setups = {"defaults": setup(config.load(), args.bound)}
    for item in args.set:
        # several keys in one: named without the spaces, so the table keeps its columns
        setups[",".join(item.split())] = setup(config.load(overrides=item.split()), args.bound)
    columns = MOVES + (BOUNDS if args.bound else ())
    seeds = range(args.seed, args.seed + args.count)
    totals = {name: Counter() for name in setups}
    collisions: list[dict] | None = [] if args.collisions else None
    images = Path(args.images) if args.images else None
    if images is not None:
        images.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for n, (seed, canopy, frame) in enumerate(scene_frames(setups["defaults"], seeds), 1):
        for name, s in setups.items():
            ours = name == "defaults"
            judged = Judged() if ours and images is not None else None
            totals[name] += judge_view(s, canopy, frame, collisions if ours else None, judged)
            if judged is not None and images is not None:
                picture = capture_picture(frame, judged, f"seed {seed}, defaults")
                picture.save(images / f"capture-{seed}.png")
        done = totals["defaults"]
        print(
            f"scene {n}/{args.count} (seed {seeds[n - 1]}): defaults so far viable "
            f"{done['viable']}, captured {done['captured']} ({time.perf_counter() - t0:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
    print(
        f"first views of seeds {seeds.start}-{seeds.stop - 1}: every leaf the check calls "
        "viable, judged at the cut pose it chose"
    )
    wn = max(len(name) for name in totals) + 2
    head = (
        f"{'':{wn}}{'viable':>7}{'captured':>9}{'rate':>7}{'clean':>6}{'hidden':>7}"
        f"{'fallback':>9}{'unsure':>7}{'scenes':>7}"
    )
    print(head + "".join(f"{f:>10}" for f in FAILURES) + "".join(f"{k:>11}" for k in columns))
    ref = totals["defaults"]
    for name, t in totals.items():
        rate = t["captured"] / t["viable"] if t["viable"] else float("nan")
        line = (
            f"{name:{wn}}{t['viable']:7d}{t['captured']:9d}{rate:7.2f}{t['clean']:6d}"
            f"{t['partly hidden']:7d}{t['fallback']:9d}{t['unsure stem']:7d}{t['a leaf']:7d}"
            + "".join(f"{t[f]:10d}" for f in FAILURES)
            + "".join(
                f"{t[k] / t['viable'] if t['viable'] else float('nan'):11.2f}" for k in columns
            )
        )
        if name != "defaults" and ref["viable"] and ref["captured"]:
            base_rate = ref["captured"] / ref["viable"]
            line += f"   rate {rate / base_rate:.2f}x the defaults'"
        print(line)
    for name, t in totals.items():
        if t["home direct"]:
            print(
                f"{name}: the way back along the line could not be planned for "
                f"{t['home direct']} viable leaves: home from the cut pose (its time counted)"
            )
    if collisions is not None:
        print(
            f"collisions of the defaults: {len(collisions)} (a branch hit by a viable leaf's moves)"
        )
        for row in collisions:
            print("  " + "  ".join(f"{k} {v}" for k, v in row.items()))
        if collisions:
            causes = [row["cause"] for row in collisions]
            own = sum(c.endswith("(its own twig)") for c in causes)
            print(
                "branches hit, by why the check let the move through: "
                + ", ".join(f"{sum(c.startswith(k) for c in causes)} {k}" for k in CAUSES)
                + f"; {own} of them the twig the target hangs on"
            )
    if images is not None:
        print(f"pictures: {images}/capture-<seed>.png")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="leafbot bench capture", description=__doc__)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
