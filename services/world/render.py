"""Synthetic D435i depth frames of a canopy, rasterised with OpenGL or ray cast with Open3D.

The camera frame is x right, y down, z forward; a camera pose is its position and
orientation in `base`. `render` finds the true depth and the surface of every pixel, by
rasterising the canopy's triangles (`backend="raster"`: OpenGL through EGL, see
`raster.py`) or by casting rays with Open3D (`"raycast"`: one ray per pixel, or, with
`adaptive=True`, every other pixel in each direction plus the pixels between samples
that disagree: see `DepthRenderer`); `"auto"` rasterises where OpenGL works and casts rays
elsewhere. It then applies the D435i model of FACTS.md in this order: Gaussian noise
sigma = z^2 * subpixel / (fx * baseline) * sunlight_factor; flying pixels and holes where
the 3x3 range of the true depth exceeds `edge_threshold_m`; petiole pixels dropping out;
the invalid band on the left (pixel column u < fx * baseline / z); min / max range; 1 mm
quantisation. 0 marks an invalid depth.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from . import raster
from .canopy import Canopy, cylinder_mesh
from .errors import InvalidIntrinsicsError, InvalidParameterError, UnknownLeafError

LABEL_NONE = -1
LABEL_BRANCH = -2
LABEL_BACKGROUND = -3
_INVALID_ID = o3d.t.geometry.RaycastingScene.INVALID_ID
BACKENDS = ("auto", "raster", "raycast")

log = logging.getLogger(__name__)
_fallback_logged = False


class Intrinsics(NamedTuple):
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


def intrinsics_d435(width: int = 848) -> Intrinsics:
    """Nominal D435i depth intrinsics (FACTS.md); a real unit reports its own."""
    if width == 848:
        return Intrinsics(425.0, 425.0, 423.0, 240.0, 848, 480)
    if width == 640:
        return Intrinsics(384.0, 384.0, 320.0, 236.0, 640, 480)
    raise InvalidIntrinsicsError("width", width, "848 or 640")


@dataclass(frozen=True)
class D435Model:
    """Sensor model parameters. Edge, petiole and band figures are plausible guesses
    (*unverified*), tuned to look like D435i frames, not measured."""

    baseline_m: float = 0.050
    subpixel: float = 0.08
    sunlight_factor: float = 1.0
    min_range_m: float | None = None  # None: fx * baseline / 126 (MinZ, FACTS.md)
    max_range_m: float = 10.0
    depth_unit_m: float = 0.001
    left_band: bool = True
    left_band_scale: float = 1.0
    edge_threshold_m: float = 0.01
    edge_invalid_prob: float = 0.3
    edge_flying_prob: float = 0.3
    petiole_dropout_prob: float = 0.5

    def min_range_for(self, intrinsics: Intrinsics) -> float:
        if self.min_range_m is not None:
            return self.min_range_m
        return intrinsics.fx * self.baseline_m / 126.0

    def noise_sigma_m(self, depth_m: np.ndarray, fx: float) -> np.ndarray:
        return depth_m**2 * (self.subpixel * self.sunlight_factor / (fx * self.baseline_m))


@dataclass(frozen=True)
class RenderResult:
    """`depth_m`: the sensor's depth (0 = invalid). `leaf_id`: what each pixel's ray hits
    first, before any sensor effect (leaf id, `LABEL_BRANCH`, `LABEL_BACKGROUND` for the
    wall / ground / far trees and for rays that hit nothing). `true_depth_m`: geometric
    z-depth, 0 where nothing is hit."""

    depth_m: np.ndarray
    leaf_id: np.ndarray
    true_depth_m: np.ndarray


def look_at_quat(
    camera_position_m: Sequence[float],
    target_m: Sequence[float],
    up: Sequence[float] = (0.0, 0.0, 1.0),
) -> np.ndarray:
    """Orientation of a camera at `camera_position_m` looking at `target_m`, image up
    along `up` (camera x right, y down, z forward)."""
    z = np.asarray(target_m, float) - np.asarray(camera_position_m, float)
    if np.linalg.norm(z) < 1e-9:
        raise InvalidParameterError("target_m", target_m, "a point away from the camera")
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Rotation.from_matrix(np.column_stack([x, y, z])).as_quat()


def _check_intrinsics(intrinsics: Sequence[float]) -> Intrinsics:
    try:
        k = Intrinsics(*intrinsics)
    except TypeError as exc:
        raise InvalidIntrinsicsError(
            "intrinsics", intrinsics, "(fx, fy, cx, cy, width, height)"
        ) from exc
    if not (k.fx > 0 and k.fy > 0 and all(math.isfinite(v) for v in k[:4])):
        raise InvalidIntrinsicsError("intrinsics", intrinsics, "finite fx, fy > 0")
    if int(k.width) != k.width or int(k.height) != k.height or k.width < 2 or k.height < 2:
        raise InvalidIntrinsicsError("intrinsics", intrinsics, "integer width, height >= 2")
    return Intrinsics(float(k.fx), float(k.fy), float(k.cx), float(k.cy), int(k.width),
                      int(k.height))  # fmt: skip


def _camera_pose(position: Sequence[float], quat: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(position, dtype=float)
    q = np.asarray(quat, dtype=float)
    if p.shape != (3,) or q.shape != (4,) or not np.all(np.isfinite(np.r_[p, q])):
        raise InvalidParameterError("camera pose", (position, quat),
                                    "position [x,y,z] + quat [x,y,z,w]")  # fmt: skip
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise InvalidParameterError("camera_quat_xyzw", quat, "a unit quaternion [x, y, z, w]")
    return p, Rotation.from_quat(q).as_matrix()


class _Rays:
    """The normalised image coordinates of each column (`u`) and row (`v`): the ray of
    pixel (row, col) is (u[col], v[row], 1) in the camera frame, so t_hit is the z-depth."""

    def __init__(self, k: Intrinsics) -> None:
        self.u = (np.arange(k.width, dtype=np.float32) - k.cx) / k.fx
        self.v = (np.arange(k.height, dtype=np.float32) - k.cy) / k.fy
        self.columns = np.arange(k.width, dtype=np.float32)


@dataclass(frozen=True)
class _Static:
    """What the sensor model takes from the geometry alone (kept with it, so a camera at
    rest pays only for the random part): labels, the true depth and its noise, the
    pixels at depth edges with the 3x3 minimum and range of the depth there, the pixels
    on thin geometry (petioles), and the pixels invalid whatever the noise (no hit,
    under the minimum range, in the left band)."""

    labels: np.ndarray
    true_depth: np.ndarray
    sigma: np.ndarray
    edge_pixels: np.ndarray  # flat indices
    edge_low: np.ndarray
    edge_spread: np.ndarray
    thin_pixels: np.ndarray  # flat indices
    invalid: np.ndarray
    may_pass_max_range: bool


def _ray_array(origin: np.ndarray, rot: np.ndarray, uu: np.ndarray, vv: np.ndarray) -> np.ndarray:
    """Open3D rays (origin, direction) in `base` through the normalised image points
    (uu, vv), broadcast together: direction R (u, v, 1), written out per component (a BLAS
    product of an (N, 3) array with a 3 x 3 costs more than these sums when threads are
    scarce)."""
    shape = np.broadcast_shapes(np.shape(uu), np.shape(vv))
    rays = np.empty((*shape, 6), np.float32)
    rays[..., :3] = origin
    r = rot.astype(np.float32)
    for j in range(3):
        rays[..., 3 + j] = uu * r[j, 0] + vv * r[j, 1] + r[j, 2]
    return rays


def _filter3(a: np.ndarray, op: np.ufunc) -> np.ndarray:
    """3x3 minimum or maximum (`op` = np.minimum / np.maximum), the border clamped (the
    same as scipy.ndimage's default 'reflect' for a 3-wide window), as shifted ufuncs:
    several times faster than `ndimage.minimum_filter` on a depth image."""
    rows = a.copy()
    op(rows[:, 1:], a[:, :-1], out=rows[:, 1:])
    op(rows[:, :-1], a[:, 1:], out=rows[:, :-1])
    out = rows.copy()
    op(out[1:], rows[:-1], out=out[1:])
    op(out[:-1], rows[1:], out=out[:-1])
    return out


def _quad(
    centre: np.ndarray, e1: np.ndarray, e2: np.ndarray, half_m: float
) -> tuple[np.ndarray, np.ndarray]:
    c = [centre + half_m * (sa * e1 + sb * e2) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    return np.array(c), np.array([[0, 1, 2], [0, 2, 3]], np.int32)


class DepthRenderer:
    """Renders a canopy. Each leaf blade, each petiole and each branch is one geometry of
    the ray-casting scene; `geometry_label[gid]` maps a geometry id to a leaf id,
    `LABEL_BRANCH` or `LABEL_BACKGROUND` (and `geometry_branch[gid]` to a branch id).
    Removing leaves rebuilds the scene (Open3D scenes cannot drop geometry). The geometry
    of the last pose, and what the sensor model takes from it alone (`_Static`), are kept,
    so a camera at rest only pays for the noise and the random artefacts.

    `backend`: "raster" (OpenGL; every pixel sampled at its centre, as one ray per pixel
    would), "raycast" (Open3D) or "auto" (raster where OpenGL works, else raycast, said
    once in the log); `self.backend` is the one in use. "raster" where OpenGL does not work
    raises `raster.RasterUnavailableError`.

    Ray casting only: with `adaptive=True` (default) rays are cast on every other row and
    column; a pixel between samples takes the mean of its 2 or 4 neighbouring samples when
    they all hit the same geometry within `adaptive_tolerance_m` of each other, else its
    own ray is cast. Objects thinner than ~2 px that fall between samples are missed; everything
    else matches per-pixel casting to well under 1 mm."""

    def __init__(
        self,
        canopy: Canopy,
        *,
        background: Literal["indoor", "outdoor", "none"] = "indoor",
        model: D435Model | None = None,
        wall_distance_m: float = 1.2,
        ground_z_m: float = -0.40,
        adaptive: bool = True,
        adaptive_tolerance_m: float = 0.002,
        seed: int = 0,
        backend: Literal["auto", "raster", "raycast"] = "auto",
    ) -> None:
        if background not in ("indoor", "outdoor", "none"):
            raise InvalidParameterError("background", background, "'indoor', 'outdoor' or 'none'")
        if backend not in BACKENDS:
            raise InvalidParameterError("backend", backend, "'auto', 'raster' or 'raycast'")
        self.canopy = canopy
        self.model = model or D435Model()
        self.adaptive = adaptive
        self.adaptive_tolerance_m = adaptive_tolerance_m
        self._rays: dict[Intrinsics, _Rays] = {}
        self._removed: set[int] = set()
        meshes: list[
            tuple[np.ndarray, np.ndarray, int, int, bool]
        ] = []  # v, t, label, branch, thin
        for leaf in canopy.leaves:
            meshes.append((leaf.blade_vertices_m, leaf.blade_triangles, leaf.leaf_id, -1, False))
            meshes.append((leaf.petiole_vertices_m, leaf.petiole_triangles, leaf.leaf_id, -1, True))
        for branch in canopy.branches:
            v, t = branch.mesh()
            meshes.append((v, t, LABEL_BRANCH, branch.branch_id, False))
        for v, t in self._background_meshes(background, wall_distance_m, ground_z_m, seed):
            meshes.append((v, t, LABEL_BACKGROUND, -1, False))
        self._mesh_label = np.array([lab for _, _, lab, _, _ in meshes], np.int32)
        self._mesh_branch = np.array([br for _, _, _, br, _ in meshes], np.int32)
        self._mesh_thin = np.array([thin for *_, thin in meshes], bool)
        self._raster: raster.Rasteriser | None = None
        if backend != "raycast":
            try:
                self._raster = raster.Rasteriser([(v, t) for v, t, *_ in meshes])
            except raster.RasterUnavailableError as exc:
                if backend == "raster":
                    raise
                _log_fallback(exc)
        self.backend = "raster" if self._raster is not None else "raycast"
        self._meshes = (
            []
            if self._raster is not None
            else [
                (o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(t.astype(np.uint32)))
                for v, t, *_ in meshes
            ]
        )
        self._build()

    def _background_meshes(
        self, background: str, wall_distance_m: float, ground_z_m: float, seed: int
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        c = self.canopy
        f = c.facing
        lat = np.cross([0.0, 0.0, 1.0], f)
        lat = lat / np.linalg.norm(lat) if np.linalg.norm(lat) > 1e-6 else np.array([1.0, 0, 0])
        lo, _ = c.bounds_m()
        ground_z = min(ground_z_m, float(lo[2]) - 0.05)
        out: list[tuple[np.ndarray, np.ndarray]] = []
        if background == "none":
            return out
        ground_centre = np.array([c.centre_m[0], c.centre_m[1], ground_z])
        if background == "indoor":
            wall = c.centre_m - wall_distance_m * f
            up = np.cross(f, lat)
            out.append(_quad(wall, lat, up, 5.0))
            out.append(_quad(ground_centre, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), 5.0))
        else:
            out.append(_quad(ground_centre, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), 30.0))
            rng = np.random.default_rng([seed, c.seed])
            for _ in range(12):
                base = ground_centre - rng.uniform(3.0, 8.0) * f + rng.uniform(-6.0, 6.0) * lat
                top = base + np.array([0.0, 0.0, rng.uniform(2.0, 4.0)])
                out.append(cylinder_mesh(base, top, rng.uniform(0.5, 1.5), 12))
        return out

    def _build(self) -> None:
        """Geometry ids for the meshes left (removed leaves dropped), in mesh order."""
        lab = self._mesh_label
        kept = ~np.isin(lab, sorted(self._removed)) | (lab < 0)
        gid_of_mesh = np.where(kept, np.cumsum(kept) - 1, -1)
        if self._raster is not None:
            self._raster.set_active(2 * lab + self._mesh_thin, kept, 2 * LABEL_BACKGROUND)
        else:
            scene = o3d.t.geometry.RaycastingScene()
            for i in np.flatnonzero(kept):
                gid = scene.add_triangles(*self._meshes[i])
                assert gid == gid_of_mesh[i]
            self._scene = scene
        self._version = getattr(self, "_version", 0) + 1
        self._cached: tuple[tuple, _Static] | None = None
        # Extra last entry for no hit (INVALID_ID of a ray, the clear value of a raster).
        self.geometry_label = np.array([*lab[kept], LABEL_BACKGROUND], np.int32)
        self.geometry_branch = np.array([*self._mesh_branch[kept], -1], np.int32)
        # What the sensor model needs of a pixel's surface, in one int: 2 x label + thin.
        thin = np.array([*self._mesh_thin[kept], False])
        self._geometry_code = (2 * self.geometry_label + thin).astype(np.int32)

    @property
    def removed_leaf_ids(self) -> frozenset[int]:
        return frozenset(self._removed)

    def remove_leaves(self, leaf_ids: Iterable[int]) -> None:
        ids = {int(i) for i in leaf_ids}
        unknown = tuple(sorted(ids - set(self.canopy.leaf_ids)))
        if unknown:
            raise UnknownLeafError(unknown, len(self.canopy.leaves))
        if ids - self._removed:
            self._removed |= ids
            self._build()

    def _rays_for(self, k: Intrinsics) -> _Rays:
        if k not in self._rays:
            self._rays[k] = _Rays(k)
        return self._rays[k]

    def _cast(
        self, origin: np.ndarray, rot: np.ndarray, uu: np.ndarray, vv: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Cast the rays through the normalised image points (uu, vv), broadcast together;
        z-depth (inf: no hit) and geometry index (the last index: no hit), in that shape.
        """
        rays = _ray_array(origin, rot, uu, vv)
        shape = rays.shape[:-1]
        hit = self._scene.cast_rays(o3d.core.Tensor.from_numpy(rays.reshape(-1, 6)))
        gid = np.minimum(hit["geometry_ids"].numpy(), len(self.geometry_label) - 1)
        return hit["t_hit"].numpy().reshape(shape), gid.astype(np.int32).reshape(shape)

    def _geometry(
        self, p: np.ndarray, rot: np.ndarray, k: Intrinsics
    ) -> tuple[np.ndarray, np.ndarray]:
        """True z-depth (inf where nothing is hit) and surface code (2 x label + thin) per
        pixel."""
        if self._raster is not None:
            return self._raster.render(p, rot, tuple(k))
        depth, gid = self._cast_image(p, rot, k)
        return depth, self._geometry_code.take(gid)

    def _cast_image(
        self, p: np.ndarray, rot: np.ndarray, k: Intrinsics
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ray cast: true z-depth (inf where nothing is hit) and geometry index per pixel."""
        rays = self._rays_for(k)
        h, w = k.height, k.width
        if not self.adaptive:
            return self._cast(p, rot, rays.u[None, :], rays.v[:, None])
        tc, gc = self._cast(p, rot, rays.u[None, ::2], rays.v[::2, None])
        depth = np.full((h, w), np.inf, np.float32)
        gid = np.zeros((h, w), np.int32)
        depth[::2, ::2] = tc
        gid[::2, ::2] = gc
        tol = self.adaptive_tolerance_m
        todo = np.zeros((h, w), bool)  # the pixels to cast one by one
        # Pixels between two samples on a row, between two on a column, and between four.
        for dr, dc in ((0, 1), (1, 0), (1, 1)):
            nr = (h - dr) // 2 if dr else (h + 1) // 2
            nc = (w - dc) // 2 if dc else (w + 1) // 2
            # Samples around pixel (2i + dr, 2j + dc): coarse[i + a, j + b], a <= dr, b <= dc.
            nbr_t = [tc[a : a + nr, b : b + nc] for a in range(dr + 1) for b in range(dc + 1)]
            nbr_g = [gc[a : a + nr, b : b + nc] for a in range(dr + 1) for b in range(dc + 1)]
            same = nbr_g[0] == nbr_g[1]
            lo, hi, total = nbr_t[0], nbr_t[0], nbr_t[0] + nbr_t[1]
            for g in nbr_g[2:]:
                same &= g == nbr_g[0]
            for t in nbr_t[1:]:
                lo = np.minimum(lo, t)
                hi = np.maximum(hi, t)
            for t in nbr_t[2:]:
                total += t
            # Samples on the same geometry are all hits or all misses (inf - inf: nan,
            # which passes: the pixel between misses too).
            with np.errstate(invalid="ignore"):
                ok = same & ~(hi - lo > tol)
            sub_d = depth[dr::2, dc::2]
            sub_g = gid[dr::2, dc::2]
            sub_d[:nr, :nc] = np.where(ok, total * np.float32(1.0 / len(nbr_t)), np.inf)
            sub_g[:nr, :nc] = nbr_g[0]
            bad = todo[dr::2, dc::2]
            bad[...] = True
            bad[:nr, :nc] = ~ok
        # in image order: neighbouring rays one after the other (kinder to the caches)
        r_idx, c_idx = np.nonzero(todo)
        if r_idx.size:
            t, g = self._cast(p, rot, rays.u[c_idx], rays.v[r_idx])
            depth[r_idx, c_idx] = t
            gid[r_idx, c_idx] = g
        return depth, gid

    def render(
        self,
        camera_position_m: Sequence[float],
        camera_quat_xyzw: Sequence[float],
        intrinsics: Sequence[float],
        rng: np.random.Generator | None,
    ) -> RenderResult:
        """`rng=None` gives an ideal frame: no noise and no random artefacts (the left
        band, range limits and quantisation still apply)."""
        k = _check_intrinsics(intrinsics)
        p, rot = _camera_pose(camera_position_m, camera_quat_xyzw)
        m = self.model
        key = (p.tobytes(), rot.tobytes(), k, self._version)
        if self._cached is not None and self._cached[0] == key:
            st = self._cached[1]
        else:
            st = self._static(*self._geometry(p, rot, k), k)
            self._cached = (key, st)
        if rng is None:
            depth = st.true_depth.copy()
        else:
            depth = rng.standard_normal(st.true_depth.shape, dtype=np.float32)
            depth *= st.sigma
            depth += st.true_depth
            flat = depth.reshape(-1)
            if st.edge_pixels.size:
                u = rng.random(st.edge_pixels.size)
                holes = u < m.edge_invalid_prob
                flying = (u >= m.edge_invalid_prob) & (u < m.edge_invalid_prob + m.edge_flying_prob)
                flat[st.edge_pixels[holes]] = 0.0
                n_fly = int(np.count_nonzero(flying))
                flat[st.edge_pixels[flying]] = (
                    st.edge_low[flying]
                    + rng.random(n_fly, dtype=np.float32) * st.edge_spread[flying]
                )
            drop = rng.random(st.thin_pixels.size) < m.petiole_dropout_prob
            flat[st.thin_pixels[drop]] = 0.0
        invalid = depth <= 0
        invalid |= st.invalid
        if st.may_pass_max_range:
            invalid |= depth > m.max_range_m
        np.copyto(depth, np.float32(0.0), where=invalid)
        if m.depth_unit_m > 0:
            depth *= np.float32(1.0 / m.depth_unit_m)
            np.rint(depth, out=depth)
            depth *= np.float32(m.depth_unit_m)
        return RenderResult(depth_m=depth, leaf_id=st.labels, true_depth_m=st.true_depth)

    def _static(self, true_d: np.ndarray, code: np.ndarray, k: Intrinsics) -> _Static:
        m = self.model
        hit = np.isfinite(true_d)
        true_depth = np.where(hit, true_d, np.float32(0.0)).astype(np.float32)
        far = np.where(hit, true_d, np.float32(m.max_range_m)).astype(np.float32)
        lo_3x3 = _filter3(far, np.minimum)
        spread = _filter3(far, np.maximum)
        spread -= lo_3x3
        edges = np.flatnonzero(spread > m.edge_threshold_m)
        thin = np.flatnonzero(code & 1)
        invalid = ~hit | (true_depth < m.min_range_for(k))
        if m.left_band:
            # Column u is in the band where u < fx * baseline * scale / z.
            cols = self._rays_for(k).columns[None, :]
            invalid |= cols * true_depth < np.float32(k.fx * m.baseline_m * m.left_band_scale)
        sigma = m.noise_sigma_m(true_depth, k.fx).astype(np.float32, copy=False)
        z_max = np.float64(true_depth.max())
        labels = code >> 1
        # Kept for the frames to come and handed to every caller: read-only.
        labels.flags.writeable = False
        true_depth.flags.writeable = False
        return _Static(
            labels=labels,
            true_depth=true_depth,
            sigma=sigma,
            edge_pixels=edges,
            edge_low=lo_3x3.reshape(-1)[edges],
            edge_spread=spread.reshape(-1)[edges],
            thin_pixels=thin,
            invalid=invalid,
            # the noise can carry a depth past the maximum range only this near it (sigma
            # grows with the depth: the deepest pixel decides)
            may_pass_max_range=bool(z_max + 10.0 * m.noise_sigma_m(z_max, k.fx) > m.max_range_m),
        )


def _log_fallback(exc: Exception) -> None:
    global _fallback_logged
    if not _fallback_logged:
        log.warning("depth rendering by Open3D ray casting (slower): %s", exc)
        _fallback_logged = True


def visible_fraction(
    leaf_id_image: np.ndarray,
    canopy: Canopy,
    camera_position_m: Sequence[float],
    camera_quat_xyzw: Sequence[float],
    intrinsics: Sequence[float],
    leaf_ids: Iterable[int] | None = None,
) -> dict[int, float]:
    """Per leaf: pixels where the leaf's blade is the first thing seen (from
    `leaf_id_image`, pixels whose ray also crosses that blade, so petiole pixels do not
    count) over the pixels whose ray crosses the blade at all, i.e. the pixel count the
    blade would have if rendered alone. Only leaves with at least one such pixel appear.
    Removed leaves should be left out of `leaf_ids`."""
    k = _check_intrinsics(intrinsics)
    p, rot = _camera_pose(camera_position_m, camera_quat_xyzw)
    img = np.asarray(leaf_id_image)
    if img.shape != (k.height, k.width):
        raise InvalidParameterError("leaf_id_image", img.shape, f"shape {(k.height, k.width)}")
    wanted = list(canopy.leaf_ids if leaf_ids is None else leaf_ids)
    scene = o3d.t.geometry.RaycastingScene()
    gid_leaf = []
    for leaf_id in wanted:
        leaf = canopy.leaf(leaf_id)
        scene.add_triangles(
            o3d.core.Tensor(leaf.blade_vertices_m.astype(np.float32)),
            o3d.core.Tensor(leaf.blade_triangles.astype(np.uint32)),
        )
        gid_leaf.append(leaf_id)
    if not gid_leaf:
        return {}
    grid = _Rays(k)
    rays = _ray_array(p, rot, grid.u[None, :], grid.v[:, None]).reshape(-1, 6)
    hits = scene.list_intersections(o3d.core.Tensor.from_numpy(rays))
    splits = hits["ray_splits"].numpy()
    ray_of = np.repeat(np.arange(len(splits) - 1), np.diff(splits))
    geom = hits["geometry_ids"].numpy().astype(np.int64)
    pairs = np.unique(ray_of * len(gid_leaf) + geom)
    ray_u, geom_u = pairs // len(gid_leaf), pairs % len(gid_leaf)
    alone = np.bincount(geom_u, minlength=len(gid_leaf))
    leaf_arr = np.array(gid_leaf)
    seen = img.reshape(-1)[ray_u] == leaf_arr[geom_u]
    visible = np.bincount(geom_u[seen], minlength=len(gid_leaf))
    return {int(leaf_arr[i]): float(visible[i] / alone[i]) for i in np.nonzero(alone)[0]}
