"""Procedural, seeded canopy patches: branches as cylinders, leaves on petioles.

Everything is in the arm's `base` frame (z up). A canopy patch is a slab centred on
`centre_m`, `width_m` across, `height_m` tall and `depth_m` thick along `facing` (the unit
vector from the canopy towards the robot). A trunk runs up behind the slab, primary
branches run sideways from it and twigs run forward into the slab; leaves hang off all of
them. Leaf blades are obovate, bent along the midrib and cupped across it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InvalidParameterError, InvalidSeedError, UnknownCropError, UnknownLeafError

BLADE_SAMPLES_ALONG = 18
BLADE_SAMPLES_ACROSS = 9  # odd, so that the middle column is the midrib
PETIOLE_SEGMENTS = 6
BRANCH_SEGMENTS = 10
MAX_NORMAL_TILT_RAD = math.radians(50.0)
MAX_BEND_SAG_RATIO = 0.055  # midrib sag / length: end slopes up to ~12.5 deg
MAX_CUP_EDGE_SLOPE_RAD = math.radians(25.0)
LEAF_BRANCH_TILT_RAD = math.radians(5.0)  # spread of midrib-to-branch angles about 90 deg


@dataclass(frozen=True)
class CropSpec:
    """Leaf size ranges of one crop. Avocado from FACTS.md; citrus figures are
    approximate horticultural values (*unverified*)."""

    name: str
    length_range_m: tuple[float, float]
    length_mean_m: float
    width_range_m: tuple[float, float]
    width_mean_m: float
    petiole_length_range_m: tuple[float, float]
    petiole_radius_m: float
    # Outline half-width ~ u**base_exponent * (1 - u)**tip_exponent, u = 0 at the base:
    # base_exponent > tip_exponent puts the widest point beyond the middle (obovate).
    base_exponent: float = 0.8
    tip_exponent: float = 0.5

    @property
    def outline_fill(self) -> float:
        """Blade area / (length * width) of the outline."""
        u = np.linspace(0.0, 1.0, 2001)
        g = u**self.base_exponent * (1.0 - u) ** self.tip_exponent
        return float(np.trapezoid(g / g.max(), u))


CROPS: dict[str, CropSpec] = {
    "avocado": CropSpec("avocado", (0.054, 0.150), 0.091, (0.024, 0.086), 0.048, (0.010, 0.030),
                        0.0015),
    "clementine": CropSpec("clementine", (0.045, 0.090), 0.065, (0.020, 0.040), 0.030,
                           (0.005, 0.015), 0.0010, 0.75, 0.55),
    "lemon": CropSpec("lemon", (0.060, 0.120), 0.090, (0.030, 0.060), 0.045, (0.005, 0.012),
                      0.0012, 0.75, 0.55),
    "grapefruit": CropSpec("grapefruit", (0.070, 0.150), 0.105, (0.035, 0.075), 0.055,
                           (0.008, 0.020), 0.0015, 0.75, 0.55),
}  # fmt: skip


def _frozen(a: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Branch:
    """A branch (or the trunk) as a cylinder from `start_m` to `end_m`."""

    branch_id: int
    start_m: np.ndarray
    end_m: np.ndarray
    radius_m: float
    parent_id: int | None = None

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.end_m - self.start_m))

    def mesh(self, segments: int = BRANCH_SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
        return cylinder_mesh(self.start_m, self.end_m, self.radius_m, segments)


@dataclass(frozen=True, eq=False)
class Leaf:
    """One leaf. `axis` is the blade's chord from the stem point to the tip, `normal` the
    normal of the chord plane on the side facing the robot; `length_m` is the midrib's arc
    length and `width_m` the blade's width across that plane. The midrib polyline starts at
    `blade_start_m`."""

    leaf_id: int
    crop: str
    centre_m: np.ndarray
    normal: np.ndarray
    axis: np.ndarray
    length_m: float
    width_m: float
    petiole_base_m: np.ndarray
    blade_start_m: np.ndarray
    petiole_radius_m: float
    blade_vertices_m: np.ndarray = field(repr=False)
    blade_triangles: np.ndarray = field(repr=False)
    petiole_vertices_m: np.ndarray = field(repr=False)
    petiole_triangles: np.ndarray = field(repr=False)
    midrib_m: np.ndarray = field(repr=False)

    @property
    def petiole_length_m(self) -> float:
        return float(np.linalg.norm(self.blade_start_m - self.petiole_base_m))

    @property
    def width_direction(self) -> np.ndarray:
        return np.cross(self.normal, self.axis)

    @property
    def quat_xyzw(self) -> np.ndarray:
        """The leaf pose's orientation (DESIGN.md): x = midrib, z = blade normal."""
        m = np.column_stack([self.axis, self.width_direction, self.normal])
        return Rotation.from_matrix(m).as_quat()

    @property
    def tip_m(self) -> np.ndarray:
        return self.midrib_m[-1]


@dataclass(frozen=True, eq=False)
class Canopy:
    seed: int
    crop: str
    centre_m: np.ndarray
    facing: np.ndarray
    leaves: tuple[Leaf, ...]
    branches: tuple[Branch, ...]

    @property
    def leaf_ids(self) -> tuple[int, ...]:
        return tuple(leaf.leaf_id for leaf in self.leaves)

    def leaf(self, leaf_id: int) -> Leaf:
        for leaf in self.leaves:
            if leaf.leaf_id == leaf_id:
                return leaf
        raise UnknownLeafError((leaf_id,), len(self.leaves))

    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds of all leaf and branch geometry."""
        pts = [leaf.blade_vertices_m for leaf in self.leaves]
        pts += [leaf.petiole_vertices_m for leaf in self.leaves]
        pts += [b.mesh()[0] for b in self.branches]
        if not pts:
            return self.centre_m.copy(), self.centre_m.copy()
        allp = np.concatenate(pts)
        return allp.min(axis=0), allp.max(axis=0)


# ---------------------------------------------------------------------------- geometry


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def any_perpendicular(v: np.ndarray) -> np.ndarray:
    ref = np.array([1.0, 0.0, 0.0]) if abs(v[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    return _unit(np.cross(v, ref))


def cylinder_mesh(
    start_m: np.ndarray, end_m: np.ndarray, radius_m: float, segments: int = BRANCH_SEGMENTS
) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder: vertices (2 * segments + 2, 3) and outward triangles (int32)."""
    start = np.asarray(start_m, dtype=float)
    end = np.asarray(end_m, dtype=float)
    e = _unit(end - start)
    u = any_perpendicular(e)
    v = np.cross(e, u)
    ang = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    ring = radius_m * (np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v)
    verts = np.concatenate([start + ring, end + ring, start[None], end[None]])
    k = np.arange(segments)
    k1 = (k + 1) % segments
    n = segments
    side = np.concatenate([np.stack([k, k1, k1 + n], 1), np.stack([k, k1 + n, k + n], 1)])
    caps = np.concatenate(
        [
            np.stack([np.full(n, 2 * n), k1, k], 1),
            np.stack([np.full(n, 2 * n + 1), k + n, k1 + n], 1),
        ]
    )
    return verts, np.concatenate([side, caps]).astype(np.int32)


def _grid_triangles(n_along: int, n_across: int) -> np.ndarray:
    idx = np.arange(n_along * n_across).reshape(n_along, n_across)
    a = idx[:-1, :-1].ravel()
    b = idx[1:, :-1].ravel()
    c = idx[1:, 1:].ravel()
    d = idx[:-1, 1:].ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int32)


def build_leaf(
    leaf_id: int,
    crop: CropSpec | str,
    petiole_base_m: Sequence[float],
    petiole_direction: Sequence[float],
    petiole_length_m: float,
    axis: Sequence[float],
    normal: Sequence[float],
    length_m: float,
    width_m: float,
    bend_sag_ratio: float = 0.0,
    cup_edge_slope_rad: float = 0.0,
) -> Leaf:
    """Build one leaf's geometry. `normal` is made perpendicular to `axis`.
    `bend_sag_ratio` > 0 bows the midrib towards `normal` (the middle of the blade nearer
    the viewer than its base and tip); `cup_edge_slope_rad` > 0 turns the margins towards
    `normal` (a cup), < 0 away from it."""
    spec = _crop_spec(crop)
    axis_v = _unit(np.asarray(axis, dtype=float))
    n = np.asarray(normal, dtype=float)
    n = _unit(n - np.dot(n, axis_v) * axis_v)
    w_dir = np.cross(n, axis_v)
    p_dir = _unit(np.asarray(petiole_direction, dtype=float))
    base = np.asarray(petiole_base_m, dtype=float)
    start = base + petiole_length_m * p_dir

    u = np.linspace(0.0, 1.0, BLADE_SAMPLES_ALONG)
    v = np.linspace(-1.0, 1.0, BLADE_SAMPLES_ACROSS)
    g = u**spec.base_exponent * (1.0 - u) ** spec.tip_exponent
    half_w = 0.5 * width_m * g / g.max()
    x = u * length_m
    z_bend = bend_sag_ratio * length_m * 4.0 * u * (1.0 - u)
    arc = np.sum(np.hypot(np.diff(x), np.diff(z_bend)))
    scale = length_m / arc  # make the midrib polyline exactly length_m long
    x *= scale
    z_bend *= scale
    cup = math.tan(cup_edge_slope_rad) / (2.0 * 0.5 * width_m)  # z = cup * y**2
    y_grid = v[None, :] * half_w[:, None]
    z_grid = z_bend[:, None] + cup * y_grid**2
    x_grid = np.broadcast_to(x[:, None], y_grid.shape)
    local = np.stack([x_grid, y_grid, z_grid], -1).reshape(-1, 3)
    rot = np.column_stack([axis_v, w_dir, n])
    blade = start + local @ rot.T
    tris = _grid_triangles(BLADE_SAMPLES_ALONG, BLADE_SAMPLES_ACROSS)
    midrib = blade.reshape(BLADE_SAMPLES_ALONG, BLADE_SAMPLES_ACROSS, 3)[
        :, BLADE_SAMPLES_ACROSS // 2
    ]

    t = blade[tris]
    areas = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    centre = (areas[:, None] * t.mean(axis=1)).sum(axis=0) / areas.sum()
    pv, pt = cylinder_mesh(base, start, spec.petiole_radius_m, PETIOLE_SEGMENTS)
    return Leaf(
        leaf_id=leaf_id,
        crop=spec.name,
        centre_m=_frozen(centre),
        normal=_frozen(n),
        axis=_frozen(axis_v),
        length_m=float(length_m),
        width_m=float(2.0 * half_w.max()),
        petiole_base_m=_frozen(base),
        blade_start_m=_frozen(start),
        petiole_radius_m=spec.petiole_radius_m,
        blade_vertices_m=_frozen(blade),
        blade_triangles=_frozen(tris, np.int32),
        petiole_vertices_m=_frozen(pv),
        petiole_triangles=_frozen(pt, np.int32),
        midrib_m=_frozen(midrib),
    )


# ---------------------------------------------------------------------------- generator


def _crop_spec(crop: CropSpec | str) -> CropSpec:
    if isinstance(crop, CropSpec):
        return crop
    if not isinstance(crop, str) or crop not in CROPS:
        raise UnknownCropError(crop, tuple(CROPS))
    return CROPS[crop]


def _vector(name: str, value: Sequence[float], unit: bool = False) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidParameterError(name, value, "3 finite numbers") from exc
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise InvalidParameterError(name, value, "3 finite numbers")
    if unit:
        norm = np.linalg.norm(arr)
        if norm < 1e-9:
            raise InvalidParameterError(name, value, "a non-zero direction")
        arr = arr / norm
    return arr


def _positive(name: str, value: float) -> float:
    if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
        raise InvalidParameterError(name, value, "a finite number > 0")
    return float(value)


def _sample_size(rng: np.random.Generator, spec: CropSpec) -> tuple[float, float]:
    lo, hi = spec.length_range_m
    length = float(np.clip(rng.normal(spec.length_mean_m, (hi - lo) / 5.0), lo, hi))
    ratio = rng.normal(spec.width_mean_m / spec.length_mean_m, 0.06)
    wlo, whi = spec.width_range_m
    width = float(np.clip(length * ratio, wlo, whi))
    return length, width


def _tilted(rng: np.random.Generator, centre_dir: np.ndarray, max_tilt_rad: float) -> np.ndarray:
    """A direction uniformly distributed on the spherical cap around `centre_dir`."""
    cos_t = rng.uniform(math.cos(max_tilt_rad), 1.0)
    sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    phi = rng.uniform(0.0, 2.0 * math.pi)
    u = any_perpendicular(centre_dir)
    v = np.cross(centre_dir, u)
    return cos_t * centre_dir + sin_t * (math.cos(phi) * u + math.sin(phi) * v)


def _leaf_orientation(
    rng: np.random.Generator,
    facing: np.ndarray,
    branch_dir: np.ndarray,
    up: np.ndarray,
    max_normal_tilt_rad: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Midrib direction and blade normal. The midrib is nearly perpendicular to the branch
    (a cutter sliding along it meets the branch edge-on), its tip raised towards the robot
    by up to ~45 deg (leaves held out of the canopy), drooping more often than not; the
    normal is within `max_normal_tilt_rad` of `facing`."""
    fwd = facing - np.dot(facing, branch_dir) * branch_dir
    e2 = _unit(fwd) if np.linalg.norm(fwd) > 1e-3 else any_perpendicular(branch_dir)
    e1 = np.cross(branch_dir, e2)
    if (np.dot(e1, up) < 0) != (rng.random() < 0.7):
        e1 = -e1
    forward_reach = float(np.dot(facing, e2))
    max_elev = min(max_normal_tilt_rad, math.radians(45.0))
    elev = rng.uniform(-math.radians(10.0), max_elev)
    alpha = math.asin(float(np.clip(math.sin(elev) / max(forward_reach, 1e-6), -1.0, 1.0)))
    axis = math.cos(alpha) * e1 + math.sin(alpha) * e2
    axis = _unit(axis + rng.normal(0.0, LEAF_BRANCH_TILT_RAD) * branch_dir)
    flat = facing - np.dot(facing, axis) * axis
    flat_n = _unit(flat) if np.linalg.norm(flat) > 1e-6 else any_perpendicular(axis)
    cos_elev = math.sqrt(max(0.0, 1.0 - float(np.dot(facing, axis)) ** 2))
    max_roll = math.acos(min(1.0, math.cos(max_normal_tilt_rad) / max(cos_elev, 1e-6)))
    roll = rng.uniform(-max_roll, max_roll)
    side = np.cross(axis, flat_n)
    normal = math.cos(roll) * flat_n + math.sin(roll) * side
    return axis, normal


def generate_canopy(
    seed: int,
    crop: str = "avocado",
    centre_m: Sequence[float] = (0.6, 0.0, 0.5),
    facing: Sequence[float] = (-1.0, 0.0, 0.0),
    *,
    width_m: float = 0.6,
    height_m: float = 0.5,
    depth_m: float = 0.12,
    leaf_coverage: float = 2.5,
    twigs_per_branch: int = 3,
    max_normal_tilt_rad: float = MAX_NORMAL_TILT_RAD,
) -> Canopy:
    """A reproducible canopy patch. `leaf_coverage` is the summed blade area over the
    patch's face area (2.5: most of the face is covered, leaves overlap in layers)."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InvalidSeedError(seed)
    spec = _crop_spec(crop)
    centre = _vector("centre_m", centre_m)
    f = _vector("facing", facing, unit=True)
    width_m = _positive("width_m", width_m)
    height_m = _positive("height_m", height_m)
    depth_m = _positive("depth_m", depth_m)
    leaf_coverage = _positive("leaf_coverage", leaf_coverage)
    if not 0.0 <= max_normal_tilt_rad <= math.pi / 2:
        raise InvalidParameterError("max_normal_tilt_rad", max_normal_tilt_rad, "0..pi/2")
    rng = np.random.default_rng([int(seed), sorted(CROPS).index(spec.name)])

    up = np.array([0.0, 0.0, 1.0]) - f[2] * f
    if np.linalg.norm(up) < 1e-6:
        up = np.array([1.0, 0.0, 0.0]) - f[0] * f
    up = _unit(up)
    lat = np.cross(up, f)

    def at(l_m: float, u_m: float, d_m: float) -> np.ndarray:
        return centre + l_m * lat + u_m * up + d_m * f

    branches: list[Branch] = []

    def add_branch(start: np.ndarray, end: np.ndarray, radius: float, parent: int | None) -> int:
        bid = len(branches)
        branches.append(Branch(bid, _frozen(start), _frozen(end), float(radius), parent))
        return bid

    half_w, half_h, half_d = width_m / 2, height_m / 2, depth_m / 2
    trunk_l = rng.uniform(-0.1, 0.1) * width_m
    trunk = add_branch(
        at(trunk_l, -half_h - 0.15, -half_d - 0.03),
        at(trunk_l + rng.uniform(-0.05, 0.05), half_h + 0.05, -half_d - 0.02),
        rng.uniform(0.010, 0.012),
        None,
    )
    n_primary = max(3, round(height_m / 0.09))
    side = rng.choice([-1.0, 1.0])
    heights = np.linspace(-half_h + 0.04, half_h - 0.04, n_primary)
    heights += rng.uniform(-0.02, 0.02, n_primary)
    weights: list[float] = [0.3]
    for h in heights:
        tb = branches[trunk]
        frac = (h - (-half_h - 0.15)) / (height_m + 0.2)
        start = tb.start_m + frac * (tb.end_m - tb.start_m)
        start_l = float(np.dot(start - centre, lat))
        end_l = float(np.clip(start_l + side * rng.uniform(0.3, 0.5) * width_m, -half_w, half_w))
        end = at(end_l, h + rng.uniform(0.0, 0.12), rng.uniform(-0.02, 0.03))
        pid = add_branch(start, end, rng.uniform(0.006, 0.009), trunk)
        weights.append(1.0)
        side = -side
        for t in np.sort(rng.uniform(0.2, 0.95, twigs_per_branch)):
            p0 = start + t * (end - start)
            outward = float(np.sign(np.dot(end - start, lat)))
            tip = p0 + (
                outward * rng.uniform(0.01, 0.08) * lat
                + rng.uniform(-0.06, 0.08) * up
                + (rng.uniform(0.0, half_d - 0.01) - np.dot(p0 - centre, f)) * f
            )
            add_branch(p0, tip, rng.uniform(0.004, 0.005), pid)
            weights.append(1.6)

    n_leaves = round(
        leaf_coverage
        * width_m
        * height_m
        / (spec.outline_fill * spec.length_mean_m * spec.width_mean_m)
    )
    wts = np.array(weights) * np.array([b.length_m for b in branches])
    wts /= wts.sum()
    leaves: list[Leaf] = []
    while len(leaves) < n_leaves:
        b = branches[int(rng.choice(len(branches), p=wts))]
        b_dir = _unit(b.end_m - b.start_m)
        t = rng.uniform(0.1, 1.0)
        on_axis = b.start_m + t * (b.end_m - b.start_m)
        axis, normal = _leaf_orientation(rng, f, b_dir, up, max_normal_tilt_rad)
        radial = axis - np.dot(axis, b_dir) * b_dir
        if np.linalg.norm(radial) < 0.3:
            continue
        radial = _unit(radial)
        p_dir = _unit(axis + 0.08 * rng.normal(size=3))
        length, width = _sample_size(rng, spec)
        leaves.append(
            build_leaf(
                len(leaves),
                spec,
                on_axis + b.radius_m * radial,
                p_dir,
                rng.uniform(*spec.petiole_length_range_m),
                axis,
                normal,
                length,
                width,
                bend_sag_ratio=rng.choice([-1.0, 1.0], p=[0.25, 0.75])
                * rng.uniform(0.0, MAX_BEND_SAG_RATIO),
                cup_edge_slope_rad=rng.uniform(-1.0, 1.0) * MAX_CUP_EDGE_SLOPE_RAD,
            )
        )
    return Canopy(
        seed=int(seed),
        crop=spec.name,
        centre_m=_frozen(centre),
        facing=_frozen(f),
        leaves=tuple(leaves),
        branches=tuple(branches),
    )
