"""Depth images to point clouds, and rigid transforms of clouds (numpy only)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import CloudTooLargeError, IntrinsicsMismatchError, InvalidInputError
from .types import Intrinsics


def validate_intrinsics(intrinsics: Intrinsics | Sequence[float]) -> Intrinsics:
    """Return `intrinsics` as `Intrinsics`, or raise InvalidInputError saying what is wrong."""
    try:
        fx, fy, cx, cy, width, height = intrinsics
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"intrinsics must be (fx, fy, cx, cy, width, height), got {intrinsics!r}"
        ) from exc
    values = np.array([fx, fy, cx, cy], dtype=np.float64)
    if not np.all(np.isfinite(values)) or fx <= 0 or fy <= 0:
        raise InvalidInputError(f"focal lengths must be positive and finite, got {intrinsics!r}")
    if int(width) != width or int(height) != height or width <= 0 or height <= 0:
        raise InvalidInputError(f"width and height must be positive integers, got {intrinsics!r}")
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), int(width), int(height))


def depth_to_points(
    depth_m: np.ndarray,
    intrinsics: Intrinsics | Sequence[float],
    *,
    max_points: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image to camera-frame points.

    `depth_m` is (height, width) in metres, z along the optical axis; 0, negative and
    non-finite pixels are invalid and skipped. Integer pixel coordinates (u = column,
    v = row) are used as they are, like librealsense's `rs2_deproject_pixel_to_point`
    for a distortion-free stream.

    Returns `points_m` (N, 3) float64 (x right, y down, z forward) and the flat pixel
    indices (N,) int64 (row * width + column) of those points, in row-major order.
    Raises IntrinsicsMismatchError when the image size disagrees with the intrinsics, and
    CloudTooLargeError when more than `max_points` pixels are valid (before allocating).
    """
    k = validate_intrinsics(intrinsics)
    depth = np.asarray(depth_m)
    if depth.ndim != 2 or depth.shape != (k.height_px, k.width_px):
        raise IntrinsicsMismatchError(tuple(depth.shape), k.width_px, k.height_px)
    if not np.issubdtype(depth.dtype, np.floating):
        raise InvalidInputError(
            f"depth_m must be floating point metres, got dtype {depth.dtype}; "
            "scale integer depth units to metres first"
        )
    flat = depth.reshape(-1)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(flat) & (flat > 0)
    count = int(np.count_nonzero(valid))
    if max_points is not None and count > max_points:
        raise CloudTooLargeError(count, max_points)
    pixel_indices = np.flatnonzero(valid).astype(np.int64)
    rows, cols = np.divmod(pixel_indices, k.width_px)
    z = flat[pixel_indices].astype(np.float64)
    points = np.empty((count, 3), dtype=np.float64)
    points[:, 0] = (cols - k.cx_px) * z / k.fx_px
    points[:, 1] = (rows - k.cy_px) * z / k.fy_px
    points[:, 2] = z
    return points, pixel_indices


def as_points(points_m: np.ndarray) -> np.ndarray:
    """Return `points_m` as an (N, 3) float64 array, or raise InvalidInputError."""
    points = np.asarray(points_m)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InvalidInputError(f"points must have shape (N, 3), got {points.shape}")
    if not (np.issubdtype(points.dtype, np.floating) or np.issubdtype(points.dtype, np.integer)):
        raise InvalidInputError(f"points must be numeric, got dtype {points.dtype}")
    return points.astype(np.float64, copy=False)


def transform_points(
    points_m: np.ndarray, position_m: Sequence[float], quat_xyzw: Sequence[float]
) -> np.ndarray:
    """Apply the rigid transform (R(quat_xyzw), position_m): p' = R p + t, row by row.

    With the pose of frame A in frame B, this maps points from A to B. The quaternion is
    normalised; a zero quaternion raises InvalidInputError.
    """
    points = as_points(points_m)
    position = np.asarray(position_m, dtype=np.float64).reshape(-1)
    quat = np.asarray(quat_xyzw, dtype=np.float64).reshape(-1)
    if position.shape != (3,) or quat.shape != (4,):
        raise InvalidInputError("position_m must have 3 numbers and quat_xyzw 4")
    norm = float(np.linalg.norm(quat))
    if not np.isfinite(norm) or norm < 1e-12:
        raise InvalidInputError(f"quat_xyzw must be a non-zero finite quaternion, got {quat}")
    rotation = Rotation.from_quat(quat / norm).as_matrix()
    return points @ rotation.T + position
