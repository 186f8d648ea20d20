"""Value types of the perception core: intrinsics, detections, results, the detector protocol.

Frames. Everything is in the camera's optical frame: x right, y down, z forward (metres).
A detection's orientation `quat_xyzw` is the rotation from that leaf frame to the camera
frame, with

- x: the midrib (the leaf's long axis), sign chosen by the detector (see its docs);
- z: the blade normal, pointing towards the camera: ``dot(z, -position_m) > 0``;
- y: ``z x x`` (the frame is right-handed).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InvalidInputError


class Intrinsics(NamedTuple):
    """Pinhole intrinsics of a depth stream; a plain 6-tuple works wherever this is taken."""

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int


def _frozen_vector(name: str, value: object, length: int) -> np.ndarray:
    array = np.array(value, dtype=np.float64).reshape(-1)
    if array.shape != (length,) or not np.all(np.isfinite(array)):
        raise InvalidInputError(f"{name} must be {length} finite numbers, got {value!r}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class Detection:
    """One potential leaf, in the camera frame.

    `points` is the number of (downsampled) cloud points in the leaf's cluster. `score` is
    in [0, 1], higher is more leaf-like; each detector documents what it measures.
    `pixel_indices` are the flat indices (row * width + column) of the depth pixels that
    make up the leaf when it came from a depth image, or row indices into the input array
    for an unorganised cloud; None when the detector was asked not to trace them.
    """

    position_m: np.ndarray
    quat_xyzw: np.ndarray
    size_m: tuple[float, float, float]
    stem_m: np.ndarray | None
    points: int
    score: float
    pixel_indices: np.ndarray | None = None
    # the chance that the midrib points the right way (stem to tip), where the detector
    # can tell; 1.0 where it does not say. The default detector's is calibrated on the
    # tuning scenes (seeds 0-29 indoors: under 0.7, 38 % reversed; 0.95-0.99, 4 %)
    stem_confidence: float = 1.0
    # the image region the detection came from where the detector split one region into
    # several leaves (the default detector's plane split: touching leaves at different
    # angles); detections with the same nonzero `region` are its parts and share a seam
    # that is no seen edge of either. 0: a region of its own
    region: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", _frozen_vector("position_m", self.position_m, 3))
        quat = _frozen_vector("quat_xyzw", self.quat_xyzw, 4)
        norm = float(np.linalg.norm(quat))
        if abs(norm - 1.0) > 1e-6:
            raise InvalidInputError(f"quat_xyzw must be a unit quaternion, norm is {norm}")
        object.__setattr__(self, "quat_xyzw", quat)
        if self.stem_m is not None:
            object.__setattr__(self, "stem_m", _frozen_vector("stem_m", self.stem_m, 3))
        size = tuple(float(s) for s in self.size_m)
        if len(size) != 3 or not all(np.isfinite(s) and s >= 0.0 for s in size):
            raise InvalidInputError(f"size_m must be 3 non-negative numbers, got {self.size_m!r}")
        object.__setattr__(self, "size_m", size)
        if self.pixel_indices is not None:
            indices = np.asarray(self.pixel_indices, dtype=np.int64).reshape(-1)
            indices.setflags(write=False)
            object.__setattr__(self, "pixel_indices", indices)

    @classmethod
    def checked_batch(
        cls,
        position_m: np.ndarray,
        quat_xyzw: np.ndarray,
        size_m: np.ndarray,
        stem_m: np.ndarray,
        points: np.ndarray,
        score: np.ndarray,
        stem_confidence: np.ndarray,
        pixel_indices: list[np.ndarray] | None,
        region: np.ndarray | None = None,
    ) -> list[Detection]:
        """Detections from per-row arrays (n x 3 positions and stems, n x 4 quaternions,
        n x 3 sizes, n counts, scores, confidences, regions), checked once for all rows (finite,
        unit quaternions, sizes >= 0) rather than one by one: a detector's many
        detections for the price of a few. Rows that fail go through the single checks
        (and raise as they would)."""
        n = len(position_m)
        ok = (
            np.isfinite(position_m).all(axis=1)
            & np.isfinite(quat_xyzw).all(axis=1)
            & (np.abs(np.linalg.norm(quat_xyzw, axis=1) - 1.0) <= 1e-6)
            & np.isfinite(size_m).all(axis=1)
            & (size_m >= 0).all(axis=1)
            & np.isfinite(stem_m).all(axis=1)
        )
        arrays = []
        for a in (position_m, quat_xyzw, stem_m):
            a = np.array(a, dtype=np.float64)  # an own copy: its rows are handed out
            a.setflags(write=False)
            arrays.append(a)
        pos, quat, stem = arrays
        out = []
        for i in range(n):
            pix = None if pixel_indices is None else pixel_indices[i]
            fields = {
                "size_m": (float(size_m[i, 0]), float(size_m[i, 1]), float(size_m[i, 2])),
                "points": int(points[i]),
                "score": float(score[i]),
                "stem_confidence": float(stem_confidence[i]),
                "region": 0 if region is None else int(region[i]),
            }
            if not ok[i]:
                out.append(
                    cls(pos[i], quat[i], stem_m=stem[i], pixel_indices=pix, **fields)  # type: ignore[arg-type]
                )
                continue
            d = object.__new__(cls)
            if pix is not None:
                pix = np.asarray(pix, dtype=np.int64).reshape(-1)
                pix.setflags(write=False)
            # (the frozen fields written into the instance's dict at once, not one
            # object.__setattr__ per field)
            d.__dict__.update(position_m=pos[i], quat_xyzw=quat[i], stem_m=stem[i],
                              pixel_indices=pix, **fields)  # fmt: skip
            out.append(d)
        return out

    @property
    def rotation(self) -> np.ndarray:
        """3x3 rotation matrix; its columns are the leaf frame's x, y, z in the camera frame."""
        return Rotation.from_quat(self.quat_xyzw).as_matrix()

    @property
    def midrib(self) -> np.ndarray:
        """Unit vector along the leaf's long axis (the frame's x)."""
        return self.rotation[:, 0]

    @property
    def normal(self) -> np.ndarray:
        """Unit blade normal pointing towards the camera (the frame's z)."""
        return self.rotation[:, 2]


@dataclass(frozen=True, eq=False)
class DetectionResult:
    """What one detector call found, and what it cost.

    `timing_ms` has one entry per stage the detector ran and "total".
    `input_points` counts the finite points that entered the pipeline.
    `dropped_points` counts, per stage, the points that stage removed; stages that run on
    the downsampled cloud count downsampled points.
    `clusters` is the number of clusters before filtering; `rejected_clusters` counts the
    clusters each filter removed.
    `blade_parts`: blade that is in no detection, as (region, flat pixel indices): the
    default detector's parts of a split region (`Detection.region`) that did not pass as
    leaves where another part did. The blade mask perception publishes includes them, and
    a detection's seam with them counts in its hidden outline.
    """

    detections: list[Detection]
    timing_ms: dict[str, float]
    input_points: int = 0
    dropped_points: dict[str, int] = field(default_factory=dict)
    clusters: int = 0
    rejected_clusters: dict[str, int] = field(default_factory=dict)
    blade_parts: list[tuple[int, np.ndarray]] = field(default_factory=list)


@runtime_checkable
class LeafDetector(Protocol):
    """A leaf detector: an organised depth image or an unorganised cloud in, leaves out."""

    name: str

    def detect(
        self, depth_m: np.ndarray, intrinsics: Intrinsics | tuple[float, ...]
    ) -> DetectionResult:
        """Detect leaves in a depth image (H, W) in metres, 0 or non-finite = invalid."""
        ...

    def detect_points(self, points_m: np.ndarray) -> DetectionResult:
        """Detect leaves in an (N, 3) cloud in the camera frame; non-finite rows are dropped."""
        ...
