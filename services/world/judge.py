"""Judge a cut from the cutter pose at the moment the gates close.

Cutter frame: origin at the centre of the chamber opening, z = approach direction; the
chamber is the box x in [-w/2, w/2], y in [-h/2, h/2], z in [-depth, 0] and the blade sweeps
the opening rectangle (z = 0). Rules, all on the leaf's real (bent, cupped) geometry:

- a leaf is *severed* when its petiole or midrib polyline crosses the opening rectangle;
  the most proximal crossing counts. Its signed distance from the stem point is measured
  along the petiole (negative) or along the midrib (positive);
- a leaf is *captured* when every vertex of its blade lies inside the chamber box;
- the *target* is the given leaf, or else, among leaves that are severed or have at least
  half their blade vertices inside the box, the one that best fits the chamber: highest
  (fraction of blade vertices inside) + (cosine between its midrib and the chamber's depth
  axis) - |stem point to blade plane| / 20 mm;
- a *collision* is the chamber box (swept along the given poses and at the final pose)
  touching a branch cylinder. The target is then pushed aside: category "miss", not
  severed, not captured. Other leaves are judged as if the chamber reached the pose.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .canopy import Branch, Canopy, Leaf
from .errors import InvalidParameterError, UnknownLeafError

Category = Literal["clean", "near_miss", "middle", "miss"]
Pose = tuple[Sequence[float], Sequence[float]]


@dataclass(frozen=True)
class Chamber:
    """The cutter's chamber (FACTS.md: opening 110 x 45 mm, depth 185 mm)."""

    width_m: float = 0.110
    height_m: float = 0.045
    depth_m: float = 0.185


@dataclass(frozen=True)
class CutRules:
    """Category limits on the signed cut distance from the stem point (+ into the blade).
    A petiole cut outside the clean window (too near the blade base, or too near the
    branch) counts as a near miss."""

    clean_min_m: float = 0.002
    clean_max_m: float = 0.015
    near_miss_max_m: float = 0.020
    sweep_step_m: float = 0.005
    sweep_step_rad: float = math.radians(3.0)
    branch_sample_step_m: float = 0.002


TARGET_STEM_SCALE_M = 0.02
CHAMBER = Chamber()
RULES = CutRules()


@dataclass(frozen=True)
class CutJudgement:
    target_id: int | None
    category: Category
    cut_distance_from_stem_m: float | None
    captured_ids: tuple[int, ...]
    severed_ids: tuple[int, ...]
    collateral_ids: tuple[int, ...]
    collision: bool
    collision_branch_ids: tuple[int, ...]


def checked_pose(
    name: str, position: Sequence[float], quat: Sequence[float]
) -> tuple[np.ndarray, Rotation]:
    """(position, rotation) of a pose; InvalidParameterError naming `name` unless the
    position is 3 finite numbers and the quaternion 4 of norm 1 (to 1e-3)."""
    try:
        p = np.asarray(position, dtype=float)
        q = np.asarray(quat, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidParameterError(
            name, (position, quat), "position [x,y,z] + quat [x,y,z,w]"
        ) from exc
    if (
        p.shape != (3,)
        or q.shape != (4,)
        or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q)))
    ):
        raise InvalidParameterError(name, (position, quat), "position [x,y,z] + quat [x,y,z,w]")
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise InvalidParameterError(name, quat, "a unit quaternion [x, y, z, w]")
    return p, Rotation.from_quat(q)


def _to_cutter(points_m: np.ndarray, p: np.ndarray, r: Rotation) -> np.ndarray:
    return (points_m - p) @ r.as_matrix()


def _stem_polyline(leaf: Leaf) -> tuple[np.ndarray, np.ndarray]:
    """Petiole base, stem point, midrib to the tip; and the signed arc position of each."""
    pts = np.concatenate([leaf.petiole_base_m[None], leaf.midrib_m])
    seg = np.linalg.norm(np.diff(leaf.midrib_m, axis=0), axis=1)
    s = np.concatenate([[-leaf.petiole_length_m, 0.0], np.cumsum(seg)])
    return pts, s


def _first_cut(local: np.ndarray, s: np.ndarray, chamber: Chamber) -> float | None:
    z = local[:, 2]
    a, b = z[:-1], z[1:]
    crossing = (a > 0) != (b > 0)
    if not crossing.any():
        return None
    idx = np.nonzero(crossing)[0]
    t = a[idx] / (a[idx] - b[idx])
    xy = local[idx, :2] + t[:, None] * (local[idx + 1, :2] - local[idx, :2])
    inside = (np.abs(xy[:, 0]) <= chamber.width_m / 2) & (np.abs(xy[:, 1]) <= chamber.height_m / 2)
    if not inside.any():
        return None
    s_cut = s[idx] + t * (s[idx + 1] - s[idx])
    return float(s_cut[inside].min())


def _inside_box(local: np.ndarray, chamber: Chamber) -> np.ndarray:
    return (
        (np.abs(local[:, 0]) <= chamber.width_m / 2)
        & (np.abs(local[:, 1]) <= chamber.height_m / 2)
        & (local[:, 2] <= 0.0)
        & (local[:, 2] >= -chamber.depth_m)
    )


def _interpolated_poses(
    poses: list[tuple[np.ndarray, Rotation]], rules: CutRules
) -> tuple[np.ndarray, Rotation]:
    positions = [poses[0][0]]
    rotations = [poses[0][1].as_quat()]
    for (p0, r0), (p1, r1) in itertools.pairwise(poses):
        angle = (r0.inv() * r1).magnitude()
        n = max(
            1,
            math.ceil(np.linalg.norm(p1 - p0) / rules.sweep_step_m),
            math.ceil(angle / rules.sweep_step_rad),
        )
        t = np.linspace(0.0, 1.0, n + 1)[1:]
        slerp = Slerp([0.0, 1.0], Rotation.concatenate([r0, r1]))
        positions.extend(p0 + t[:, None] * (p1 - p0))
        rotations.extend(slerp(t).as_quat())
    return np.array(positions), Rotation.from_quat(np.array(rotations))


def chamber_collisions(
    canopy: Canopy,
    poses: Sequence[Pose],
    chamber: Chamber = CHAMBER,
    rules: CutRules = RULES,
) -> tuple[int, ...]:
    """Branches that the chamber box touches anywhere along the poses (interpolated in
    steps of `rules.sweep_step_m` / `sweep_step_rad`). A branch is a capsule sampled every
    `rules.branch_sample_step_m` along its axis."""
    parsed = [checked_pose("swept_cutter_poses", p, q) for p, q in poses]
    if not parsed or not canopy.branches:
        return ()
    positions, rotations = _interpolated_poses(parsed, rules)
    mats = rotations.as_matrix()  # (P, 3, 3)
    return tuple(
        b.branch_id
        for b in canopy.branches
        if _touched(_axis_samples(b, rules), b.radius_m, positions, mats, chamber).any()
    )


def touched_branch_points(
    branch: Branch, poses: Sequence[Pose], chamber: Chamber = CHAMBER, rules: CutRules = RULES
) -> np.ndarray:
    """The samples of `branch`'s axis (as `chamber_collisions` takes them) that the chamber
    box, swept along `poses`, comes within the branch's radius of: the part it hit."""
    parsed = [checked_pose("swept_cutter_poses", p, q) for p, q in poses]
    pts = _axis_samples(branch, rules)
    if not parsed:
        return pts[:0]
    positions, rotations = _interpolated_poses(parsed, rules)
    return pts[_touched(pts, branch.radius_m, positions, rotations.as_matrix(), chamber)]


def _axis_samples(branch: Branch, rules: CutRules) -> np.ndarray:
    n = max(2, math.ceil(branch.length_m / rules.branch_sample_step_m) + 1)
    t = np.linspace(0.0, 1.0, n)
    return branch.start_m + t[:, None] * (branch.end_m - branch.start_m)  # (N, 3)


def _touched(
    pts: np.ndarray, radius_m: float, positions: np.ndarray, mats: np.ndarray, chamber: Chamber
) -> np.ndarray:
    """Per point: whether the chamber box at any of the poses comes within `radius_m`."""
    half = np.array([chamber.width_m / 2, chamber.height_m / 2, chamber.depth_m / 2])
    box_centre_local = np.array([0.0, 0.0, -chamber.depth_m / 2])
    rel = pts[None, :, :] - positions[:, None, :]  # (P, N, 3)
    local = np.einsum("pnk,pkj->pnj", rel, mats) - box_centre_local
    excess = np.maximum(np.abs(local) - half, 0.0)
    return (np.einsum("pnj,pnj->pn", excess, excess) < radius_m**2).any(axis=0)


def judge_cut(
    canopy: Canopy,
    present_leaf_ids: Iterable[int],
    cutter_position_m: Sequence[float],
    cutter_quat_xyzw: Sequence[float],
    swept_cutter_poses: Sequence[Pose] | None = None,
    *,
    target_id: int | None = None,
    chamber: Chamber = CHAMBER,
    rules: CutRules = RULES,
) -> CutJudgement:
    p, r = checked_pose("cutter pose", cutter_position_m, cutter_quat_xyzw)
    present = sorted({int(i) for i in present_leaf_ids})
    known = set(canopy.leaf_ids)
    unknown = tuple(i for i in present if i not in known)
    if unknown:
        raise UnknownLeafError(unknown, len(canopy.leaves))
    if target_id is not None and target_id not in present:
        raise InvalidParameterError("target_id", target_id, "one of the present leaf ids")

    captured: list[int] = []
    severed: dict[int, float] = {}
    candidates: list[tuple[float, int]] = []
    for leaf_id in present:
        leaf = canopy.leaf(leaf_id)
        inside = _inside_box(_to_cutter(leaf.blade_vertices_m, p, r), chamber)
        if inside.all():
            captured.append(leaf_id)
        pts, s = _stem_polyline(leaf)
        s_cut = _first_cut(_to_cutter(pts, p, r), s, chamber)
        if s_cut is not None:
            severed[leaf_id] = s_cut
        if s_cut is not None or inside.mean() >= 0.5:
            stem_z = abs(_to_cutter(leaf.blade_start_m[None], p, r)[0, 2])
            alignment = float(np.dot(leaf.axis, -r.as_matrix()[:, 2]))
            score = inside.mean() + alignment - stem_z / TARGET_STEM_SCALE_M
            candidates.append((-score, leaf_id))

    poses: list[Pose] = [*list(swept_cutter_poses or []), (p, r.as_quat())]
    hit_branches = chamber_collisions(canopy, poses, chamber, rules)
    collision = bool(hit_branches)

    if target_id is None and candidates:
        target_id = min(candidates)[1]
    category: Category = "miss"
    distance: float | None = None
    if target_id is not None and collision:
        severed.pop(target_id, None)
        if target_id in captured:
            captured.remove(target_id)
    if target_id is not None and target_id in severed:
        distance = severed[target_id]
        if distance < 0.0:
            inside_window = rules.clean_min_m <= -distance <= rules.clean_max_m
            category = "clean" if inside_window else "near_miss"
        elif distance <= rules.near_miss_max_m:
            category = "near_miss"
        else:
            category = "middle"
    collateral = sorted((set(severed) | set(captured)) - {target_id})
    return CutJudgement(
        target_id=target_id,
        category=category,
        cut_distance_from_stem_m=distance,
        captured_ids=tuple(captured),
        severed_ids=tuple(sorted(severed)),
        collateral_ids=tuple(collateral),
        collision=collision,
        collision_branch_ids=hit_branches,
    )


def ideal_cut_pose(leaf: Leaf, petiole_margin_m: float = 0.008) -> tuple[np.ndarray, np.ndarray]:
    """The cutter pose that slides the chamber over the leaf tip first along its midrib:
    z = -axis (tip to stem), x along the blade width, origin on the petiole
    `petiole_margin_m` outside the stem point. On a petiole shorter than margin + 2 mm the
    margin shrinks to the middle of [2 mm, petiole length] so the blade still crosses it."""
    if not math.isfinite(petiole_margin_m) or petiole_margin_m < 0:
        raise InvalidParameterError("petiole_margin_m", petiole_margin_m, "a finite number >= 0")
    margin = min(petiole_margin_m, 0.5 * (leaf.petiole_length_m + RULES.clean_min_m))
    petiole_dir = (leaf.blade_start_m - leaf.petiole_base_m) / leaf.petiole_length_m
    position = leaf.blade_start_m - margin * petiole_dir
    z = -leaf.axis
    x = leaf.width_direction
    y = np.cross(z, x)
    quat = Rotation.from_matrix(np.column_stack([x, y, z])).as_quat()
    return position, quat
