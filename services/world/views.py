"""One canopy seen from a camera at a given distance: the scene behind `leafbot world render`
and the perception benchmark.

The camera looks at a jittered point of the canopy's face from a slightly oblique direction;
`distance_m` is from the camera to the canopy's front (the patch is `FRONT_OFFSET_M` deep on
each side of its centre plane). Truth is given in the camera frame (x right, y down, z
forward), metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .canopy import Canopy, generate_canopy
from .errors import InvalidParameterError
from .render import D435Model, DepthRenderer, Intrinsics, intrinsics_d435, look_at_quat
from .render import visible_fraction as _visible_fraction

FRONT_OFFSET_M = 0.06  # half the canopy slab's depth: the camera's range is to its front
DISTANCE_RANGE_M = (0.1, 3.0)
WIDTHS_PX = (848, 640)


@dataclass(frozen=True)
class ViewLeaf:
    """One leaf seen in the frame, in the camera frame."""

    leaf_id: int
    centre_m: np.ndarray
    normal: np.ndarray
    axis: np.ndarray
    length_m: float
    width_m: float
    petiole_base_m: np.ndarray
    blade_start_m: np.ndarray
    # the blade's unoccluded fraction, times the fraction of its outline inside the image
    # (and, given the sensor's depth, times the fraction of its pixels, blade and petiole,
    # with a valid depth)
    visible_fraction: float

    def to_dict(self) -> dict:
        return {
            "leaf_id": self.leaf_id,
            "centre": _r(self.centre_m),
            "normal": _r(self.normal),
            "axis": _r(self.axis),
            "length": round(self.length_m, 5),
            "width": round(self.width_m, 5),
            "petiole_base": _r(self.petiole_base_m),
            "blade_start": _r(self.blade_start_m),
            "visible_fraction": round(self.visible_fraction, 4),
        }


@dataclass(frozen=True)
class View:
    seed: int
    crop: str
    outdoor: bool
    distance_m: float
    camera_position_m: np.ndarray  # in the canopy's (world) frame
    camera_quat_xyzw: np.ndarray
    intrinsics: Intrinsics
    depth_m: np.ndarray  # float32 H x W, 0 = invalid
    leaf_id: np.ndarray  # int32 H x W: leaf id, or render.LABEL_BRANCH / LABEL_BACKGROUND
    leaves: tuple[ViewLeaf, ...]

    def points_m(self) -> np.ndarray:
        """The valid pixels as a cloud in the camera frame (N x 3)."""
        k = self.intrinsics
        v, u = np.nonzero(self.depth_m > 0)
        z = self.depth_m[v, u].astype(np.float64)
        return np.column_stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z])

    def truth_dict(self) -> dict:
        return {
            "seed": self.seed,
            "crop": self.crop,
            "outdoor": self.outdoor,
            "distance_m": self.distance_m,
            "frame": "camera (x right, y down, z forward), metres",
            "intrinsics": [float(x) for x in self.intrinsics],
            "leaves": [leaf.to_dict() for leaf in self.leaves],
        }


def _r(v: np.ndarray) -> list[float]:
    return [round(float(x), 5) for x in v]


def check_distance(distance_m: float) -> float:
    d = float(distance_m)
    if not math.isfinite(d):
        raise InvalidParameterError("distance_m", distance_m, "a finite number of metres")
    if d <= 0:
        raise InvalidParameterError(
            "distance_m", distance_m, "> 0 m: at or below 0 the camera is inside the canopy"
        )
    lo, hi = DISTANCE_RANGE_M
    if not lo <= d <= hi:
        raise InvalidParameterError(
            "distance_m", distance_m, f"{lo}..{hi} m (the D435i's useful range)"
        )
    return d


def view_pose(
    canopy: Canopy, distance_m: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A camera `distance_m` in front of the canopy looking at a jittered point of its face."""
    facing = canopy.facing
    lateral = np.cross([0.0, 0.0, 1.0], facing)
    up = np.array([0.0, 0.0, 1.0])
    target = canopy.centre_m + rng.uniform(-0.12, 0.12) * lateral + rng.uniform(-0.1, 0.1) * up
    view = facing + rng.uniform(-0.25, 0.25) * lateral + rng.uniform(-0.2, 0.2) * up
    view /= np.linalg.norm(view)
    cam = target + (distance_m + FRONT_OFFSET_M) * view
    return cam, look_at_quat(cam, target)


def leaves_in_view(
    canopy: Canopy,
    leaf_id_image: np.ndarray,
    cam: np.ndarray,
    quat: np.ndarray,
    k: Intrinsics,
    depth_m: np.ndarray | None = None,
) -> tuple[ViewLeaf, ...]:
    """Truth, in the camera frame, for every leaf with some of its blade in the frame.
    Given the sensor's depth image, a leaf's pixels without a valid depth (the D435's left
    band, nearer than its minimum range, dropped edges) do not count as seen: a leaf there
    is in the picture but not in the point cloud."""
    vis = _visible_fraction(leaf_id_image, canopy, cam, quat, k)
    if depth_m is not None:
        ids = np.asarray(leaf_id_image).reshape(-1)
        valid = np.asarray(depth_m).reshape(-1) > 0
        seen = ids >= 0
        n_all = np.bincount(ids[seen], minlength=1)
        n_valid = np.bincount(ids[seen & valid], minlength=len(n_all))
        vis = {
            i: f * (n_valid[i] / n_all[i] if i < len(n_all) and n_all[i] else 0.0)
            for i, f in vis.items()
        }
    rot = Rotation.from_quat(quat).as_matrix()

    def to_cam(p: np.ndarray) -> np.ndarray:
        return (np.asarray(p) - cam) @ rot

    leaves = []
    for leaf in canopy.leaves:
        if leaf.leaf_id not in vis:
            continue
        verts = to_cam(leaf.blade_vertices_m)
        in_front = verts[:, 2] > 1e-3
        u = k.fx * verts[:, 0] / np.where(in_front, verts[:, 2], 1.0) + k.cx
        v = k.fy * verts[:, 1] / np.where(in_front, verts[:, 2], 1.0) + k.cy
        inside = in_front & (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
        leaves.append(
            ViewLeaf(
                leaf_id=leaf.leaf_id,
                centre_m=to_cam(leaf.centre_m),
                normal=leaf.normal @ rot,
                axis=leaf.axis @ rot,
                length_m=leaf.length_m,
                width_m=leaf.width_m,
                petiole_base_m=to_cam(leaf.petiole_base_m),
                blade_start_m=to_cam(leaf.blade_start_m),
                visible_fraction=vis[leaf.leaf_id] * float(np.mean(inside)),
            )
        )
    return tuple(leaves)


def render_view(
    seed: int,
    distance_m: float,
    *,
    outdoor: bool = False,
    crop: str = "avocado",
    width_px: int = 848,
    sunlight_factor: float = 1.5,
    noise: bool = True,
) -> View:
    """Scene `seed` of `crop` from `distance_m`, indoors (a lab wall behind) or outdoors
    (ground and far trees, noise times `sunlight_factor`). Bad values raise `WorldError`s."""
    d = check_distance(distance_m)
    if width_px not in WIDTHS_PX:
        raise InvalidParameterError("width_px", width_px, f"one of {WIDTHS_PX}")
    canopy = generate_canopy(seed, crop)  # checks the seed and the crop
    cam, quat = view_pose(canopy, d, np.random.default_rng([seed, 2]))
    model = D435Model(sunlight_factor=sunlight_factor if outdoor else 1.0)
    renderer = DepthRenderer(
        canopy, background="outdoor" if outdoor else "indoor", model=model, seed=seed
    )
    k = intrinsics_d435(width_px)
    frame = renderer.render(cam, quat, k, np.random.default_rng([seed, 7]) if noise else None)
    leaves = leaves_in_view(canopy, frame.leaf_id, cam, quat, k, frame.depth_m)
    return View(seed, crop, outdoor, d, cam, quat, k, frame.depth_m, frame.leaf_id, leaves)
