"""Small picture helpers shared by the tools that write PNGs (detect, world render, demo)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np


def depth_rgb(depth_m: np.ndarray) -> np.ndarray:
    """A depth image as grey RGB (H x W x 3 uint8): near bright, far dark, invalid black."""
    depth = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    grey = np.zeros(depth.shape, np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
        scaled = 1.0 - (np.clip(depth, lo, hi) - lo) / max(hi - lo, 1e-6)
        grey = np.where(valid, 40 + 215 * scaled, 0).astype(np.uint8)
    return np.repeat(grey[:, :, None], 3, axis=2)


def outline(mask: np.ndarray) -> np.ndarray:
    """The boundary pixels of a boolean mask (4-neighbourhood)."""
    m = np.asarray(mask, bool)
    inner = np.roll(m, 1, 0) & np.roll(m, -1, 0) & np.roll(m, 1, 1) & np.roll(m, -1, 1)
    return m & ~inner


def project_px(
    p_cam: np.ndarray, fx: float, fy: float, cx: float, cy: float, min_z_m: float = 1e-6
) -> tuple[float, float] | None:
    """Pixel (u, v) of a camera-frame point (x right, y down, z forward), or None behind."""
    if p_cam[2] <= min_z_m:
        return None
    return (float(fx * p_cam[0] / p_cam[2] + cx), float(fy * p_cam[1] / p_cam[2] + cy))


def palette(n: int) -> np.ndarray:
    """`n` distinguishable bright colours (n x 3 uint8), the same for the same n."""
    return np.random.default_rng(0).integers(80, 256, (max(1, n), 3)).astype(np.uint8)


def draw_midribs(
    draw: Any,
    detections: Sequence[Any],
    intrinsics: Sequence[float],
    colours: Sequence[Sequence[int]],
) -> None:
    """On a PIL `ImageDraw`, each detection's midrib (its length through its centre along
    its x axis) in its colour (`colours` in step with `detections`; `palette(0)` has one
    colour), and its stem point as a red dot. `intrinsics`: fx, fy, cx, cy (px)."""
    from scipy.spatial.transform import Rotation

    fx, fy, cx, cy = (float(v) for v in intrinsics[:4])
    for d, colour in zip(detections, colours, strict=False):
        x = Rotation.from_quat(d.quat_xyzw).as_matrix()[:, 0]
        half = 0.5 * d.size_m[0]
        a = project_px(d.position_m - half * x, fx, fy, cx, cy)
        b = project_px(d.position_m + half * x, fx, fy, cx, cy)
        if a and b:
            draw.line([a, b], fill=tuple(int(c) for c in colour), width=2)
        if d.stem_m is not None and (s := project_px(np.asarray(d.stem_m), fx, fy, cx, cy)):
            draw.ellipse([s[0] - 3, s[1] - 3, s[0] + 3, s[1] + 3], fill=(255, 0, 0))
