"""leafbot's own leaf detector ("default"): segmentation of the organised depth image.

The depth image is a grid: neighbours in pixels are neighbours on a surface unless the
depth or the surface direction jumps between them. The pipeline works on that grid and
lets the D435i noise model set every scale, so one set of defaults serves 0.2 m and 1.6 m:

1. `prepare`: valid pixels inside [min_range_m, max_range_m].
2. `smooth`: a masked box mean of the depth over a window whose size makes the normal
   noise about `normal_noise_deg` at the frame's foreground depth z_ref (a plane fit
   over n x n pixels has slope noise ~ 3.5 sigma(z) / (pixel size * n^2), with
   sigma(z) = z^2 * subpixel / (fx * baseline) * noise_factor and the depth unit's
   quantisation added).
3. `normals`: per-pixel normals from the smoothed depth's central differences.
4. `edges`: a pixel is an edge where the depth's second difference across the window
   exceeds `depth_edge_sigmas` times its noise at that pixel's own depth (a crease or a
   step, never a tilt), where the normals across the window differ by more than
   `normal_edge_deg` (curvature: branches and petioles are cylinders of a few mm), where
   two neighbours' raw depths jump by more than `jump_sigmas` sigma(z) plus
   `jump_pixels` pixel footprints, and where the window is mostly invalid.
5. `opening`: smooth pixels are opened with a square whose side is `cut_width_m` at
   z_ref, which cuts the remaining thin bridges (petioles, twigs, overlap slivers).
6. `label`: connected components (4-connected) in pixel space.
7. `split`: a component bigger or longer than the largest leaf, or much less planar than
   a leaf, is split by a distance-transform watershed (one marker per core wider than
   `split_core_m`).
8. `fit`: each region is grown back over its edge band (pixels within `grow_sigmas`
   sigma(z) of its plane), then fitted: the blade centroid, a plane by PCA (z = normal
   towards the camera, x = the long in-plane axis), length and width from the second
   moments of the outline (an obovate blade is 4.16 sigma long and 4.08 sigma wide),
   thickness from the residuals. The stem end of the midrib is the narrow end: the
   outline's width grows towards the tip and its mass is skewed towards it (obovate); a
   thin structure (petiole) leaving the blade votes for its end. The stem point is the
   midline at the stem end.
9. `score`: shape priors (length, width, aspect ratio, planarity) and occlusion (a patch
   of background seen through a gap is behind all its neighbours) give the confidence;
   regions under `min_score` are dropped.

Detections are sorted by score, best first. `points` counts the depth pixels of the
leaf; `pixel_indices` are their flat indices.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation

from .cloud import as_points, validate_intrinsics
from .errors import CloudTooLargeError, IntrinsicsMismatchError, InvalidInputError, ParamsError
from .types import Detection, DetectionResult, Intrinsics

# Outline moments of the avocado blade (half-width ~ u^0.8 (1-u)^0.5): length / sigma
# along the midrib and width / sigma across it.
LENGTH_PER_SIGMA = 4.16
WIDTH_PER_SIGMA = 4.08
_EMPTY_STAGES = ("prepare", "smooth", "normals", "edges", "label", "fit")


@dataclass(frozen=True)
class LeafSegParams:
    """Parameters of `LeafSegDetector`; checked when made. Distances in metres."""

    # Sensor noise model sigma(z) = z^2 * subpixel / (fx * baseline) * noise_factor.
    subpixel: float = 0.08
    baseline_m: float = 0.050
    noise_factor: float = 1.5  # sunlight and real units are noisier than the datasheet
    depth_unit_m: float = 0.001
    min_range_m: float = 0.10
    max_range_m: float = 3.0
    # Foreground depth: this percentile of the valid depths sets the window sizes.
    foreground_percentile: float = 25.0
    normal_noise_deg: float = 4.0
    max_window_m: float = 0.012  # the smoothing window never spans more than this
    # Work on block means of decimation x decimation pixels (images >= 400 px wide).
    decimation: int = 2
    # Edges.
    depth_edge_sigmas: float = 5.0
    normal_edge_deg: float = 28.0
    jump_sigmas: float = 6.0
    jump_pixels: float = 3.0
    min_valid_fraction: float = 0.6
    # Thin structures narrower than this are cut.
    cut_width_m: float = 0.004
    # Leaf priors (FACTS.md: length 54-150 mm, width 24-86 mm), with room for partly
    # hidden blades (at least half visible) and for measurement error.
    min_length_m: float = 0.022
    max_length_m: float = 0.175
    min_width_m: float = 0.010
    max_width_m: float = 0.10
    max_aspect: float = 5.0
    max_thickness_ratio: float = 0.25  # residual thickness / width
    split_core_m: float = 0.008
    grow_sigmas: float = 4.0
    thin_vote_weight: float = 0.6
    min_score: float = 0.3
    # Refuse inputs with more valid points than this (CloudTooLargeError).
    max_points: int = 2_000_000
    trace_pixels: bool = True

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type == "bool":
                if not isinstance(value, bool):
                    raise ParamsError(f"{f.name} must be true or false, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, int | float | np.number):
                raise ParamsError(f"{f.name} must be a number, got {value!r}")
            if f.type == "int" and int(value) != value:
                raise ParamsError(f"{f.name} must be an integer, got {value!r}")
            if not math.isfinite(value):
                raise ParamsError(f"{f.name} must be finite, got {value!r}")
            if value < 0 or (value == 0 and f.name not in ("min_score", "depth_unit_m")):
                raise ParamsError(f"{f.name} must be positive, got {value!r}")
        for low, high in (
            ("min_range_m", "max_range_m"),
            ("min_length_m", "max_length_m"),
            ("min_width_m", "max_width_m"),
        ):
            if getattr(self, low) >= getattr(self, high):
                raise ParamsError(f"need {low} < {high}")
        if not 0 < self.foreground_percentile <= 100 or self.min_score > 1:
            raise ParamsError("foreground_percentile must be in (0, 100], min_score <= 1")
        if not 0 < self.min_valid_fraction <= 1:
            raise ParamsError("min_valid_fraction must be in (0, 1]")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> LeafSegParams:
        """Build from a mapping (a config section); unknown keys raise ParamsError."""
        allowed = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - allowed
        if unknown:
            raise ParamsError(
                f"unknown LeafSegParams keys {sorted(unknown)}; allowed keys: {sorted(allowed)}",
                unknown=unknown,
                allowed=allowed,
            )
        types = {f.name: f.type for f in dataclasses.fields(cls)}
        fixed = {}
        for key, value in values.items():
            if types[key] == "int" and isinstance(value, float) and value.is_integer():
                value = int(value)
            elif types[key] == "float" and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            fixed[key] = value
        return cls(**fixed)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def sigma_m(self, z_m: np.ndarray | float, fx_px: float) -> np.ndarray | float:
        """RMS depth noise at `z_m`, quantisation included."""
        noise = np.square(z_m) * (self.subpixel * self.noise_factor / (fx_px * self.baseline_m))
        return np.sqrt(noise**2 + self.depth_unit_m**2 / 12.0)


def parse_params(items: Sequence[str]) -> dict[str, Any]:
    """`key=value` strings (values as JSON where they parse, else strings) to a dict."""
    import json

    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ParamsError(f"expected key=value, got {item!r}")
        try:
            out[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.strip()] = raw
    return out


class _Clock:
    def __init__(self) -> None:
        self.start = self._last = time.perf_counter()
        self.timing_ms: dict[str, float] = {}

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timing_ms[stage] = self.timing_ms.get(stage, 0.0) + (now - self._last) * 1e3
        self._last = now

    def total(self) -> dict[str, float]:
        self.timing_ms["total"] = (time.perf_counter() - self.start) * 1e3
        return self.timing_ms


def _box_mean(image: np.ndarray, size: int) -> np.ndarray:
    return ndimage.uniform_filter(image, size, mode="constant")


def _shift(a: np.ndarray, dv: int, du: int, fill: float = 0.0) -> np.ndarray:
    """out[v, u] = a[v + dv, u + du], `fill` outside."""
    out = np.full_like(a, fill)
    h, w = a.shape[:2]
    vs = slice(max(0, -dv), min(h, h - dv))
    us = slice(max(0, -du), min(w, w - du))
    vs_src = slice(max(0, dv), min(h, h + dv))
    us_src = slice(max(0, du), min(w, w + du))
    out[vs, us] = a[vs_src, us_src]
    return out


@dataclass
class _Frame:
    """The per-image arrays the stages share; `z`, `valid`, `k` are decimated by `d`."""

    full_k: Intrinsics
    full_z: np.ndarray  # raw depth, 0 where invalid (float32)
    full_valid: np.ndarray
    d: int = 1
    k: Intrinsics | None = None
    z: np.ndarray | None = None
    valid: np.ndarray | None = None
    z_ref: float = 0.0
    window: int = 3
    zs: np.ndarray | None = None
    n: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # unit normals, to camera
    smooth: np.ndarray | None = None
    normal_edge_deg: float = 0.0

    def sigma(self, params: LeafSegParams, z_m: np.ndarray | float) -> np.ndarray | float:
        """Noise of one (decimated) pixel at depth `z_m`."""
        return params.sigma_m(z_m, self.full_k.fx_px) / self.d


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """Binary dilation by a (2 radius + 1) square."""
    if radius <= 0:
        return mask
    return ndimage.uniform_filter(mask.astype(np.float32), 2 * radius + 1, mode="constant") > 1e-3


class LeafSegDetector:
    """leafbot's default detector (see the module docs); implements `LeafDetector`.

    `score` in [0, 1] is the product of soft shape priors (length, width, aspect ratio,
    planarity) and an occlusion term. The midrib x points from the stem to the tip;
    `stem_m` is the stem point (where the petiole meets the blade).
    """

    name = "default"

    def __init__(self, params: LeafSegParams | None = None) -> None:
        self.params = params if params is not None else LeafSegParams()

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> LeafSegDetector:
        return cls(LeafSegParams.from_dict(values))

    # ------------------------------------------------------------------ entry points

    def detect(
        self, depth_m: np.ndarray, intrinsics: Intrinsics | Sequence[float]
    ) -> DetectionResult:
        """Detect leaves in a depth image (H, W) in metres; 0 / NaN / inf = invalid."""
        clock = _Clock()
        k = validate_intrinsics(intrinsics)
        depth = np.asarray(depth_m)
        if depth.ndim != 2 or depth.shape != (k.height_px, k.width_px):
            raise IntrinsicsMismatchError(tuple(depth.shape), k.width_px, k.height_px)
        if not np.issubdtype(depth.dtype, np.floating):
            raise InvalidInputError(
                f"depth_m must be floating point metres, got dtype {depth.dtype}; "
                "scale integer depth units to metres first"
            )
        if depth.size > self.params.max_points:
            raise CloudTooLargeError(int(depth.size), self.params.max_points)
        return self._run(depth, k, clock)

    def detect_points(self, points_m: np.ndarray) -> DetectionResult:
        """Detect leaves in an unorganised (N, 3) camera-frame cloud.

        The cloud is projected into a virtual depth image (the nearest point per pixel,
        the focal length chosen so that a pixel is ~1 mm at the cloud's median depth, at
        most 848 x 480) and segmented like a depth image; `pixel_indices` are rows of the
        input.
        """
        clock = _Clock()
        points = as_points(points_m)
        if len(points) > self.params.max_points:
            raise CloudTooLargeError(len(points), self.params.max_points)
        with np.errstate(invalid="ignore"):
            finite = np.all(np.isfinite(points), axis=1) & (points[:, 2] > 1e-6)
        rows = np.flatnonzero(finite)
        pts = points[rows]
        if len(pts) < 16:
            return self._empty(clock, len(pts))
        xn, yn = pts[:, 0] / pts[:, 2], pts[:, 1] / pts[:, 2]
        lo = np.percentile(np.c_[xn, yn], 0.5, axis=0)
        hi = np.percentile(np.c_[xn, yn], 99.5, axis=0)
        span = np.maximum(hi - lo, 1e-6)
        fx = float(np.clip(np.median(pts[:, 2]) / 0.001, 50.0, 1e4))
        fx = min(fx, 846.0 / span[0], 478.0 / span[1])
        width = int(np.clip(np.ceil(span[0] * fx) + 2, 16, 848))
        height = int(np.clip(np.ceil(span[1] * fx) + 2, 16, 480))
        k = Intrinsics(fx, fx, 1.0 - lo[0] * fx, 1.0 - lo[1] * fx, width, height)
        u = np.round(xn * fx + k.cx_px).astype(np.int64)
        v = np.round(yn * fx + k.cy_px).astype(np.int64)
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        flat = v[inside] * width + u[inside]
        z = pts[inside, 2]
        order = np.lexsort((z, flat))  # nearest point first within each pixel
        flat, z, src = flat[order], z[order], rows[inside][order]
        first = np.r_[True, flat[1:] != flat[:-1]]
        depth = np.zeros(width * height, np.float32)
        depth[flat[first]] = z[first]
        source = np.full(width * height, -1, np.int64)
        source[flat[first]] = src[first]
        result = self._run(depth.reshape(height, width), k, clock)
        detections = []
        for det in result.detections:
            idx = det.pixel_indices
            mapped = None if idx is None else source[idx][source[idx] >= 0]
            detections.append(dataclasses.replace(det, pixel_indices=mapped))
        return dataclasses.replace(result, detections=detections, input_points=len(rows))

    # ------------------------------------------------------------------ pipeline

    def _empty(self, clock: _Clock, input_points: int) -> DetectionResult:
        for stage in _EMPTY_STAGES:
            clock.lap(stage)
        return DetectionResult([], clock.total(), input_points, {}, 0, {})

    def _run(self, depth: np.ndarray, k: Intrinsics, clock: _Clock) -> DetectionResult:
        p = self.params
        with np.errstate(invalid="ignore"):
            z = np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
            valid = (z >= p.min_range_m) & (z <= p.max_range_m)
        n_valid = int(np.count_nonzero(valid))
        dropped = {"invalid": int(depth.size - n_valid)}
        if n_valid < 64:
            return self._empty(clock, n_valid)
        z[~valid] = 0.0
        f = _Frame(k, z, valid)
        self._prepare(f)
        clock.lap("prepare")
        if f.z is None or int(np.count_nonzero(f.valid)) < 16:
            return self._empty(clock, n_valid)
        self._smooth(f)
        clock.lap("smooth")
        self._normals(f)
        clock.lap("normals")
        self._edges(f)
        clock.lap("edges")
        labels, n_regions = self._label(f)
        clock.lap("label")
        detections, rejected = self._fit(f, labels, int(n_regions))
        clock.lap("fit")
        detections.sort(key=lambda det: -det.score)
        return DetectionResult(detections, clock.total(), n_valid, dropped, int(n_regions),
                               rejected)  # fmt: skip

    def _prepare(self, f: _Frame) -> None:
        """Foreground depth; decimate by `d` (block means of consistent valid pixels)."""
        p = self.params
        k = f.full_k
        sample = f.full_z[f.full_valid][::7]
        f.z_ref = float(np.percentile(sample, p.foreground_percentile))
        d = p.decimation if k.width_px >= 400 else 1
        f.d = d
        if d == 1:
            f.k, f.z, f.valid = k, f.full_z, f.full_valid
            return
        h, w = k.height_px // d, k.width_px // d
        if h < 4 or w < 4:
            f.d = 1
            f.k, f.z, f.valid = k, f.full_z, f.full_valid
            return
        zf = f.full_z[: h * d, : w * d]
        blocks = [zf[i::d, j::d] for i in range(d) for j in range(d)]
        total = np.zeros((h, w), np.float32)
        count = np.zeros((h, w), np.float32)
        hi = np.zeros((h, w), np.float32)
        lo = np.full((h, w), np.inf, np.float32)
        for b in blocks:
            total += b
            ok = b > 0
            count += ok
            np.maximum(hi, b, out=hi)
            np.minimum(lo, np.where(ok, b, np.inf), out=lo)
        with np.errstate(invalid="ignore", divide="ignore"):
            zd = total / count
        thr = p.jump_sigmas * p.sigma_m(zd, k.fx_px) + p.jump_pixels * d * zd / k.fx_px
        valid = (count * 2 >= d * d) & (hi - lo <= thr)
        f.valid = valid
        f.z = np.where(valid, zd, 0.0).astype(np.float32)
        f.k = Intrinsics(k.fx_px / d, k.fy_px / d, (k.cx_px - (d - 1) / 2) / d,
                         (k.cy_px - (d - 1) / 2) / d, w, h)  # fmt: skip

    def _smooth(self, f: _Frame) -> None:
        p = self.params
        pixel_m = f.z_ref / f.k.fx_px
        sigma = float(f.sigma(p, f.z_ref))
        n2 = 3.5 * sigma / pixel_m / math.tan(math.radians(p.normal_noise_deg))
        n_max = max(3, int(p.max_window_m / pixel_m))
        n = int(np.clip(math.ceil(math.sqrt(n2)), 3, n_max)) | 1
        f.window = n
        achieved_deg = math.degrees(math.atan(3.5 * sigma / pixel_m / n**2))
        f.normal_edge_deg = max(p.normal_edge_deg, 4.0 * achieved_deg)
        count = _box_mean(f.valid.astype(np.float32), n)
        total = _box_mean(f.z, n)
        with np.errstate(invalid="ignore", divide="ignore"):
            f.zs = np.where(count > 0, total / np.maximum(count, 1e-6), 0.0).astype(np.float32)
        f.smooth = count >= p.min_valid_fraction

    def _normals(self, f: _Frame) -> None:
        r = f.window // 2
        zs = f.zs
        k = f.k
        zu = (_shift(zs, 0, r) - _shift(zs, 0, -r)) * np.float32(1.0 / (2 * r))
        zv = (_shift(zs, r, 0) - _shift(zs, -r, 0)) * np.float32(1.0 / (2 * r))
        h, w = zs.shape
        uu = ((np.arange(w, dtype=np.float32) - k.cx_px) / k.fx_px)[None, :]
        vv = ((np.arange(h, dtype=np.float32) - k.cy_px) / k.fy_px)[:, None]
        fx, fy = np.float32(k.fx_px), np.float32(k.fy_px)
        # Tangents of P(u, v) = z(u, v) * (uu, vv, 1): a = dP/du * fx, b = dP/dv * fy.
        ax, ay, az = zs + uu * (zu * fx), vv * (zu * fx), zu * fx
        bx, by, bz = uu * (zv * fy), zs + vv * (zv * fy), zv * fy
        nx = ay * bz - az * by
        ny = az * bx - ax * bz
        nz = ax * by - ay * bx
        inv = np.float32(-1.0) / (np.sqrt(nx * nx + ny * ny + nz * nz) + np.float32(1e-20))
        inv = np.where(nz > 0, inv, -inv)  # towards the camera: nz < 0
        f.n = (nx * inv, ny * inv, nz * inv)

    def _edges(self, f: _Frame) -> None:
        p = self.params
        k = f.k
        s = f.window
        zs = f.zs
        sig = f.sigma(p, zs).astype(np.float32)
        pixel = zs / np.float32(k.fx_px)
        # Second differences across non-overlapping windows: zero on any plane.
        d2_thr = np.float32(p.depth_edge_sigmas * 2.45 / s) * sig + np.float32(0.05 * s) * pixel
        smooth = f.smooth & f.valid
        step = s // 2 + 1
        for dv, du in ((0, step), (step, 0)):
            d2 = _shift(zs, dv, du) + _shift(zs, -dv, -du) - 2.0 * zs
            smooth &= np.abs(d2) <= d2_thr
        # Normals across the window (curvature and creases).
        cos_t = np.float32(math.cos(math.radians(f.normal_edge_deg)))
        r = max(1, s // 2)
        for dv, du in ((0, r), (r, 0)):
            dot = sum(_shift(c, dv, du) * _shift(c, -dv, -du) for c in f.n)
            smooth &= dot >= cos_t
        # Raw jumps between neighbours mark the exact edge line.
        z = f.z
        jump_thr = (
            np.float32(p.jump_sigmas) * f.sigma(p, z) + np.float32(p.jump_pixels) * z / k.fx_px
        )
        jh = np.abs(z[:, 1:] - z[:, :-1]) > jump_thr[:, 1:]
        jv = np.abs(z[1:, :] - z[:-1, :]) > jump_thr[1:, :]
        smooth[:, 1:] &= ~jh
        smooth[:, :-1] &= ~jh
        smooth[1:, :] &= ~jv
        smooth[:-1, :] &= ~jv
        # Opening: cut bridges narrower than cut_width_m at z_ref.
        side = round(p.cut_width_m * k.fx_px / f.z_ref)
        if side >= 2:
            eroded = _box_mean(smooth.astype(np.float32), side) > 0.999
            smooth &= _box_mean(eroded.astype(np.float32), side) > 1e-3
        f.smooth = smooth

    def _label(self, f: _Frame) -> tuple[np.ndarray, int]:
        """Components of the smooth pixels, grown over the edge bands by a watershed on
        the raw depth's jumps (in units of their threshold): each band pixel joins the
        region it reaches over the smallest jumps. Invalid pixels stay unlabelled."""
        p = self.params
        seeds, n = ndimage.label(f.smooth)
        if n == 0:
            return seeds, 0
        z = f.z
        thr = np.float32(p.jump_sigmas) * f.sigma(p, z) + np.float32(p.jump_pixels) * z / f.k.fx_px
        jump = np.zeros_like(z)
        dh = np.abs(z[:, 1:] - z[:, :-1])
        dv = np.abs(z[1:, :] - z[:-1, :])
        jump[:, 1:] = dh
        np.maximum(jump[:, :-1], dh, out=jump[:, :-1])
        np.maximum(jump[1:, :], dv, out=jump[1:, :])
        np.maximum(jump[:-1, :], dv, out=jump[:-1, :])
        with np.errstate(invalid="ignore", divide="ignore"):
            cost = np.clip(jump / np.maximum(thr, 1e-6) * 64.0, 0, 254).astype(np.uint8)
        cost[~f.valid] = 255
        grown = ndimage.watershed_ift(cost, seeds.astype(np.int32))
        # A band pixel reached only over a real jump is not part of the surface.
        grown[~f.valid | (cost >= 64) & ~f.smooth] = 0
        return grown, int(n)

    def _fit(
        self, f: _Frame, labels: np.ndarray, n_regions: int
    ) -> tuple[list[Detection], dict[str, int]]:
        p = self.params
        k = f.k
        rejected = {"small": 0, "shape": 0, "score": 0}
        if n_regions == 0:
            return [], rejected
        counts = np.bincount(labels.reshape(-1), minlength=n_regions + 1)
        pix_area = (f.z_ref / k.fx_px) ** 2
        min_pixels = max(6, int(0.15 * p.min_length_m * p.min_width_m / pix_area))
        slices = ndimage.find_objects(labels)
        detections: list[Detection] = []
        h, w = labels.shape
        grow = 1
        for index, sl in enumerate(slices, start=1):
            if sl is None or counts[index] < min_pixels:
                rejected["small"] += 1
                continue
            vs = slice(max(0, sl[0].start - grow - 2), min(h, sl[0].stop + grow + 2))
            us = slice(max(0, sl[1].start - grow - 2), min(w, sl[1].stop + grow + 2))
            crop_labels = labels[vs, us]
            mask = crop_labels == index
            for part in self._split(f, mask, vs, us):
                det = self._fit_region(f, part, crop_labels, index, vs, us)
                if det is None:
                    rejected["shape"] += 1
                elif det.score < p.min_score:
                    rejected["score"] += 1
                else:
                    detections.append(det)
        return detections, rejected

    def _split(self, f: _Frame, mask: np.ndarray, vs: slice, us: slice) -> list[np.ndarray]:
        """Split a region too big or too long for one leaf (a watershed on its distance
        transform, one marker per wide core)."""
        p = self.params
        count = int(np.count_nonzero(mask))
        z_med = float(np.median(f.z[vs, us][mask]))
        pixel_m = z_med / f.k.fx_px
        area_m2 = count * pixel_m**2
        rows = np.flatnonzero(mask.any(axis=1))
        cols = np.flatnonzero(mask.any(axis=0))
        extent_m = max(rows[-1] - rows[0], cols[-1] - cols[0]) * pixel_m
        max_area = 0.75 * p.max_length_m * p.max_width_m
        if area_m2 <= max_area and extent_m <= p.max_length_m:
            return [mask]
        dist = ndimage.distance_transform_cdt(mask, metric="chessboard").astype(np.float32)
        dist *= pixel_m
        top = float(dist.max())
        for level in (max(p.split_core_m, 0.35 * top), 0.6 * top):
            cores, n_cores = ndimage.label(dist >= level)
            if n_cores > 1:
                break
        else:
            return [mask]
        markers = cores.astype(np.int16)
        markers[~mask] = -1
        ridge = (1000.0 * (1.0 - dist / max(top, 1e-9))).astype(np.uint16)
        ws = ndimage.watershed_ift(ridge, markers)
        return [(ws == i) & mask for i in range(1, n_cores + 1)]

    def _fit_region(
        self,
        f: _Frame,
        mask: np.ndarray,
        crop_labels: np.ndarray,
        index: int,
        vs: slice,
        us: slice,
    ) -> Detection | None:
        p = self.params
        if np.count_nonzero(mask) < 6:
            return None
        zc = f.z[vs, us]
        pts = _points(f.k, zc, mask, vs.start, us.start)
        centre, axes, _ = _pca(pts)
        normal = axes[:, 2]
        grown = mask
        pts = _points(f.k, zc, grown, vs.start, us.start)
        off = np.abs((pts - centre) @ normal)
        inl = off <= 3.0 * f.sigma(p, pts[:, 2]) + 0.002
        if np.count_nonzero(inl) < 6:
            return None
        pts = pts[inl]
        rr, cc = np.nonzero(grown)
        grown = np.zeros_like(grown)
        grown[rr[inl], cc[inl]] = True
        # Each pixel covers an area ~ z^2 on the blade: weight by it.
        weights = pts[:, 2] ** 2
        weights /= weights.sum()
        centre = weights @ pts
        local = pts - centre
        cov = (local * weights[:, None]).T @ local
        vals, vecs = np.linalg.eigh(cov)
        x, y, zax = vecs[:, 2], vecs[:, 1], vecs[:, 0]
        if np.dot(zax, -centre) < 0:
            zax = -zax
        sx = local @ x
        sy = local @ y
        var_x, var_y = float(vals[2]), float(vals[1])
        length = LENGTH_PER_SIGMA * math.sqrt(max(var_x, 0.0))
        width = WIDTH_PER_SIGMA * math.sqrt(max(var_y, 0.0))
        thickness = 4.0 * math.sqrt(max(float(vals[0]), 0.0))
        ring = _dilate(mask, 2) & ~mask & f.valid[vs, us]
        score = self._score(length, width, thickness, f, ring, vs, us, centre, zax)
        if score is None:
            return None
        # Stem end: the narrow end. Obovate outlines have mass skewed towards the tip and
        # widen towards it; a thin structure leaving one end votes for it.
        sd_x = math.sqrt(max(var_x, 1e-12))
        skew = float(weights @ sx**3) / sd_x**3
        widen = float(weights @ (sx * (sy**2 - var_y))) / (sd_x * max(var_y, 1e-12))
        thin_vote = self._thin_vote(f, ring, vs, us, centre, x, length)
        if -skew + 0.8 * widen + p.thin_vote_weight * thin_vote < 0:
            x = -x
            sx = -sx
        y = np.cross(zax, x)
        x = np.cross(y, zax)
        frame = np.column_stack([x, y, zax])
        lo = float(np.percentile(sx, 1.0))
        near = sx <= lo + 0.1 * length
        stem_y = float(np.median(sy[near])) if np.any(near) else 0.0
        stem = centre + lo * x + stem_y * y
        pixel_indices = self._full_pixels(f, grown, vs, us) if p.trace_pixels else None
        return Detection(
            position_m=centre,
            quat_xyzw=Rotation.from_matrix(frame).as_quat(),
            size_m=(length, width, thickness),
            stem_m=stem,
            points=len(pts),
            score=score,
            pixel_indices=pixel_indices,
        )

    def _full_pixels(self, f: _Frame, mask: np.ndarray, vs: slice, us: slice) -> np.ndarray:
        """Flat full-resolution indices of the valid pixels under a decimated mask."""
        d = f.d
        if d > 1:
            mask = np.repeat(np.repeat(mask, d, axis=0), d, axis=1)
        v0, u0 = vs.start * d, us.start * d
        mask = mask & f.full_valid[v0 : v0 + mask.shape[0], u0 : u0 + mask.shape[1]]
        rr, cc = np.nonzero(mask)
        return (rr + v0) * f.full_k.width_px + (cc + u0)

    def _thin_vote(
        self,
        f: _Frame,
        ring: np.ndarray,
        vs: slice,
        us: slice,
        centre: np.ndarray,
        x: np.ndarray,
        length: float,
    ) -> float:
        """+1 if thin valid structures at the leaf's depth leave the +x end, -1 if they
        leave the other end, 0 when neither or both."""
        thin = ring & ~f.smooth[vs, us]
        if not thin.any():
            return 0.0
        pts = _points(f.k, f.z[vs, us], thin, vs.start, us.start)
        near_depth = np.abs(pts[:, 2] - centre[2]) < 0.15 * length + 0.01
        s = (pts[near_depth] - centre) @ x
        tip = np.count_nonzero(s > 0.35 * length)
        base = np.count_nonzero(s < -0.35 * length)
        if tip + base < 3:
            return 0.0
        return float((tip - base) / (tip + base))

    def _score(
        self,
        length: float,
        width: float,
        thickness: float,
        f: _Frame,
        ring: np.ndarray,
        vs: slice,
        us: slice,
        centre: np.ndarray,
        normal: np.ndarray,
    ) -> float | None:
        p = self.params
        if not (p.min_length_m * 0.6 <= length <= p.max_length_m * 1.3):
            return None
        if not (p.min_width_m * 0.6 <= width <= p.max_width_m * 1.3):
            return None
        s_len = _ramp(length, p.min_length_m * 0.6, p.min_length_m) * _ramp(
            -length, -p.max_length_m * 1.3, -p.max_length_m
        )
        s_wid = _ramp(width, p.min_width_m * 0.6, p.min_width_m) * _ramp(
            -width, -p.max_width_m * 1.3, -p.max_width_m
        )
        aspect = length / max(width, 1e-9)
        s_asp = _ramp(-aspect, -p.max_aspect * 1.4, -p.max_aspect)
        ratio = thickness / max(width, 1e-9)
        s_flat = _ramp(-ratio, -p.max_thickness_ratio * 1.6, -p.max_thickness_ratio)
        # Occlusion: the fraction of the region's outline where something is in front.
        s_occ = 1.0
        if ring.any():
            k = f.k
            zr = f.z[vs, us][ring]
            rr, cc = np.nonzero(ring)
            rays = np.stack(
                [(cc + us.start - k.cx_px) / k.fx_px, (rr + vs.start - k.cy_px) / k.fy_px,
                 np.ones(len(rr))], axis=1)  # fmt: skip
            denom = rays @ normal
            safe = np.where(np.abs(denom) > 1e-6, denom, 1.0)
            plane_z = np.where(np.abs(denom) > 1e-6, (centre @ normal) / safe, zr)
            margin = 3.0 * f.sigma(p, zr) + 0.003
            occluded = np.count_nonzero(zr < plane_z - margin) / len(zr)
            s_occ = _ramp(-occluded, -0.95, -0.8)
        return float(s_len * s_wid * s_asp * s_flat * s_occ)


def _points(k: Intrinsics, z_crop: np.ndarray, mask: np.ndarray, v0: int, u0: int) -> np.ndarray:
    rr, cc = np.nonzero(mask)
    z = z_crop[rr, cc].astype(np.float64)
    pts = np.empty((len(z), 3))
    pts[:, 0] = (cc + u0 - k.cx_px) * z / k.fx_px
    pts[:, 1] = (rr + v0 - k.cy_px) * z / k.fy_px
    pts[:, 2] = z
    return pts


def _ramp(x: float, zero_at: float, one_at: float) -> float:
    if one_at == zero_at:
        return 1.0 if x >= one_at else 0.0
    return float(np.clip((x - zero_at) / (one_at - zero_at), 0.0, 1.0))


def _pca(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroid, axes (columns, largest variance first, right-handed), std devs."""
    centre = points.mean(axis=0)
    local = points - centre
    cov = local.T @ local / max(1, len(points))
    vals, vecs = np.linalg.eigh(cov)
    vecs = vecs[:, ::-1].copy()
    if np.linalg.det(vecs) < 0:
        vecs[:, 2] = -vecs[:, 2]
    return centre, vecs, np.sqrt(np.maximum(vals[::-1], 0.0))
