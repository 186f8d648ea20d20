"""Clearance of the cutter's chamber against the latest point cloud (pure numpy).

The chamber is the box x in [-w/2, w/2], y in [-h/2, h/2], z in [-depth, 0] of the cutter
frame (opening 110 x 45 mm, depth 185 mm; FACTS.md). A straight approach at constant
orientation sweeps that box along its own z axis, so the swept volume of the whole line
from the offset pose to the cut pose is one longer box in the cut pose's frame: one
transform of the cloud and one box test, whatever the line's length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class ChamberBox:
    width_m: float = 0.110
    height_m: float = 0.045
    depth_m: float = 0.185
    # the cutter body behind the chamber (gear train, servo, adaptor plate), as a box
    body_depth_m: float = 0.04


def voxel_downsample(points_m: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point (the first) per occupied voxel."""
    if len(points_m) == 0:
        return points_m.reshape(0, 3)
    cells = np.floor(points_m / voxel_m).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    flat = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]  # one int per voxel
    _, idx = np.unique(flat, return_index=True)
    return points_m[np.sort(idx)]


def to_frame(points_m: np.ndarray, position_m: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """Points (base frame) expressed in the frame at `position_m` / `quat_xyzw`."""
    r = Rotation.from_quat(quat_xyzw).as_matrix()
    return (points_m - position_m) @ r


def exclude_leaf(
    points_m: np.ndarray,
    leaf_position_m: np.ndarray,
    leaf_quat_xyzw: np.ndarray,
    leaf_size_m: tuple[float, float, float],
    stem_m: np.ndarray | None,
    cut_position_m: np.ndarray,
    margin_m: float = 0.012,
    band_m: float = 0.01,
) -> np.ndarray:
    """The cloud without the target leaf's blade (its box, grown by `margin_m`, and across
    the blade by `band_m` more for its cup and bend and the noise) and its petiole (points
    within `margin_m` of the segment from the stem to the cut point)."""
    local = to_frame(points_m, leaf_position_m, leaf_quat_xyzw)
    length, width, thickness = leaf_size_m
    in_blade = (
        (np.abs(local[:, 0]) <= length / 2 + margin_m)
        & (np.abs(local[:, 1]) <= width / 2 + margin_m)
        & (np.abs(local[:, 2]) <= thickness / 2 + margin_m + band_m)
    )
    keep = ~in_blade
    if stem_m is not None:
        a, b = np.asarray(stem_m, dtype=float), np.asarray(cut_position_m, dtype=float)
        ab = b - a
        t = np.clip(((points_m - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        d = np.linalg.norm(points_m - (a + t[:, None] * ab), axis=1)
        keep &= d > margin_m
    return points_m[keep]


def points_in_swept_box(
    local_points_m: np.ndarray, travel_m: float, box: ChamberBox, margin_m: float
) -> int:
    """How many points (in the cut pose's frame) lie in the chamber swept back `travel_m`
    along -z (the approach from the offset pose), grown by `margin_m` on every side."""
    if len(local_points_m) == 0:
        return 0
    p = local_points_m
    inside = (
        (np.abs(p[:, 0]) <= box.width_m / 2 + margin_m)
        & (np.abs(p[:, 1]) <= box.height_m / 2 + margin_m)
        & (p[:, 2] <= margin_m)
        & (p[:, 2] >= -(box.depth_m + box.body_depth_m + travel_m + margin_m))
    )
    return int(np.count_nonzero(inside))


def points_in_box_at_poses(
    points_m: np.ndarray,
    positions_m: np.ndarray,
    rotations: np.ndarray,
    box: ChamberBox,
    margin_m: float,
) -> int:
    """Largest count of cloud points inside the chamber box over a sequence of cutter poses
    (`rotations` as (P, 3, 3) matrices): a check of a joint-space move, sampled."""
    worst = 0
    half = np.array([box.width_m / 2 + margin_m, box.height_m / 2 + margin_m])
    z_lo = -(box.depth_m + box.body_depth_m + margin_m)
    positions_m = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    if len(points_m) == 0 or len(positions_m) == 0:
        return 0
    # Only points within the box's reach (its farthest corner from the cutter's origin) of
    # some pose can lie in it: the rest are dropped once, with a tree over the poses.
    reach = float(np.sqrt(half[0] ** 2 + half[1] ** 2 + max(margin_m, -z_lo) ** 2))
    gap, _ = cKDTree(positions_m).query(points_m, distance_upper_bound=reach * (1 + 1e-9))
    points_m = points_m[np.isfinite(gap)]
    if len(points_m) == 0:
        return 0
    for pos, rot in zip(positions_m, rotations, strict=True):
        local = (points_m - pos) @ rot
        inside = (
            (np.abs(local[:, 0]) <= half[0])
            & (np.abs(local[:, 1]) <= half[1])
            & (local[:, 2] <= margin_m)
            & (local[:, 2] >= z_lo)
        )
        worst = max(worst, int(np.count_nonzero(inside)))
    return worst
