"""The reference paper's leaf detector (Campbell, Dechemi, Karydis), with Open3D.

Pipeline, as the paper describes it: remove statistical outliers; remove the background
beyond a distance from the camera; voxel downsample; DBSCAN; one oriented bounding box per
cluster; keep clusters by point count, box volume and leaf ratio (length / width); the box
pose is the leaf's 6D pose. The paper gives no parameter values: the defaults below are
chosen for a D435i at 0.2-0.3 m (indoor) and leaves 24-86 mm wide, 54-150 mm long, and
are *unverified* against the paper's data. Farther cameras want a larger `eps_m` and a
smaller `min_points` (the paper's observation), and a larger `voxel_m`.

`crop_first` (default True) swaps the first two stages: the background crop is a cheap
numpy mask, the outlier removal a k-nearest-neighbour search, so cropping first removes
most of its work (a far wall is most of a frame). The result is close to, not identical
with, the paper's order: Open3D's statistical outlier removal thresholds each point's mean
neighbour distance at mean + std_ratio * std over the whole cloud, and those statistics
change when the sparse, noisy background is no longer part of the cloud (cropping first is
the stricter of the two). Set `crop_first=False` for the paper's order.

Size limit: a cloud with more than `max_points` valid points is refused with
CloudTooLargeError before any work (default 2,000,000: a 1280x720 frame is 921,600), so a
ten-million-point cloud fails in milliseconds instead of spending minutes in the outlier
search. Downsample such clouds upstream or raise the limit.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from .cloud import as_points, depth_to_points
from .errors import CloudTooLargeError, ParamsError
from .types import Detection, DetectionResult, Intrinsics

_UP_CAMERA = np.array([0.0, -1.0, 0.0])
_RIGHT_CAMERA = np.array([1.0, 0.0, 0.0])
_FORWARD_CAMERA = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class PaperParams:
    """Parameters of `PaperDetector`; every value is checked when the object is made."""

    # Statistical outlier removal (Open3D remove_statistical_outlier).
    nb_neighbors: int = 20
    std_ratio: float = 2.0
    # Background removal: points whose Euclidean range from the camera exceeds this go.
    # 0.5 m keeps a canopy seen from 0.2-0.3 m and its depth (*unverified*).
    max_distance_m: float = 0.5
    # Voxel downsampling: 3 mm leaves ~110 points on the smallest leaf (24 x 54 mm).
    voxel_m: float = 0.003
    # DBSCAN: two voxels of reach; a point inside a flat sheet of 3 mm voxels has ~12
    # neighbours within 6 mm, so 10 keeps leaf interiors and drops stray points.
    eps_m: float = 0.006
    min_points: int = 10
    # Cluster filters (*unverified*: the paper names them, not their values).
    # Points: the smallest leaf gives ~110 downsampled points, the largest ~1,100 facing
    # the camera and up to ~1,700 tilted 35 deg (more voxels per area).
    min_cluster_points: int = 40
    max_cluster_points: int = 3000
    # Box volume (m^3): a flat leaf's box can be arbitrarily thin (quantised depth makes
    # coplanar clusters), so the lower bound is off; 5e-4 m^3 ~ 150 x 86 x 40 mm.
    min_volume_m3: float = 0.0
    max_volume_m3: float = 5e-4
    # Leaf ratio = box length / box width; avocado leaves average 91 / 48 = 1.9.
    min_leaf_ratio: float = 1.2
    max_leaf_ratio: float = 5.0
    # Crop the background before the outlier removal (see the module docs).
    crop_first: bool = True
    # Refuse clouds with more valid points than this (CloudTooLargeError).
    max_points: int = 2_000_000
    # Map each detection back to its input pixels / rows (Detection.pixel_indices).
    trace_pixels: bool = True

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type == "bool":
                if not isinstance(value, bool):
                    raise ParamsError(f"{f.name} must be true or false, got {value!r}")
            elif f.type == "int":
                if isinstance(value, bool) or not isinstance(value, int | np.integer):
                    raise ParamsError(f"{f.name} must be an integer, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, int | float | np.number):
                raise ParamsError(f"{f.name} must be a number, got {value!r}")
            elif not np.isfinite(value):
                raise ParamsError(f"{f.name} must be finite, got {value!r}")
        positive = ("nb_neighbors", "std_ratio", "max_distance_m", "voxel_m", "eps_m")
        positive += ("min_points", "max_cluster_points", "max_volume_m3", "max_points")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ParamsError(f"{name} must be positive, got {getattr(self, name)!r}")
        for low, high in (
            ("min_cluster_points", "max_cluster_points"),
            ("min_volume_m3", "max_volume_m3"),
            ("min_leaf_ratio", "max_leaf_ratio"),
        ):
            if not 0 <= getattr(self, low) <= getattr(self, high):
                raise ParamsError(
                    f"need 0 <= {low} <= {high}, got {getattr(self, low)!r} and "
                    f"{getattr(self, high)!r}"
                )

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> PaperParams:
        """Build from a mapping (a config file section); unknown keys raise ParamsError."""
        allowed = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - allowed
        if unknown:
            raise ParamsError(
                f"unknown PaperParams keys {sorted(unknown)}; allowed keys: {sorted(allowed)}",
                unknown=unknown,
                allowed=allowed,
            )
        return cls(**dict(values))

    def to_dict(self) -> dict[str, Any]:
        """The parameters as a plain dict; `from_dict(p.to_dict()) == p`."""
        return dataclasses.asdict(self)


def pca_box(points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Oriented box from the principal axes of `points_m`: (centre, rotation, extent).

    The fallback when Qhull cannot build a convex hull (coplanar, collinear or fewer than
    four points); the rotation's columns are the box axes.
    """
    mean = points_m.mean(axis=0)
    centred = points_m - mean
    _, axes = np.linalg.eigh(centred.T @ centred)
    axes = axes[:, ::-1].copy()  # largest variance first
    if np.linalg.det(axes) < 0:
        axes[:, 2] = -axes[:, 2]
    local = centred @ axes
    low, high = local.min(axis=0), local.max(axis=0)
    centre = mean + axes @ ((low + high) / 2.0)
    return centre, axes, high - low


def oriented_box(cloud: o3d.geometry.PointCloud) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Open3D's oriented bounding box of `cloud`, or the PCA box where Qhull fails."""
    try:
        box = cloud.get_oriented_bounding_box()
    except RuntimeError:
        return pca_box(np.asarray(cloud.points))
    return np.asarray(box.center), np.asarray(box.R), np.asarray(box.extent)


def box_to_leaf_frame(
    centre_m: np.ndarray, rotation: np.ndarray, extent_m: np.ndarray
) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Re-express a box as a leaf frame (see `types`) and sorted (length, width, thickness).

    x is the longest box axis, signed to point up the image (dot(x, -y_camera) >= 0; a
    midrib exactly horizontal in the image points right, +x_camera). z is the shortest axis,
    signed towards the camera (dot(z, -centre) > 0). y = z x x.
    """
    order = np.argsort(extent_m, kind="stable")[::-1]
    x = rotation[:, order[0]].astype(np.float64)
    z = rotation[:, order[2]].astype(np.float64)
    towards_camera = -centre_m if np.linalg.norm(centre_m) > 1e-12 else -_FORWARD_CAMERA
    if np.dot(z, towards_camera) < 0:
        z = -z
    up = float(np.dot(x, _UP_CAMERA))
    if up < 0 or (abs(up) < 1e-9 and np.dot(x, _RIGHT_CAMERA) < 0):
        x = -x
    x -= np.dot(x, z) * z
    x /= np.linalg.norm(x)
    frame = np.column_stack([x, np.cross(z, x), z])
    length, width, thickness = (float(extent_m[i]) for i in order)
    return frame, (length, width, thickness)


def _cloud(points_m: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points_m)))


class _Clock:
    """Per-stage wall time with time.perf_counter, in milliseconds."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self._last = self.start
        self.timing_ms: dict[str, float] = {}

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timing_ms[stage] = (now - self._last) * 1e3
        self._last = now

    def total(self) -> dict[str, float]:
        self.timing_ms["total"] = (time.perf_counter() - self.start) * 1e3
        return self.timing_ms


class PaperDetector:
    """The paper's pipeline (see the module docs); implements `LeafDetector`.

    Detections are sorted nearest first (by range of the box centre). `stem_m` is None (the
    paper does not find stems). `score` is the box's flatness, 1 - thickness / width,
    clipped to [0, 1]. `points` is the number of downsampled points in the cluster.
    """

    name = "paper"

    def __init__(self, params: PaperParams | None = None) -> None:
        self.params = params if params is not None else PaperParams()

    def detect(
        self, depth_m: np.ndarray, intrinsics: Intrinsics | Sequence[float]
    ) -> DetectionResult:
        """Detect leaves in an organised depth image (H, W) in metres; 0/NaN/inf = invalid."""
        clock = _Clock()
        points, pixel_indices = depth_to_points(
            depth_m, intrinsics, max_points=self.params.max_points
        )
        invalid = int(np.asarray(depth_m).size) - len(points)
        clock.lap("deproject")
        return self._run(points, pixel_indices, invalid, clock)

    def detect_points(self, points_m: np.ndarray) -> DetectionResult:
        """Detect leaves in an unorganised (N, 3) cloud; rows with NaN/inf are dropped."""
        clock = _Clock()
        points = as_points(points_m)
        finite = np.flatnonzero(np.all(np.isfinite(points), axis=1))
        if len(finite) > self.params.max_points:
            raise CloudTooLargeError(len(finite), self.params.max_points)
        return self._run(points[finite], finite.astype(np.int64), len(points) - len(finite), clock)

    def _run(
        self, points: np.ndarray, indices: np.ndarray, invalid: int, clock: _Clock
    ) -> DetectionResult:
        p = self.params
        input_points = len(points)
        dropped = {"invalid": invalid}

        def crop(points: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            keep = np.einsum("ij,ij->i", points, points) <= p.max_distance_m**2
            dropped["background"] = len(points) - int(np.count_nonzero(keep))
            clock.lap("background")
            return points[keep], indices[keep]

        def remove_outliers(
            points: np.ndarray, indices: np.ndarray
        ) -> tuple[np.ndarray, np.ndarray]:
            if len(points) > 0:
                _, kept = _cloud(points).remove_statistical_outlier(p.nb_neighbors, p.std_ratio)
                kept = np.asarray(kept, dtype=np.int64)
                points, indices, removed = points[kept], indices[kept], len(points) - len(kept)
            else:
                removed = 0
            dropped["outliers"] = removed
            clock.lap("outliers")
            return points, indices

        if p.crop_first:
            points, indices = remove_outliers(*crop(points, indices))
        else:
            points, indices = crop(*remove_outliers(points, indices))

        detections: list[Detection] = []
        rejected = {"points": 0, "volume": 0, "ratio": 0}
        n_clusters = 0
        if len(points) == 0:
            for stage in ("downsample", "cluster", "boxes", "filter"):
                clock.lap(stage)
            dropped.update(downsample=0, noise=0, rejected=0)
            return DetectionResult([], clock.total(), input_points, dropped, 0, rejected)

        cloud = _cloud(points)
        if p.trace_pixels:
            down, _, trace = cloud.voxel_down_sample_and_trace(
                p.voxel_m, points.min(axis=0), points.max(axis=0)
            )
        else:
            down, trace = cloud.voxel_down_sample(p.voxel_m), None
        down_points = np.asarray(down.points)
        dropped["downsample"] = len(points) - len(down_points)
        clock.lap("downsample")

        labels = np.asarray(down.cluster_dbscan(p.eps_m, p.min_points, print_progress=False))
        n_clusters = int(labels.max()) + 1 if len(labels) else 0
        dropped["noise"] = int(np.count_nonzero(labels < 0))
        members = [np.flatnonzero(labels == label) for label in range(n_clusters)]
        clock.lap("cluster")

        boxes = [oriented_box(down.select_by_index(m.tolist())) for m in members]
        clock.lap("boxes")

        kept: list[tuple[np.ndarray, np.ndarray, tuple[float, float, float], np.ndarray]] = []
        rejected_points = 0
        for member, (centre, rotation, extent) in zip(members, boxes, strict=True):
            frame, size = box_to_leaf_frame(centre, rotation, extent)
            length, width, thickness = size
            volume = length * width * thickness
            ratio = length / width if width > 0 else np.inf
            if not p.min_cluster_points <= len(member) <= p.max_cluster_points:
                rejected["points"] += 1
            elif not p.min_volume_m3 <= volume <= p.max_volume_m3:
                rejected["volume"] += 1
            elif not p.min_leaf_ratio <= ratio <= p.max_leaf_ratio:
                rejected["ratio"] += 1
            else:
                kept.append((centre, frame, size, member))
                continue
            rejected_points += len(member)
        dropped["rejected"] = rejected_points

        for centre, frame, size, member in kept:
            pixels = None
            if trace is not None:
                rows = np.concatenate([np.asarray(trace[i], dtype=np.int64) for i in member])
                pixels = np.unique(indices[rows])
            _, width, thickness = size
            score = float(np.clip(1.0 - thickness / width, 0.0, 1.0)) if width > 0 else 0.0
            detections.append(
                Detection(
                    position_m=centre,
                    quat_xyzw=Rotation.from_matrix(frame).as_quat(),
                    size_m=size,
                    stem_m=None,
                    points=len(member),
                    score=score,
                    pixel_indices=pixels,
                )
            )
        detections.sort(key=lambda d: float(np.linalg.norm(d.position_m)))
        clock.lap("filter")
        return DetectionResult(
            detections, clock.total(), input_points, dropped, n_clusters, rejected
        )
