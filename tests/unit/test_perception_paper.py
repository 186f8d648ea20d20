"""The paper's leaf detector on synthetic D435i depth frames with known leaves."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from leafbot.services.perception import paper
from leafbot.services.perception.cloud import depth_to_points, transform_points
from leafbot.services.perception.errors import (
    CloudTooLargeError,
    IntrinsicsMismatchError,
    InvalidInputError,
    ParamsError,
    PerceptionError,
)
from leafbot.services.perception.paper import PaperDetector, PaperParams, pca_box
from leafbot.services.perception.types import Detection, DetectionResult, Intrinsics, LeafDetector

D435I = Intrinsics(425.0, 425.0, 423.0, 240.0, 848, 480)
WALL_M = 1.5
STAGES = {"deproject", "outliers", "background", "downsample", "cluster", "boxes", "filter"}

# The leaf frame with no tilt: midrib up the image, normal towards the camera.
_BASE = np.column_stack([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class Leaf:
    """An elliptical leaf: centre, frame (columns midrib, across, normal), size, cupping."""

    centre_m: tuple[float, float, float]
    length_m: float
    width_m: float
    tilt_xy_deg: tuple[float, float] = (0.0, 0.0)
    spin_deg: float = 0.0
    sag_m: float = 0.0  # how far the edges rise towards the camera from the midrib

    @property
    def frame(self) -> np.ndarray:
        tilt = Rotation.from_euler("xy", self.tilt_xy_deg, degrees=True).as_matrix()
        spin = Rotation.from_euler("z", self.spin_deg, degrees=True).as_matrix()
        return tilt @ _BASE @ spin


LEAVES = (
    Leaf((-0.12, -0.02, 0.25), 0.091, 0.048, (12.0, -20.0), 25.0),
    Leaf((0.03, 0.0, 0.27), 0.120, 0.060, (-15.0, 10.0), -10.0, sag_m=0.004),
    Leaf((0.15, 0.03, 0.23), 0.070, 0.035, (5.0, 25.0), 40.0, sag_m=0.002),
)


def leaf_depth_m(leaf: Leaf, k: Intrinsics = D435I) -> np.ndarray:
    """Depth of `leaf` per pixel by ray casting (inf where the ray misses it)."""
    cols, rows = np.meshgrid(np.arange(k.width_px), np.arange(k.height_px))
    rays = np.stack(
        [(cols - k.cx_px) / k.fx_px, (rows - k.cy_px) / k.fy_px, np.ones(cols.shape)], axis=-1
    )
    centre = np.asarray(leaf.centre_m)
    a, b, n = leaf.frame.T
    denom = rays @ n
    curvature = leaf.sag_m / (leaf.width_m / 2) ** 2
    across = np.zeros(cols.shape)
    for _ in range(6):  # fixed point on the cupped surface c + u a + v b + k v^2 n
        t = (centre @ n + curvature * across**2) / denom
        offset = rays * t[..., None] - centre
        along, across = offset @ a, offset @ b
    inside = (along / (leaf.length_m / 2)) ** 2 + (across / (leaf.width_m / 2)) ** 2 <= 1.0
    on_surface = np.abs(offset @ n - curvature * across**2) < 1e-6  # the iteration converged
    return np.where(inside & on_surface & (t > 0), t, np.inf)


def render(
    leaves: tuple[Leaf, ...] = LEAVES, seed: int = 0, wall_m: float | None = WALL_M
) -> np.ndarray:
    """A D435i-like frame: leaves, a far wall, noise z^2 * 0.08 / (fx * 0.05), holes, an
    invalid band on the left and flying pixels at the leaf margins."""
    rng = np.random.default_rng(seed)
    depth = np.full((D435I.height_px, D435I.width_px), np.inf if wall_m is None else wall_m)
    for leaf in leaves:
        depth = np.minimum(depth, leaf_depth_m(leaf))
    leafy = depth < 1.0
    margin = leafy & ~(
        np.roll(leafy, 1, 0) & np.roll(leafy, -1, 0) & np.roll(leafy, 1, 1) & np.roll(leafy, -1, 1)
    )
    depth = np.where(np.isfinite(depth), depth, 0.0)
    depth += rng.normal(0.0, 1.0, depth.shape) * depth**2 * 0.08 / (D435I.fx_px * 0.05)
    flying = margin & (rng.random(depth.shape) < 0.3)
    depth[flying] = rng.uniform(depth[flying], 1.0)
    depth[rng.random(depth.shape) < 0.01] = 0.0
    depth[:, :30] = 0.0
    return depth.astype(np.float32)


def match(detections: list[Detection], leaves: tuple[Leaf, ...] = LEAVES) -> list[Detection]:
    """The detection nearest each leaf's centre, in the order of `leaves`."""
    return [
        min(detections, key=lambda d: float(np.linalg.norm(d.position_m - leaf.centre_m)))
        for leaf in leaves
    ]


def angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(u, v), -1.0, 1.0))))


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    return render()


@pytest.fixture(scope="module")
def result(frame: np.ndarray) -> DetectionResult:
    return PaperDetector().detect(frame, D435I)


def test_finds_each_leaf_once(result: DetectionResult) -> None:
    assert len(result.detections) == len(LEAVES)
    assert len({id(d) for d in match(result.detections)}) == len(LEAVES)


def test_positions_within_10_mm(result: DetectionResult) -> None:
    for leaf, detection in zip(LEAVES, match(result.detections), strict=True):
        error_m = np.linalg.norm(detection.position_m - leaf.centre_m)
        assert error_m < 0.010, (leaf, detection.position_m)


def test_normals_and_midribs_within_10_deg(result: DetectionResult) -> None:
    for leaf, detection in zip(LEAVES, match(result.detections), strict=True):
        assert angle_deg(detection.normal, leaf.frame[:, 2]) < 10.0
        # The test leaves' midribs point up the image, as the detector's sign rule does.
        assert angle_deg(detection.midrib, leaf.frame[:, 0]) < 10.0


def test_sizes_within_20_percent(result: DetectionResult) -> None:
    for leaf, detection in zip(LEAVES, match(result.detections), strict=True):
        length_m, width_m, thickness_m = detection.size_m
        assert length_m == pytest.approx(leaf.length_m, rel=0.2)
        assert width_m == pytest.approx(leaf.width_m, rel=0.2)
        assert thickness_m < 0.5 * width_m
        assert 0.0 <= detection.score <= 1.0


def test_frames_are_right_handed_with_z_towards_the_camera(result: DetectionResult) -> None:
    for detection in result.detections:
        r = detection.rotation
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-9)
        assert np.linalg.det(r) == pytest.approx(1.0)
        np.testing.assert_allclose(np.cross(r[:, 2], r[:, 0]), r[:, 1], atol=1e-9)
        assert np.dot(detection.normal, -detection.position_m) > 0
        assert np.dot(detection.midrib, [0.0, -1.0, 0.0]) >= 0
        assert detection.stem_m is None


def test_pixel_indices_cover_the_leaf(frame: np.ndarray, result: DetectionResult) -> None:
    for leaf, detection in zip(LEAVES, match(result.detections), strict=True):
        truth = np.flatnonzero(np.isfinite(leaf_depth_m(leaf)))
        assert detection.pixel_indices is not None
        found = np.intersect1d(detection.pixel_indices, truth)
        assert len(found) > 0.8 * np.count_nonzero(frame.reshape(-1)[truth] > 0)
        assert len(found) > 0.95 * len(detection.pixel_indices)


def test_result_bookkeeping(frame: np.ndarray, result: DetectionResult) -> None:
    assert set(result.timing_ms) == STAGES | {"total"}
    assert all(t >= 0 for t in result.timing_ms.values())
    assert result.timing_ms["total"] >= sum(result.timing_ms[s] for s in STAGES) * 0.99
    assert result.input_points == np.count_nonzero(frame > 0)
    assert result.dropped_points["invalid"] == frame.size - result.input_points
    assert result.dropped_points["background"] > 0.8 * frame.size
    assert result.clusters >= len(result.detections)
    assert sorted(result.rejected_clusters) == ["points", "ratio", "volume"]
    ranges_m = [np.linalg.norm(d.position_m) for d in result.detections]
    assert ranges_m == sorted(ranges_m)


def test_paper_order_agrees_with_crop_first(frame: np.ndarray, result: DetectionResult) -> None:
    paper_order = PaperDetector(PaperParams(crop_first=False)).detect(frame, D435I)
    assert len(paper_order.detections) == len(result.detections)
    for a, b in zip(match(paper_order.detections), match(result.detections), strict=True):
        assert np.linalg.norm(a.position_m - b.position_m) < 0.002


def test_unorganised_cloud_gives_the_same_leaves(frame: np.ndarray) -> None:
    points_m, _ = depth_to_points(frame, D435I)
    shuffled = np.random.default_rng(1).permutation(points_m)
    detections = PaperDetector().detect_points(shuffled).detections
    assert len(detections) == len(LEAVES)
    for leaf, detection in zip(LEAVES, match(detections), strict=True):
        assert np.linalg.norm(detection.position_m - leaf.centre_m) < 0.010


def test_detector_satisfies_the_protocol() -> None:
    assert isinstance(PaperDetector(), LeafDetector)
    assert PaperDetector().name == "paper"


@pytest.mark.parametrize("depth_m", [np.zeros((480, 848)), np.full((480, 848), np.nan)])
def test_blank_frames_give_no_detections(depth_m: np.ndarray) -> None:
    result = PaperDetector().detect(depth_m.astype(np.float32), D435I)
    assert result.detections == []
    assert result.input_points == 0
    assert set(result.timing_ms) == STAGES | {"total"}


def test_empty_and_all_nan_clouds_give_no_detections() -> None:
    detector = PaperDetector()
    assert detector.detect_points(np.empty((0, 3))).detections == []
    result = detector.detect_points(np.full((100, 3), np.nan))
    assert result.detections == []
    assert result.dropped_points["invalid"] == 100


def test_nans_and_infs_are_treated_as_holes(frame: np.ndarray) -> None:
    damaged = frame.copy()
    rng = np.random.default_rng(2)
    damaged[rng.random(frame.shape) < 0.02] = np.nan
    damaged[rng.random(frame.shape) < 0.02] = np.inf
    damaged[rng.random(frame.shape) < 0.02] = -1.0
    result = PaperDetector().detect(damaged, D435I)
    assert len(result.detections) == len(LEAVES)


def test_background_only_gives_no_detections() -> None:
    assert PaperDetector().detect(render(leaves=()), D435I).detections == []


def test_exactly_coplanar_leaf_still_gets_a_pose(monkeypatch: pytest.MonkeyPatch) -> None:
    """Qhull cannot hull a coplanar cluster; the PCA box takes over (no noise here)."""
    fallbacks: list[int] = []

    def counting_pca_box(points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        fallbacks.append(len(points_m))
        return pca_box(points_m)

    monkeypatch.setattr(paper, "pca_box", counting_pca_box)
    leaf = Leaf((0.0, 0.0, 0.25), 0.09, 0.045, (20.0, 0.0), 0.0)
    depth = np.where(np.isfinite(d := leaf_depth_m(leaf)), d, 0.0).astype(np.float64)
    points_m, _ = depth_to_points(depth, D435I)
    # Project onto the leaf plane exactly, so no voxel average leaves it.
    n = leaf.frame[:, 2]
    points_m -= np.outer((points_m - leaf.centre_m) @ n, n)
    result = PaperDetector().detect_points(points_m)
    assert len(fallbacks) == 1
    assert len(result.detections) == 1
    detection = result.detections[0]
    assert angle_deg(detection.normal, n) < 1.0
    assert detection.size_m[2] < 1e-6
    assert np.linalg.norm(detection.position_m - leaf.centre_m) < 0.003


def test_quantised_depth_still_finds_the_leaves() -> None:
    """The D435i's default depth unit is 1 mm, coarser than its noise at 0.25 m."""
    depth = np.round(render(seed=3) * 1000.0) / 1000.0
    detections = PaperDetector().detect(depth.astype(np.float32), D435I).detections
    assert len(detections) == len(LEAVES)
    for leaf, detection in zip(LEAVES, match(detections), strict=True):
        assert angle_deg(detection.normal, leaf.frame[:, 2]) < 10.0


def test_degenerate_clusters_are_filtered_not_fatal() -> None:
    rng = np.random.default_rng(4)
    line = np.column_stack([np.linspace(-0.05, 0.05, 300), np.zeros(300), np.full(300, 0.25)])
    blob = rng.normal([0.0, 0.05, 0.3], 0.0005, (30, 3))
    twins = np.repeat([[0.1, 0.0, 0.3]], 50, axis=0)
    cloud_m = np.vstack([line, blob, twins])
    assert PaperDetector().detect_points(cloud_m).detections == []
    # Loose clustering makes the line a cluster: Qhull fails on it, the PCA box is a
    # segment (width 0), and the leaf-ratio filter drops it.
    loose = PaperParams(min_points=2, min_cluster_points=3)
    result = PaperDetector(loose).detect_points(cloud_m)
    assert result.detections == []
    assert result.rejected_clusters["ratio"] >= 1


@pytest.mark.parametrize("shape", [(480, 640), (848, 480), (480, 848, 1), (480 * 848,)], ids=str)
def test_mismatched_intrinsics_raise(shape: tuple[int, ...]) -> None:
    with pytest.raises(IntrinsicsMismatchError) as info:
        PaperDetector().detect(np.ones(shape, dtype=np.float32), D435I)
    assert isinstance(info.value, PerceptionError)
    assert "848" in str(info.value)


@pytest.mark.parametrize(
    "intrinsics",
    [(0.0, 425.0, 423.0, 240.0, 848, 480), (425.0, 425.0, 423.0, 240.0), (425.0,) * 6],
    ids=["zero-focal", "short", "fractional-size"],
)
def test_bad_intrinsics_raise(intrinsics: tuple[float, ...]) -> None:
    with pytest.raises(InvalidInputError):
        PaperDetector().detect(np.ones((480, 848), dtype=np.float32), intrinsics)


def test_bad_clouds_raise() -> None:
    with pytest.raises(InvalidInputError):
        PaperDetector().detect_points(np.ones((10, 2)))
    with pytest.raises(InvalidInputError):
        PaperDetector().detect(np.ones((480, 848), dtype=np.uint16), D435I)


def test_oversized_clouds_are_refused_quickly() -> None:
    detector = PaperDetector(PaperParams(max_points=1_000))
    with pytest.raises(CloudTooLargeError) as info:
        detector.detect(np.full((480, 848), 0.3, dtype=np.float32), D435I)
    assert (info.value.points, info.value.max_points) == (480 * 848, 1_000)
    with pytest.raises(CloudTooLargeError):
        detector.detect_points(np.zeros((1_001, 3)))


def test_ten_million_points_are_refused_by_default() -> None:
    points_m = np.broadcast_to(np.array([0.0, 0.0, 0.3]), (10_000_000, 3))
    with pytest.raises(CloudTooLargeError):
        PaperDetector().detect_points(points_m)


def test_params_from_dict_round_trips_and_rejects_unknown_keys() -> None:
    params = PaperParams(eps_m=0.01, min_points=5)
    assert PaperParams.from_dict(params.to_dict()) == params
    assert PaperParams.from_dict({}) == PaperParams()
    with pytest.raises(ParamsError) as info:
        PaperParams.from_dict({"eps": 0.01, "voxel_m": 0.002})
    assert info.value.unknown == ("eps",)
    assert "eps_m" in str(info.value)


@pytest.mark.parametrize(
    "values",
    [
        {"voxel_m": 0.0},
        {"eps_m": -1.0},
        {"min_points": 2.5},
        {"crop_first": 1},
        {"min_leaf_ratio": 3.0, "max_leaf_ratio": 2.0},
        {"max_distance_m": float("nan")},
        {"nb_neighbors": True},
    ],
    ids=str,
)
def test_params_reject_bad_values(values: dict[str, object]) -> None:
    with pytest.raises(ParamsError):
        PaperParams.from_dict(values)


def test_pca_box_of_a_known_box() -> None:
    rng = np.random.default_rng(5)
    local = rng.uniform(-0.5, 0.5, (2000, 3)) * [0.1, 0.04, 0.002]
    rotation = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    centre, axes, extent = pca_box(local @ rotation.T + [0.1, 0.2, 0.3])
    np.testing.assert_allclose(centre, [0.1, 0.2, 0.3], atol=1e-3)
    np.testing.assert_allclose(extent, [0.1, 0.04, 0.002], rtol=0.1)
    assert abs(np.dot(axes[:, 0], rotation[:, 0])) > 0.999
    assert np.linalg.det(axes) == pytest.approx(1.0)


@settings(max_examples=50, deadline=None)
@given(
    row=st.integers(0, 479),
    col=st.integers(0, 847),
    z_m=st.floats(0.1, 10.0),
)
def test_depth_to_points_inverts_the_pinhole(row: int, col: int, z_m: float) -> None:
    depth = np.zeros((480, 848), dtype=np.float32)
    depth[row, col] = z_m
    points_m, pixels = depth_to_points(depth, D435I)
    assert pixels.tolist() == [row * 848 + col]
    x, y, z = points_m[0]
    assert z == pytest.approx(np.float32(z_m))
    assert D435I.fx_px * x / z + D435I.cx_px == pytest.approx(col, abs=1e-6)
    assert D435I.fy_px * y / z + D435I.cy_px == pytest.approx(row, abs=1e-6)


@settings(max_examples=50, deadline=None)
@given(
    quat=st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
        lambda q: np.linalg.norm(q) > 0.1
    ),
    position=st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3),
)
def test_transform_points_is_rigid_and_invertible(quat: list[float], position: list[float]) -> None:
    points_m = np.random.default_rng(6).normal(size=(20, 3))
    moved = transform_points(points_m, position, quat)
    np.testing.assert_allclose(
        np.linalg.norm(moved[1:] - moved[0], axis=1),
        np.linalg.norm(points_m[1:] - points_m[0], axis=1),
        atol=1e-9,
    )
    inverse = Rotation.from_quat(quat).inv()
    back = transform_points(moved - position, [0.0, 0.0, 0.0], inverse.as_quat())
    np.testing.assert_allclose(back, points_m, atol=1e-9)


def test_transform_points_rejects_a_zero_quaternion() -> None:
    with pytest.raises(InvalidInputError):
        transform_points(np.zeros((1, 3)), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0])
