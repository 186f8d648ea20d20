"""leafbot's default detector (leafseg) on simulated D435i frames and on bad input."""

from __future__ import annotations

import numpy as np
import pytest

from leafbot.bench.perception import make_scene
from leafbot.services.perception.errors import (
    CloudTooLargeError,
    IntrinsicsMismatchError,
    InvalidInputError,
    ParamsError,
)
from leafbot.services.perception.leafseg import LeafSegDetector, LeafSegParams, parse_params
from leafbot.services.perception.occlusion import hidden_outline
from leafbot.services.perception.scoring import Score, score_frame
from leafbot.services.perception.service import make_detector
from leafbot.services.perception.types import LeafDetector

K = (425.0, 425.0, 423.0, 240.0, 848, 480)


@pytest.fixture(scope="module")
def indoor():
    return make_scene(7, "indoor")


@pytest.fixture(scope="module")
def indoor_result(indoor):
    return LeafSegDetector().detect(indoor.depth_m, indoor.intrinsics)


def test_the_service_builds_it_by_name() -> None:
    detector = make_detector("default", {"min_score": 0.4})
    assert isinstance(detector, LeafSegDetector) and isinstance(detector, LeafDetector)
    assert detector.name == "default" and detector.params.min_score == 0.4


def test_finds_most_visible_leaves_of_a_dense_indoor_canopy(indoor, indoor_result) -> None:
    frame = score_frame(indoor_result.detections, indoor.leaves, leaf_id_image=indoor.leaf_id)
    summary = Score([frame]).summary()
    assert summary["recall"] >= 0.6, summary
    assert summary["precision"] >= 0.75, summary
    assert summary["normal_deg"] < 10.0, summary


def test_detections_are_well_formed(indoor, indoor_result) -> None:
    assert indoor_result.detections
    scores = [d.score for d in indoor_result.detections]
    assert scores == sorted(scores, reverse=True)
    for d in indoor_result.detections:
        r = d.rotation
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-6)
        assert np.dot(d.normal, -d.position_m) > 0
        assert 0.0 <= d.score <= 1.0 and d.points > 0
        assert d.stem_m is not None and np.linalg.norm(d.stem_m - d.position_m) < 0.2
        length, width, thickness = d.size_m
        assert length >= width >= 0 and thickness >= 0
        assert d.pixel_indices is not None and d.pixel_indices.max() < 848 * 480
    stages = {"prepare", "smooth", "normals", "edges", "label", "fit", "dedup", "total"}
    assert set(indoor_result.timing_ms) == stages


def test_same_defaults_work_far_away() -> None:
    scene = make_scene(7, "outdoor")
    result = LeafSegDetector().detect(scene.depth_m, scene.intrinsics)
    frame = score_frame(result.detections, scene.leaves, leaf_id_image=scene.leaf_id)
    summary = Score([frame]).summary()
    assert summary["recall"] >= 0.4 and summary["precision"] >= 0.7, summary


def test_the_ground_that_the_range_gate_cuts_is_not_taken_for_leaves() -> None:
    # Scene 1000 outdoors: the canopy at 1.2 m over ground that runs on past the range
    # gate; the strip of ground just in front of the gate broke into leaf-sized pieces.
    from leafbot.services.world.render import LABEL_BACKGROUND

    scene = make_scene(1000, "outdoor")
    labels = scene.leaf_id.reshape(-1)

    def on_background(params: dict) -> int:
        result = LeafSegDetector.from_dict(params).detect(scene.depth_m, scene.intrinsics)
        return sum(
            np.mean(labels[d.pixel_indices] == LABEL_BACKGROUND) > 0.5 for d in result.detections
        )

    assert on_background({"max_gated_ring": 1.0}) >= 5  # the cue off
    assert on_background({}) <= 1


def test_the_jump_threshold_counts_the_noise_at_most_one_footprint() -> None:
    params = LeafSegParams()
    # near: the noise (0.35 mm at 0.25 m) is under the footprint (0.6 mm), both count
    assert params.jump_m(0.00035, 0.0006) == pytest.approx(6 * 0.00035 + 3 * 0.0006)
    # far: 9.5 mm of noise at 1.3 m against a 3 mm footprint
    assert params.jump_m(0.0095, 0.003) == pytest.approx((6 + 3) * 0.003)
    sigma = np.array([0.00035, 0.0095], np.float32)
    pixel = np.array([0.0006, 0.003], np.float32)
    assert params.jump_m(sigma, pixel).dtype == np.float32


def test_far_frames_keep_the_steps_between_leaves() -> None:
    # 1.2 m: with the noise uncapped in the jump threshold (as before), the watershed grew
    # regions across the steps between leaves and the thickness prior dropped them
    scene = make_scene(1000, "outdoor")

    def recall(params: dict) -> float:
        result = LeafSegDetector.from_dict(params).detect(scene.depth_m, scene.intrinsics)
        frame = score_frame(result.detections, scene.leaves, leaf_id_image=scene.leaf_id)
        return Score([frame]).summary()["recall"]

    # (the duplicates' drop off: it finds more in both, 0.792 -> 0.847, and the cap's gain
    # is what this is about)
    off = {"dedup_angle_deg": 0.0}
    uncapped, capped = recall({"max_jump_sigma_px": 100.0, **off}), recall(off)
    # (0.722 -> 0.806; with the 12 mm window of before the far windows grew, 0.569 -> 0.708)
    assert capped >= uncapped + 0.06, (uncapped, capped)


def _window(params: LeafSegParams, z_m: float, d: int = 1) -> tuple[int, float]:
    """The smoothing window (px) over a flat frame at `z_m`, and its normals' noise (deg)."""
    import math

    from leafbot.services.perception.leafseg import _Frame
    from leafbot.services.perception.types import Intrinsics

    k = Intrinsics(*K)
    z = np.full((480 // d, 848 // d), z_m, np.float32)
    kd = Intrinsics(k.fx_px / d, k.fy_px / d, k.cx_px / d, k.cy_px / d, 848 // d, 480 // d)
    f = _Frame(k, z, z > 0, d=d, k=kd, z=z, valid=z > 0, z_ref=z_m)
    LeafSegDetector(params)._smooth(f)
    sigma = float(f.sigma(params, z_m))
    pixel = z_m / kd.fx_px
    return f.window, math.degrees(math.atan(3.5 * sigma / pixel / f.window**2))


def test_far_windows_grow_to_keep_the_normals_noise_under_the_limit() -> None:
    grown, capped = LeafSegParams(), LeafSegParams(max_normal_noise_deg=0.0)
    # 1.3 m: 12 mm is 3 pixels, whose normals are ~50 deg noisy
    n_capped, deg_capped = _window(capped, 1.3)
    n_grown, deg_grown = _window(grown, 1.3)
    assert n_capped == 3 and deg_capped > 40
    assert n_grown > n_capped and deg_grown <= grown.max_normal_noise_deg
    # indoors (decimated by 2) and at the robot's home range the 12 mm cap never binds
    for z_m, d in ((0.25, 2), (0.4, 1), (0.8, 1)):
        assert _window(grown, z_m, d) == _window(capped, z_m, d)
    # far frames lose leaves without it (tuning seed 26, 1.21 m: 39 -> 49 of 61 visible
    # leaves found)
    scene = make_scene(26, "outdoor")

    def found(params: LeafSegParams) -> int:
        result = LeafSegDetector(params).detect(scene.depth_m, scene.intrinsics)
        return score_frame(
            result.detections, scene.leaves, leaf_id_image=scene.leaf_id
        ).found_visible

    assert found(grown) >= found(capped) + 8


def test_far_fragments_merge_within_their_normals_noise() -> None:
    # Far away a fragment's normal is good to 10-15 deg: with the merge's angle grown by
    # the normals' standard errors the fragments of a blade join (tuning seeds 6, 12 and
    # 26, 1.1-1.2 m: duplicate detections 31 -> 15, visible leaves found 165 -> 163)
    def count(params: dict) -> tuple[int, int]:
        found = dup = 0
        for seed in (6, 12, 26):
            scene = make_scene(seed, "outdoor")
            result = LeafSegDetector.from_dict(params).detect(scene.depth_m, scene.intrinsics)
            frame = score_frame(result.detections, scene.leaves, leaf_id_image=scene.leaf_id)
            found += frame.found_visible
            labels = scene.leaf_id.reshape(-1)
            for i, d in enumerate(result.detections):
                ids, n = np.unique(labels[d.pixel_indices], return_counts=True)
                on_leaf = ids[np.argmax(n)] >= 0 and 2 * n.max() >= n.sum()
                dup += i not in frame.matches and bool(on_leaf)
        return found, dup

    found_se, dup_se = count({})
    found_flat, dup_flat = count({"merge_angle_se": 0.0})
    assert dup_se <= 0.6 * dup_flat, (dup_se, dup_flat)
    assert found_se >= found_flat - 4, (found_se, found_flat)
    with pytest.raises(ParamsError, match="merge_angle_max_deg"):
        LeafSegParams(merge_angle_deg=20.0, merge_angle_max_deg=18.0)


def test_unorganised_cloud_gives_leaves(indoor) -> None:
    from leafbot.services.perception.cloud import depth_to_points

    points, _ = depth_to_points(indoor.depth_m, indoor.intrinsics)
    shuffled = np.random.default_rng(0).permutation(points)
    result = LeafSegDetector().detect_points(shuffled)
    assert len(result.detections) >= 10
    for d in result.detections[:5]:
        assert d.pixel_indices is not None and d.pixel_indices.max() < len(points)


def test_unorganised_cloud_gives_blade_parts_as_rows_of_the_input() -> None:
    """The split regions' parts that are no leaf (but blade-like) come back as rows of the
    input cloud, as the detections' pixels do (scene 5 has four of them)."""
    from leafbot.services.perception.cloud import depth_to_points

    scene = make_scene(5, "indoor")
    points, _ = depth_to_points(scene.depth_m, scene.intrinsics)
    result = LeafSegDetector().detect_points(np.random.default_rng(0).permutation(points))
    assert result.blade_parts
    claimed = np.concatenate([d.pixel_indices for d in result.detections])
    regions = {d.region for d in result.detections}
    for region, rows in result.blade_parts:
        assert region in regions and rows.max() < len(points)
        assert not np.isin(rows, claimed).any()


def _off_stride() -> np.ndarray:
    """A sparse frame whose valid pixels all miss the every-7th-pixel sample the detector
    takes its depth percentiles from (a demo's perception crashed on such a frame)."""
    depth = np.zeros((480, 848), np.float32)
    flat = depth.reshape(-1)
    idx = np.arange(flat.size)
    rows, cols = np.divmod(idx, 848)
    flat[(idx % 7 == 3) & (rows >= 200) & (rows < 260) & (cols >= 300) & (cols < 500)] = 0.3
    return depth


@pytest.mark.parametrize(
    "depth",
    [
        np.zeros((480, 848), np.float32),
        np.full((480, 848), np.nan, np.float32),
        np.full((480, 848), np.inf, np.float32),
        np.full((480, 848), 0.4, np.float32),  # one flat wall filling the view
        _off_stride(),
    ],
    ids=["zeros", "nan", "inf", "flat", "off-stride"],
)
def test_degenerate_images_give_empty_or_valid_results(depth) -> None:
    result = LeafSegDetector().detect(depth, K)
    assert result.detections == [] or all(0 <= d.score <= 1 for d in result.detections)
    assert "total" in result.timing_ms


def test_single_flat_leaf_shaped_patch_is_found() -> None:
    depth = np.zeros((480, 848), np.float32)
    rr, cc = np.mgrid[0:480, 0:848]
    inside = ((rr - 240) / 55.0) ** 2 + ((cc - 420) / 100.0) ** 2 <= 1.0  # 24 x 47 px at 0.25 m
    depth[inside] = 0.25
    result = LeafSegDetector().detect(depth, K)
    assert len(result.detections) == 1
    d = result.detections[0]
    np.testing.assert_allclose(d.normal, [0, 0, -1], atol=0.02)
    assert d.size_m[0] == pytest.approx(0.118, rel=0.25)


def test_far_blades_are_not_taken_for_thick_ones_by_the_noise_of_their_fit() -> None:
    # 1.2-1.4 m: the depth noise along the rays tips the moments' normal, and a blade
    # seen along a tipped normal looks thick, unless the noise's covariance is taken off
    # (plane_denoise: 141 -> 154 found on these scenes, 22 of 196 detections false -> 26
    # of 238), and so does the union of two fragments that the merge tests (without the
    # noise taken off there too, 24 -> 34 false detections when this test was written); a
    # blade's residual variance less the noise is mostly the noise of that estimate, and
    # one standard error less (thickness_sure) keeps as many or more
    scenes = [make_scene(seed, "outdoor") for seed in (1001, 1002, 1005)]

    def counts(params: dict) -> tuple[int, float]:
        found = false = total = 0
        for scene in scenes:
            result = LeafSegDetector.from_dict(params).detect(scene.depth_m, scene.intrinsics)
            f = score_frame(result.detections, scene.leaves, leaf_id_image=scene.leaf_id)
            found += f.found_visible
            false += f.detections - f.correct_detections
            total += f.detections
        return found, false / max(total, 1)

    (found, false), (plain_found, plain_false) = counts({}), counts({"plane_denoise": False})
    assert found >= plain_found + 8 and false <= plain_false
    assert found >= counts({"thickness_sure": 0.0})[0]


def test_bad_inputs_raise_clear_errors() -> None:
    detector = LeafSegDetector()
    with pytest.raises(IntrinsicsMismatchError):
        detector.detect(np.zeros((480, 640), np.float32), K)
    with pytest.raises(InvalidInputError):
        detector.detect(np.zeros((480, 848), np.uint16), K)
    with pytest.raises(InvalidInputError):
        detector.detect(np.zeros((480, 848), np.float32), (0.0, 1.0, 2.0))
    with pytest.raises(InvalidInputError):
        detector.detect_points(np.zeros((5, 2)))
    assert detector.detect_points(np.zeros((0, 3))).detections == []
    nan_cloud = np.full((100, 3), np.nan)
    assert detector.detect_points(nan_cloud).detections == []
    # an exactly coplanar cloud (no thickness at all): a leaf-sized ellipse, 90 x 48 mm
    xy = np.random.default_rng(0).uniform(-1.0, 1.0, (60000, 2))
    xy = xy[np.sum(xy**2, axis=1) < 1.0] * [0.045, 0.024]
    flat = detector.detect_points(np.c_[xy, np.full(len(xy), 0.3)]).detections
    assert len(flat) == 1
    np.testing.assert_allclose(flat[0].position_m, [0.0, 0.0, 0.3], atol=0.003)
    np.testing.assert_allclose(flat[0].normal, [0.0, 0.0, -1.0], atol=0.01)
    assert flat[0].size_m[1] == pytest.approx(0.048, abs=0.01) and flat[0].size_m[2] == 0.0


def test_too_many_points_fail_fast() -> None:
    detector = LeafSegDetector(LeafSegParams(max_points=1000))
    with pytest.raises(CloudTooLargeError):
        detector.detect_points(np.zeros((1001, 3)))
    with pytest.raises(CloudTooLargeError):
        detector.detect(np.zeros((480, 848), np.float32), K)


def test_params_are_checked() -> None:
    with pytest.raises(ParamsError):
        LeafSegParams.from_dict({"no_such_key": 1})
    with pytest.raises(ParamsError):
        LeafSegParams(min_length_m=0.2, max_length_m=0.1)
    with pytest.raises(ParamsError):
        LeafSegParams(depth_edge_sigmas=-1.0)
    with pytest.raises(ParamsError):
        LeafSegParams(noise_factor=float("nan"))
    assert LeafSegParams.from_dict(LeafSegParams().to_dict()) == LeafSegParams()
    assert LeafSegParams.from_dict({"decimation": 1.0}).decimation == 1
    with pytest.raises(ParamsError):
        LeafSegParams(plane_split_interior=0.0)  # the interior needs a window
    off = LeafSegParams(plane_split_deg=0.0, plane_split_depth=0, plane_split_clean=0.0)
    assert off.plane_split_deg == 0.0  # each may be 0: off
    assert parse_params(["a=1", "b=x", "c=0.5"]) == {"a": 1, "b": "x", "c": 0.5}
    with pytest.raises(ParamsError):
        parse_params(["novalue"])


def _obovate_leaf_depth(tip_towards_camera: bool) -> tuple:
    """A flat obovate blade (90 x 48 mm, half-width ~ u^0.8 (1-u)^0.5) 0.25 m away, its
    midrib along the image's y axis and tilted 30 deg about the image's x axis; returns
    the depth image, the true midrib (stem to tip) and the true stem point."""
    angle = np.radians(30.0)
    tip_dir = np.array(
        [0.0, np.cos(angle), -np.sin(angle) if tip_towards_camera else np.sin(angle)]
    )
    centre = np.array([0.0, 0.0, 0.25])
    side = np.array([1.0, 0.0, 0.0])
    normal = np.cross(side, tip_dir)
    length, width = 0.09, 0.048
    u = np.linspace(0, 1, 2001)
    g = u**0.8 * (1 - u) ** 0.5
    centroid_u = float(np.sum(u * g) / np.sum(g))
    stem = centre - centroid_u * length * tip_dir
    rr, cc = np.mgrid[0:480, 0:848]
    rays = np.stack([(cc - K[2]) / K[0], (rr - K[3]) / K[1], np.ones_like(rr, float)], -1)
    t = (centre @ normal) / (rays @ normal)
    p = rays * t[..., None]
    along = (p - stem) @ tip_dir / length
    across = (p - stem) @ side
    a = np.clip(along, 0, 1)
    half = 0.5 * width * a**0.8 * (1 - a) ** 0.5 / g.max()
    inside = (along > 0) & (along < 1) & (np.abs(across) <= half)
    depth = np.where(inside, p[..., 2], 0.0).astype(np.float32)
    return np.round(depth * 1000) / 1000, tip_dir, stem


@pytest.mark.parametrize("towards", [True, False], ids=["tip-near", "tip-far"])
def test_stem_end_of_a_lone_obovate_blade(towards: bool) -> None:
    depth, tip_dir, stem = _obovate_leaf_depth(towards)
    result = LeafSegDetector().detect(depth, K)
    assert len(result.detections) == 1
    d = result.detections[0]
    assert 0.5 <= d.stem_confidence <= 1.0
    if towards:  # every cue agrees: the narrow end, farther away, with nothing beyond
        assert np.degrees(np.arccos(np.clip(d.midrib @ tip_dir, -1, 1))) < 10.0
        assert np.linalg.norm(d.stem_m - stem) < 0.01
        assert d.stem_confidence > 0.75
    else:  # the depth cue disagrees with the outline: the axis is right either way
        assert abs(d.midrib @ tip_dir) > np.cos(np.radians(10.0))
        assert d.stem_confidence < 0.75  # and the detector says it is less sure of the end


def test_stem_end_that_runs_into_its_branch() -> None:
    """The tip is held away from the camera, so the tilt says the wrong end; a petiole
    (3 mm wide, with dropouts) and a branch (10 mm wide) in the blade's plane beyond the
    true stem end give that end support, which outvotes the tilt."""
    depth, tip_dir, stem = _obovate_leaf_depth(False)
    side = np.array([1.0, 0.0, 0.0])
    normal = np.cross(side, tip_dir)
    rr, cc = np.mgrid[0:480, 0:848]
    rays = np.stack([(cc - K[2]) / K[0], (rr - K[3]) / K[1], np.ones_like(rr, float)], -1)
    p = rays * ((stem @ normal) / (rays @ normal))[..., None]
    along = (p - stem) @ tip_dir
    across = (p - stem) @ side
    petiole = (along > -0.025) & (along < 0.0) & (np.abs(across) < 0.0015)
    petiole &= np.random.default_rng(0).random(petiole.shape) < 0.5  # dropouts
    branch = (along > -0.035) & (along <= -0.025) & (np.abs(across) < 0.06)
    depth = np.where((depth == 0) & (petiole | branch), np.round(p[..., 2], 3), depth)
    result = LeafSegDetector().detect(depth.astype(np.float32), K)
    blade = min(result.detections, key=lambda d: np.linalg.norm(d.position_m[:2]))
    assert np.degrees(np.arccos(np.clip(blade.midrib @ tip_dir, -1, 1))) < 10.0
    assert np.linalg.norm(blade.stem_m - stem) < 0.015


def test_range_gate_drops_a_far_wall_behind_a_leaf() -> None:
    depth, _, _ = _obovate_leaf_depth(True)
    wall = np.full_like(depth, 1.2)
    wall[:, :200] = 0.0
    depth = np.where(depth > 0, depth, wall)
    result = LeafSegDetector().detect(depth, K)
    assert len(result.detections) == 1
    assert result.dropped_points["background"] > 0.5 * depth.size
    assert result.detections[0].position_m[2] < 0.3


def test_region_moments_match_numpy() -> None:
    from leafbot.services.perception.leafseg import _eigh, _moments

    rng = np.random.default_rng(3)
    labels = rng.integers(1, 4, 600)
    pts = rng.normal(size=(600, 3)) * [3.0, 1.0, 0.1]
    wts = rng.uniform(0.5, 2.0, 600)
    wsum, centre, cov = _moments(labels, pts, wts, 4)
    for i in (1, 2, 3):
        sel = labels == i
        np.testing.assert_allclose(wsum[i], wts[sel].sum())
        np.testing.assert_allclose(centre[i], np.average(pts[sel], axis=0, weights=wts[sel]))
        ref = np.cov(pts[sel].T, aweights=wts[sel], bias=True)
        np.testing.assert_allclose(cov[i], ref, atol=1e-12)
    vals, _ = _eigh(cov)
    assert np.all(np.diff(vals[1:], axis=1) >= 0)


def test_midrib_directions_of_an_indoor_canopy(indoor, indoor_result) -> None:
    frame = score_frame(indoor_result.detections, indoor.leaves, leaf_id_image=indoor.leaf_id)
    errors = np.array(frame.midrib_err_deg)
    assert np.median(errors) < 15.0
    assert np.mean(errors > 90.0) < 0.2  # reversed midribs (stem and tip swapped)


def test_fragments_of_a_blade_cut_by_a_twig_are_one_leaf() -> None:
    """A twig (4 mm wide, 50 mm in front; seen only where it crosses the blade) cuts the
    blade in two across its middle; the two coplanar fragments join into one leaf of the
    whole blade's length (each fragment alone would be about half as long)."""
    depth, _, stem = _obovate_leaf_depth(True)
    twig = (np.abs(np.arange(480) - 240) <= 4)[:, None] & (depth > 0)
    depth = np.where(twig, np.float32(0.2), depth).astype(np.float32)
    result = LeafSegDetector().detect(depth, K)
    assert len(result.detections) == 1
    blade = result.detections[0]
    assert blade.size_m[0] == pytest.approx(0.09, rel=0.2)
    assert np.linalg.norm(blade.stem_m - stem) < 0.015


def test_two_overlapping_blades_a_little_apart_stay_two() -> None:
    """Two parallel blades, the rear one 8 mm behind and shifted sideways so that the
    front one hides part of it: nearly coplanar, but the front blade's margin lies in
    front of the rear one's plane, so they are not joined."""
    front, _, _ = _obovate_leaf_depth(True)
    rear = np.roll(np.where(front > 0, front + np.float32(0.008), 0.0), 70, axis=1)
    depth = np.where(front > 0, front, rear).astype(np.float32)
    result = LeafSegDetector().detect(depth, K)
    assert len(result.detections) == 2


def _two_touching_blades_depth(half_angle_deg: float, fill: bool = False) -> tuple:
    """Two flat obovate blades (90 x 48 mm) side by side 0.25 m away, their midribs along
    the image's y axis 44 mm apart, tilted -+`half_angle_deg` about them: a fold whose
    crease is rounded over ~6 mm (z = 0.25 + tan(angle) (sqrt(x^2 + c^2) - c)), so that
    neither a depth step nor a normal edge parts them (`fill`: the surface everywhere).
    Returns the depth image and the two blades' normals (towards the camera)."""
    rr, cc = np.mgrid[0:480, 0:848]
    rx, ry = (cc - K[2]) / K[0], (rr - K[3]) / K[1]
    slope, c = np.tan(np.radians(half_angle_deg)), 0.006
    z = np.full(rx.shape, 0.25)
    for _ in range(4):  # the ray's depth on the surface, by fixed-point steps
        x = rx * z
        z = 0.25 + slope * (np.sqrt(x * x + c * c) - c)
    x, y = rx * z, ry * z
    length, width = 0.09, 0.048
    u = np.linspace(0, 1, 2001)
    g = u**0.8 * (1 - u) ** 0.5
    along = np.clip((y + 0.58 * length) / length, 0, 1)
    half = 0.5 * width * along**0.8 * (1 - along) ** 0.5 / g.max()
    inside = (along > 0) & (along < 1) & (np.abs(np.abs(x) - 0.022) <= half)
    if fill:  # the folded surface everywhere (no outline)
        inside = np.ones_like(inside)
    depth = np.where(inside, np.round(z * 1000) / 1000, 0.0).astype(np.float32)
    t = np.radians(half_angle_deg)
    return depth, [np.array([-np.sin(t), 0, -np.cos(t)]), np.array([np.sin(t), 0, -np.cos(t)])]


def test_two_touching_blades_at_an_angle_are_split() -> None:
    """Blades 30 deg apart, joined without an edge: one region, whose interior normals
    fall in two groups; the split gives each blade its own plane and size."""
    depth, normals = _two_touching_blades_depth(15.0)
    merged = LeafSegDetector.from_dict({"plane_split_deg": 0.0}).detect(depth, K)
    assert len(merged.detections) == 1  # without the split: one wide "leaf"
    assert merged.detections[0].size_m[1] > 0.08
    assert merged.detections[0].region == 0
    result = LeafSegDetector().detect(depth, K)
    assert len(result.detections) == 2
    for d in result.detections:
        angles = [np.degrees(np.arccos(np.clip(d.normal @ n, -1, 1))) for n in normals]
        assert min(angles) < 5.0 and max(angles) > 25.0, angles
        assert d.size_m[1] == pytest.approx(0.048, rel=0.25)
    # the parts of one region, and perception counts their seam as hidden outline
    a, b = result.detections
    assert a.region == b.region != 0
    hidden = hidden_outline(depth, [a.pixel_indices, b.pixel_indices], regions=[a.region] * 2)
    assert min(hidden) > 0.1, hidden


def test_a_split_part_that_may_be_wood_stays_an_obstacle() -> None:
    """The left blade of `_two_touching_blades_depth(15)` beside a 12 x 200 mm strip at
    the other angle (the shape of a flattened twig), joined without an edge. Split, the
    blade is found alone; the strip is no leaf, and it is not handed back as blade
    either (`blade_parts`), so the arm's clearance check keeps it as an obstacle."""
    depth, _ = _two_touching_blades_depth(15.0)
    rr, cc = np.mgrid[0:480, 0:848]
    x = (cc - K[2]) / K[0] * depth.astype(float)
    # the right blade's pixels give way to the strip, on the same folded surface
    right = (x > 0.002) & (depth > 0)
    full, _ = _two_touching_blades_depth(15.0, fill=True)
    zf = full.astype(float)
    xf, yf = (cc - K[2]) / K[0] * zf, (rr - K[3]) / K[1] * zf
    strip = (zf > 0) & (xf >= 0) & (xf <= 0.012) & (np.abs(yf) <= 0.1)
    depth = np.where(right, 0.0, depth)
    depth = np.where(strip, full, depth).astype(np.float32)
    merged = LeafSegDetector.from_dict({"plane_split_deg": 0.0}).detect(depth, K)
    assert len(merged.detections) == 1 and merged.detections[0].size_m[0] > 0.15
    result = LeafSegDetector().detect(depth, K)
    assert len(result.detections) == 1
    blade = result.detections[0]
    assert blade.region != 0 and blade.size_m[0] < 0.12
    assert result.blade_parts == []


@pytest.mark.parametrize("shape", ["cup 25 deg", "cup -25 deg", "bend 0.08"])
def test_a_curved_blade_is_not_split(shape: str) -> None:
    """A blade's normals turn smoothly: cupped across (its margins turned 25 deg, the
    world's most) or bent along its midrib (sag 8 % of its length), it stays one leaf."""
    if shape.startswith("bend"):
        depth, _, _ = _bent_blade_depth(0.08)
    else:
        depth, _, _ = _bent_blade_depth(0.0, edge_slope_deg=float(shape.split()[1]))
    assert len(LeafSegDetector().detect(depth, K).detections) == 1


@pytest.mark.parametrize(("tilt_deg", "cup_deg"), [(66.0, 15.0), (70.0, 25.0), (70.0, -25.0)])
def test_a_cupped_blade_seen_obliquely_across_is_found(tilt_deg: float, cup_deg: float) -> None:
    """Seen at 66-70 deg across its width, a cupped blade bends several times more per
    pixel than face on: the depth edges' allowance for a blade's curvature follows the
    tilt (edge_tilt_max_deg), and without it the blade is all edges."""
    depth, _, _ = _bent_blade_depth(
        0.04, edge_slope_deg=cup_deg, tilt_deg=tilt_deg, tilt_across=True
    )
    n_blade = int(np.count_nonzero(depth))

    def biggest(params: dict) -> float:
        found = LeafSegDetector.from_dict(params).detect(depth, K).detections
        return max((len(d.pixel_indices) for d in found), default=0) / n_blade

    assert biggest({}) >= 0.85
    assert biggest({"edge_tilt_max_deg": 0.0}) == 0.0


def test_what_the_watershed_reaches_across_a_gap_is_no_part_of_the_blade_it_came_from() -> None:
    """A flat blade and, 65-85 mm to its side across invalid pixels, a cupped one seen 70
    deg across its width, all edge band without the tilt allowance. The flat blade's label
    floods across the gap (an invalid area is a plateau to the watershed) onto the other
    blade's band, whose own steps are small: that was part of the flat blade's region
    (its width 63-74 mm, not 46), and is now a region of its own, which is a leaf."""
    flat, _, _ = _obovate_leaf_depth(True)
    cupped, _, _ = _bent_blade_depth(0.04, edge_slope_deg=25.0, tilt_deg=70.0, tilt_across=True)
    n_cupped = int(np.count_nonzero(cupped))
    for shift in (150, 170):
        a, b = np.roll(flat, -shift, axis=1), np.roll(cupped, shift // 2, axis=1)
        depth = np.where(a > 0, a, b).astype(np.float32)
        for stray_regions in (True, False):
            params = {"edge_tilt_max_deg": 0.0, "stray_regions": stray_regions}
            found = LeafSegDetector.from_dict(params).detect(depth, K).detections
            cols = [np.median(d.pixel_indices % 848) for d in found]
            left = [d for d, c in zip(found, cols, strict=True) if c < 424]
            right = [d for d, c in zip(found, cols, strict=True) if c >= 424]
            assert len(left) == 1
            assert left[0].size_m[1] == pytest.approx(0.048, rel=0.1)
            if stray_regions:
                assert len(right) == 1 and len(right[0].pixel_indices) >= 0.8 * n_cupped
            else:
                assert right == []


def _far_blade_depth(z_m: float, tilt_deg: float, rng: np.random.Generator) -> tuple:
    """An elliptic blade (90 x 48 mm) z_m away, its normal `tilt_deg` off the line of
    sight about its midrib, with the bench's outdoor noise (1.5 x the D435i's) and the
    1 mm depth unit. Returns the depth image and the true normal (towards the camera)."""
    a = np.radians(tilt_deg)
    normal = np.array([np.sin(a), 0.0, -np.cos(a)])
    side = np.array([np.cos(a), 0.0, np.sin(a)])
    centre = np.array([0.0, 0.0, z_m])
    rr, cc = np.mgrid[0:480, 0:848]
    rays = np.stack([(cc - K[2]) / K[0], (rr - K[3]) / K[1], np.ones_like(rr, float)], -1)
    p = rays * ((centre @ normal) / (rays @ normal))[..., None]
    along, across = (p - centre)[..., 1], (p - centre) @ side
    inside = (along / 0.045) ** 2 + (across / 0.024) ** 2 <= 1.0
    z = p[..., 2]
    z = z + rng.normal(size=z.shape) * 1.5 * z**2 * 0.08 / (K[0] * 0.05)
    return np.where(inside, np.round(z * 1000) / 1000, 0.0).astype(np.float32), normal


@pytest.mark.parametrize("tilt_deg", [30.0, 50.0])
def test_far_blades_normals_are_not_tipped_by_the_noise_along_the_rays(tilt_deg: float) -> None:
    """1.3 m away the depth noise (9 mm) is a blade's width: the moments' smallest axis
    tips towards the rays unless the noise's own covariance is taken off them. (The blade,
    10-14 px wide, is narrower than the window grown for far frames, 9 px: it is found
    only because a shift of the edge tests that lands off it is not taken for an edge.)"""

    def mean_error_deg(params: dict) -> float:
        errors = []
        for seed in range(6):
            depth, normal = _far_blade_depth(1.3, tilt_deg, np.random.default_rng(seed))
            found = LeafSegDetector.from_dict(params).detect(depth, K).detections
            assert found, f"no blade found (seed {seed}, {params})"
            blade = max(found, key=lambda d: d.points)
            errors.append(np.degrees(np.arccos(min(1.0, abs(float(blade.normal @ normal))))))
        return float(np.mean(errors))

    with_noise_off = mean_error_deg({})
    assert with_noise_off < 8.0
    assert with_noise_off < 0.6 * mean_error_deg({"plane_denoise": False})


def test_a_branch_is_not_a_leaf() -> None:
    """A straight branch (radius 8 mm, 120 mm of it in view) 0.3 m away: a cylinder,
    flat along and bent across, is no blade."""
    rr, cc = np.mgrid[0:480, 0:848]
    x = (cc - K[2]) / K[0]
    y = (rr - K[3]) / K[1]
    radius, axis_z = 0.008, 0.3
    # Rays hitting the cylinder y^2 + (z - axis_z)^2 = r^2 (axis along x), front side.
    a = y**2 + 1.0
    disc = axis_z**2 - a * (axis_z**2 - radius**2)
    z = np.where(disc > 0, (axis_z - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    z = np.where(np.abs(x * z) < 0.06, z, 0.0)
    depth = (np.round(z * 1000) / 1000).astype(np.float32)
    result = LeafSegDetector().detect(depth, K)
    assert result.detections == []


def _bent_blade_depth(
    sag: float,
    cut_slope: float | None = None,
    edge_slope_deg: float = 0.0,
    tilt_deg: float = 30.0,
    tilt_across: bool = False,
) -> tuple:
    """The blade of `_obovate_leaf_depth(True)`, bent along its midrib: the midrib
    sags by `sag` x length at its middle (h = 4 sag length u (1 - u) along the normal,
    the middle farther from the camera), optionally cut off beyond the line across =
    12 mm - cut_slope x (along - length / 2) (an occluder's oblique edge), and cupped
    across (h += c y^2, the margins' slope `edge_slope_deg`; > 0: towards the camera's
    side of the normal). The blade's normal is `tilt_deg` off the line of sight, turned
    about the blade's width (its tip away from the camera) or, `tilt_across`, about its
    midrib. Returns the depth image, the true midrib (stem to tip) and the true stem
    point."""
    angle = np.radians(tilt_deg)
    if tilt_across:
        tip_dir = np.array([0.0, 1.0, 0.0])
        side = np.array([np.cos(angle), 0.0, -np.sin(angle)])
    else:
        tip_dir = np.array([0.0, np.cos(angle), -np.sin(angle)])
        side = np.array([1.0, 0.0, 0.0])
    normal = np.cross(side, tip_dir)
    length, width = 0.09, 0.048
    u = np.linspace(0, 1, 2001)
    g = u**0.8 * (1 - u) ** 0.5
    centre = np.array([0.0, 0.0, 0.25])
    stem = centre - float(np.sum(u * g) / np.sum(g)) * length * tip_dir
    rr, cc = np.mgrid[0:480, 0:848]
    rays = np.stack([(cc - K[2]) / K[0], (rr - K[3]) / K[1], np.ones_like(rr, float)], -1)
    p = rays * ((centre @ normal) / (rays @ normal))[..., None]
    along = (p - stem) @ tip_dir
    across = (p - stem) @ side
    a = np.clip(along / length, 0, 1)
    half = 0.5 * width * a**0.8 * (1 - a) ** 0.5 / g.max()
    inside = (along > 0) & (along < length) & (np.abs(across) <= half)
    if cut_slope is not None:
        inside &= across < 0.012 - cut_slope * (along - 0.5 * length)
    # the offset along the normal, as depth along each pixel's ray (small offsets)
    h = sag * length * 4.0 * a * (1.0 - a) + np.tan(np.radians(edge_slope_deg)) / width * across**2
    z = p[..., 2] + h * normal[2] / (rays @ normal)
    depth = np.where(inside, np.round(z * 1000) / 1000, 0.0).astype(np.float32)
    return depth, tip_dir, stem


def test_midrib_follows_the_blade_curvature_where_an_occluder_cuts_it_obliquely() -> None:
    """An oblique cut tilts the outline's long axis off the midrib; the blade's bend
    along its midrib does not tilt with it."""
    depth, tip_dir, _ = _bent_blade_depth(0.04, cut_slope=0.4)

    def midrib_error(params: LeafSegParams) -> float:
        (d,) = LeafSegDetector(params).detect(depth, K).detections
        return float(np.degrees(np.arccos(np.clip(abs(d.midrib @ tip_dir), -1, 1))))

    assert midrib_error(LeafSegParams()) > 8.0  # the default: the outline's axis
    assert midrib_error(LeafSegParams(curvature_axis_z=5.0)) < 3.0


def test_curvature_turn_finds_the_bend_direction() -> None:
    from leafbot.services.perception.leafseg import _cross_curvature, _curvature_turn

    x, y = (a.ravel() for a in np.mgrid[-0.04:0.04:41j, -0.02:0.02:21j])
    labels = np.ones(len(x), np.int64)
    wn = np.full(len(x), 1.0 / len(x))
    mx, my = np.array([0.0, np.mean(x * x)]), np.array([0.0, np.mean(y * y)])
    for deg in (-30.0, 0.0, 20.0):
        t = np.radians(deg)
        xr, yr = np.cos(t) * x + np.sin(t) * y, -np.sin(t) * x + np.cos(t) * y
        h = 4.0 * xr**2 + 12.0 * yr**2  # bent along, cupped across (1/m)
        h -= h.mean()
        _, _, system, _ = _cross_curvature(labels, x, y, h, wn, mx, my, with_twist=True)
        turn, z = _curvature_turn(*system, np.array([0.0, 1e-10]))
        assert np.degrees(turn[1]) == pytest.approx(deg, abs=0.5)
        assert z[1] > 50.0  # far above its noise


def test_stem_point_lies_on_the_bent_blade() -> None:
    """The plane through a bent blade's centroid passes ~3 mm off its base; the stem
    point carried on along the blade's own surface lies on it."""
    depth, _, stem = _bent_blade_depth(0.05)
    for params, lo, hi in ((LeafSegParams(stem_surface_max=0.0), 2.0, 6.0),  # on the plane
                           (LeafSegParams(), 0.0, 1.0)):  # the default  # fmt: skip
        (d,) = LeafSegDetector(params).detect(depth, K).detections
        assert lo <= abs((d.stem_m - stem) @ d.normal) * 1e3 <= hi


def test_window_extremes_match_scipy_rank_filters() -> None:
    from scipy import ndimage

    from leafbot.services.perception.leafseg import _window_extreme

    rng = np.random.default_rng(3)
    lab = rng.integers(0, 40, (37, 53)).astype(np.int32)
    for r in (1, 2, 5):
        size = 2 * r + 1
        np.testing.assert_array_equal(
            _window_extreme(lab, r, np.maximum), ndimage.maximum_filter(lab, size=size)
        )
        np.testing.assert_array_equal(
            _window_extreme(lab, r, np.minimum),
            ndimage.minimum_filter(lab, size=size, mode="constant", cval=99),
        )
    # on every other row and column only: the full windows' [::2, ::2], odd and even
    # sides, radii past the image's side
    for shape in ((37, 53), (36, 52), (1, 9), (9, 1), (3, 4)):
        lab = rng.integers(0, 40, shape).astype(np.uint16)
        for r in (1, 2, 3, 6):
            for op in (np.maximum, np.minimum):
                np.testing.assert_array_equal(
                    _window_extreme(lab, r, op, grid=True), _window_extreme(lab, r, op)[::2, ::2]
                )


def test_batched_detections_check_every_row() -> None:
    from leafbot.services.perception.errors import InvalidInputError
    from leafbot.services.perception.types import Detection

    rows = dict(
        position_m=np.array([[0.0, 0.0, 0.3], [0.1, 0.0, 0.3]]),
        quat_xyzw=np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]]),
        size_m=np.array([[0.09, 0.05, 0.002], [0.08, 0.04, 0.002]]),
        stem_m=np.array([[-0.04, 0.0, 0.3], [0.06, 0.0, 0.3]]),
        points=np.array([400, 300]),
        score=np.array([0.9, 0.8]),
        stem_confidence=np.array([0.95, 0.6]),
        pixel_indices=[np.array([1, 2, 3]), np.array([7, 8])],
    )
    a, b = Detection.checked_batch(**rows)
    assert a.size_m == (0.09, 0.05, 0.002) and b.points == 300 and b.stem_confidence == 0.6
    assert not a.position_m.flags.writeable and not b.pixel_indices.flags.writeable
    rows["position_m"][0, 0] = 5.0  # the detections hold their own copies
    assert a.position_m[0] == 0.0
    rows["quat_xyzw"][1] = [0.0, 0.0, 0.0, 2.0]  # a bad row raises as one detection would
    with pytest.raises(InvalidInputError, match="unit quaternion"):
        Detection.checked_batch(**rows)


def test_the_bench_has_the_robots_own_range_and_the_default_finds_leaves_there() -> None:
    from leafbot.bench.perception import DEFAULT_RANGES, RANGES_M

    assert DEFAULT_RANGES == ("indoor", "outdoor")  # the two, unless asked for more
    scene = make_scene(1003, "home")
    lo, hi = RANGES_M["home"]
    assert lo <= scene.distance_m <= hi
    result = LeafSegDetector().detect(scene.depth_m, scene.intrinsics)
    score = Score()
    score.add(score_frame(result.detections, scene.leaves, leaf_id_image=scene.leaf_id))
    assert score.summary()["recall"] > 0.6


def test_the_outline_fit_finds_an_ellipse_from_the_part_of_its_outline_that_is_seen() -> None:
    from leafbot.services.perception.leafseg import _fit_outline

    cx, cy, turn, a, b, reach = 0.010, -0.004, 0.2, 0.045, 0.022, 0.002
    rot = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])

    def on(phi: np.ndarray, grow: float) -> np.ndarray:
        local = np.stack([(a + grow) * np.cos(phi), (b + grow) * np.sin(phi)])
        return (rot @ local).T + [cx, cy]

    # the blade is seen to end on two thirds of its outline; the rest lies under a
    # nearer surface, whose edge (a chord) bounds the seen pixels
    seen = np.radians(np.linspace(-120, 120, 80))
    outline = on(seen, reach)
    chord = np.linspace(on(seen[:1], 0.0)[0], on(seen[-1:], 0.0)[0], 30)
    inner = np.vstack([on(seen, -0.0005), chord])
    lab = np.r_[np.ones(len(outline), np.int64), np.ones(len(inner), np.int64)]
    xy = np.vstack([outline, inner])
    params, cost = _fit_outline(
        lab,
        xy[:, 0],
        xy[:, 1],
        np.r_[np.full(len(outline), reach), np.zeros(len(inner))],
        np.r_[np.zeros(len(outline), bool), np.ones(len(inner), bool)],
        np.array([0.04, 0.04]),
        np.array([0.02, 0.02]),
        prior=0.3,
        aspect=0.5,
    )
    # label 0 has no samples: no shift, no turn (only the priors move its axes)
    np.testing.assert_array_equal(params[0, :3], 0.0)
    assert np.hypot(params[1, 0] - cx, params[1, 1] - cy) < 0.002
    assert np.degrees(abs(params[1, 2] - turn)) < 3.0
    assert np.exp(params[1, 3]) == pytest.approx(a, abs=0.003)
    assert np.exp(params[1, 4]) == pytest.approx(b, abs=0.002)
    assert cost[1] < 0.05


def _half_hidden_blade() -> tuple:
    """`_obovate_leaf_depth(True)` in front of a wall 0.4 m away, its tip end (beyond 60 %
    of its length) under a board 0.2 m away that spans the image: returns the depth, the
    true centroid, midrib and length."""
    depth, tip_dir, stem = _obovate_leaf_depth(True)
    length = 0.09
    u = np.linspace(0, 1, 2001)
    g = u**0.8 * (1 - u) ** 0.5
    centre = stem + float(np.sum(u * g) / np.sum(g)) * length * tip_dir
    out = np.where(depth > 0, depth, 0.4).astype(np.float32)
    # the image row of the point 60 % along the midrib: everything below it is the board
    p = stem + 0.6 * length * tip_dir
    row = round(K[3] + K[1] * p[1] / p[2])
    out[row:, :] = 0.2
    return out, centre, tip_dir, length


def test_a_blade_half_hidden_by_a_nearer_surface_is_completed_beyond_it() -> None:
    """Only the seen part's moments: the centroid lies towards the seen end and the blade
    is short; the ellipse through the outline where the blade is seen to end carries the
    blade on under the board."""
    depth, centre, tip_dir, length = _half_hidden_blade()

    def leaf(params: LeafSegParams):
        dets = LeafSegDetector(params).detect(depth, K).detections
        return min(dets, key=lambda d: np.linalg.norm(d.position_m - centre))

    seen, completed = leaf(LeafSegParams(outline_prior=0.0)), leaf(LeafSegParams())
    err_seen = np.linalg.norm(seen.position_m - centre)
    err_completed = np.linalg.norm(completed.position_m - centre)
    assert err_seen > 0.006  # the seen part's centroid, some 10 mm towards the stem
    assert err_completed < 0.6 * err_seen
    assert abs(completed.size_m[0] - length) < abs(seen.size_m[0] - length)
    assert abs(completed.midrib @ tip_dir) > np.cos(np.radians(5.0))


def test_a_blade_seen_whole_keeps_its_own_centroid() -> None:
    depth, tip_dir, stem = _obovate_leaf_depth(True)
    depth = np.where(depth > 0, depth, 0.4).astype(np.float32)  # a wall behind it
    u = np.linspace(0, 1, 2001)
    g = u**0.8 * (1 - u) ** 0.5
    centre = stem + float(np.sum(u * g) / np.sum(g)) * 0.09 * tip_dir
    (d,) = [
        d
        for d in LeafSegDetector().detect(depth, K).detections
        if np.linalg.norm(d.position_m - centre) < 0.02
    ]
    assert np.linalg.norm(d.position_m - centre) < 0.002
    assert np.linalg.norm(d.stem_m - stem) < 0.006
    assert d.size_m[0] == pytest.approx(0.09, abs=0.008)
    assert d.size_m[1] == pytest.approx(0.048, abs=0.006)


def _wall_depth(z_m: float, rng: np.random.Generator) -> np.ndarray:
    """A flat wall facing the camera z_m away, filling the frame, with the bench's outdoor
    noise and the 1 mm depth unit."""
    sigma = 1.5 * z_m**2 * 0.08 / (K[0] * 0.05)
    z = z_m + rng.normal(size=(480, 848)) * sigma
    return (np.round(z * 1000) / 1000).astype(np.float32)


@pytest.mark.parametrize("z_m", [0.8, 1.2])
def test_a_wall_is_no_leaves(z_m: float) -> None:
    """A flat surface larger than any leaf was split into leaf-sized pieces, each a flat
    leaf-sized patch: a wall filling the frame gave about 68 (0.8 m) and 1000 (1.2 m)
    leaves."""
    rng = np.random.default_rng(3)
    wall = _wall_depth(z_m, rng)
    result = LeafSegDetector().detect(wall, K)
    assert len(result.detections) <= 3 and result.rejected_clusters["surface"] >= 1
    split = LeafSegDetector.from_dict({"surface_area_m2": 100.0}).detect(wall, K)
    assert len(split.detections) >= 50  # the rule off: the pieces pass as leaves
    # a blade 0.2 m in front of the wall is still found
    blade, normal = _far_blade_depth(z_m - 0.2, 30.0, rng)
    scene = np.where(blade > 0, blade, wall)
    found = LeafSegDetector().detect(scene, K).detections
    centre = np.array([0.0, 0.0, z_m - 0.2])
    near = [d for d in found if np.linalg.norm(d.position_m - centre) < 0.02]
    assert near and abs(float(near[0].normal @ normal)) > np.cos(np.radians(15))
    assert len(found) <= 4


def test_what_the_nonleaf_test_drops_is_far_more_often_no_leaf() -> None:
    """The learned test drops duplicate fragments, branch strips and regions of two
    surfaces, and with them detections of leaves that are mostly hidden: what it drops is
    far more often false than what it keeps, and it costs few of the leaves seen half or
    more (its weights come from seeds 0-59; these are 60-65)."""
    dropped_false = dropped = kept_false = kept_n = lost = 0
    for seed in range(60, 66):
        scene = make_scene(seed, "indoor")
        on = LeafSegDetector().detect(scene.depth_m, scene.intrinsics)
        off = LeafSegDetector.from_dict({"nonleaf_max_p": 1.0}).detect(
            scene.depth_m, scene.intrinsics
        )
        assert on.rejected_clusters["nonleaf"] > 0 and off.rejected_clusters["nonleaf"] == 0
        # (by their pixels: the positions of the others move a little, as the outline fit
        # no longer sees the dropped regions as neighbours)
        kept = {d.pixel_indices.tobytes() for d in on.detections}
        gone = [i for i, d in enumerate(off.detections) if d.pixel_indices.tobytes() not in kept]
        score = score_frame(off.detections, scene.leaves, leaf_id_image=scene.leaf_id)
        dropped += len(gone)
        dropped_false += sum(1 for i in gone if i not in score.matches)
        f_on = score_frame(on.detections, scene.leaves, leaf_id_image=scene.leaf_id)
        kept_n += f_on.detections
        kept_false += f_on.detections - f_on.correct_detections
        lost += score.found_visible - f_on.found_visible
    assert dropped >= 10
    assert dropped_false / dropped >= 3.0 * kept_false / kept_n, (
        dropped_false,
        dropped,
        kept_false,
        kept_n,
    )
    assert lost <= 3, lost


def test_the_nonleaf_chance_is_a_probability() -> None:
    with pytest.raises(ParamsError, match="nonleaf_max_p"):
        LeafSegParams(nonleaf_max_p=1.5)
    assert LeafSegParams(nonleaf_max_p=1.0).nonleaf_max_p == 1.0  # off


def test_the_curvature_fits_residual_from_its_sums_is_the_direct_one() -> None:
    from leafbot.services.perception.leafseg import _cross_curvature

    rng = np.random.default_rng(1)
    m, n = 5, 4000
    lab = rng.integers(0, m, n)
    x, y = rng.normal(0, 0.02, n), rng.normal(0, 0.01, n)
    wn = 1.0 / np.bincount(lab, minlength=m)[lab]
    h = 3.0 * x * x - 8.0 * y * y + rng.normal(0, 0.0005, n)  # a cupped blade, 0.5 mm noise
    h -= np.bincount(lab, wn * h, m)[lab]
    mx, my = np.bincount(lab, wn * x * x, m), np.bincount(lab, wn * y * y, m)
    k, _, _, res2 = _cross_curvature(lab, x, y, h, wn, mx, my, with_residual=True)
    np.testing.assert_allclose(k, -16.0, atol=1.5)  # 2 b (the estimate is noisy)
    qx, qy = x * x - mx[lab], y * y - my[lab]
    a = np.linalg.lstsq(np.c_[qx, qy][lab == 2], h[lab == 2], rcond=None)[0]
    direct = np.mean(np.square(h[lab == 2] - np.c_[qx, qy][lab == 2] @ a))
    assert res2[2] == pytest.approx(direct, rel=1e-6)
    assert np.sqrt(res2) == pytest.approx(np.full(m, 0.0005), rel=0.1)  # the noise


def test_a_canopy_of_small_leaves_is_not_taken_for_fragments(monkeypatch) -> None:
    """The nonleaf test weighs a region's area against the frame's leaves, not against
    one crop's: clementine leaves (smaller than the avocado's the weights were fitted on)
    keep their detections. With a fixed area the same test had cost clementine recall
    indoors 0.819 -> 0.783 (seeds 0-19)."""
    import leafbot.services.world.canopy as canopy

    generate = canopy.generate_canopy
    monkeypatch.setattr(
        canopy, "generate_canopy", lambda seed, *a, **k: generate(seed, "clementine", *a, **k)
    )
    found_on = found_off = 0
    for seed in range(60, 64):
        scene = make_scene(seed, "indoor")
        # (clementine leaves: a mean of 66 mm; the avocado's are 93 mm)
        assert np.mean([leaf.length_m for leaf in scene.leaves]) < 0.075
        on = LeafSegDetector().detect(scene.depth_m, scene.intrinsics)
        off = LeafSegDetector.from_dict({"nonleaf_max_p": 1.0}).detect(
            scene.depth_m, scene.intrinsics
        )
        found_on += score_frame(
            on.detections, scene.leaves, leaf_id_image=scene.leaf_id
        ).found_visible
        found_off += score_frame(
            off.detections, scene.leaves, leaf_id_image=scene.leaf_id
        ).found_visible
    assert found_off > 200 and found_on >= found_off - 4, (found_on, found_off)


def _flat_leaf(x_m: float, length_m: float, points: int, tilt_deg: float = 0.0):
    from scipy.spatial.transform import Rotation

    from leafbot.services.perception.types import Detection

    # midrib along x, normal towards the camera (-z), the blade tilted about its midrib
    frame = Rotation.from_euler("x", 180.0 + tilt_deg, degrees=True)
    return Detection(
        position_m=np.array([x_m, 0.0, 0.25]),
        quat_xyzw=frame.as_quat(),
        size_m=(length_m, 0.4 * length_m, 0.002),
        stem_m=None,
        points=points,
        score=0.9,
        pixel_indices=np.arange(points),
        region=0,
    )


def test_the_smaller_part_of_one_leaf_is_dropped_and_stays_blade() -> None:
    det = LeafSegDetector()
    big, part = _flat_leaf(0.0, 0.06, 400), _flat_leaf(0.045, 0.03, 90)
    kept, dropped = det._drop_duplicates([part, big])
    assert kept == [big] and dropped == [part]  # the one with more points stays
    # a neighbour whose union with it would be longer than a leaf, one at an angle, one
    # off its plane: all kept
    far = _flat_leaf(0.11, 0.06, 90)  # union 0.17 m
    turned = _flat_leaf(0.045, 0.03, 90, tilt_deg=25.0)
    lifted = _flat_leaf(0.045, 0.03, 90)
    object.__setattr__(lifted, "position_m", np.array([0.045, 0.0, 0.26]))  # 10 mm behind
    for other in (far, turned, lifted):
        kept, dropped = det._drop_duplicates([big, other])
        assert kept == [big, other] and dropped == []
    # and 0 turns it off
    off = LeafSegDetector(LeafSegParams(dedup_angle_deg=0.0))
    assert off._drop_duplicates([big, part]) == ([big, part], [])


def test_a_scene_with_duplicates_reports_them_and_keeps_their_pixels_as_blade() -> None:
    scene = make_scene(0, "indoor")  # a tuning scene: it drops 3
    on = LeafSegDetector().detect(scene.depth_m, scene.intrinsics)
    off = LeafSegDetector(LeafSegParams(dedup_angle_deg=0.0)).detect(
        scene.depth_m, scene.intrinsics
    )
    dropped = on.rejected_clusters["duplicate"]
    assert dropped >= 1 and len(on.detections) == len(off.detections) - dropped
    assert len(on.blade_parts) == len(off.blade_parts) + dropped
    kept_px = {d.pixel_indices.tobytes() for d in on.detections}
    gone = [d for d in off.detections if d.pixel_indices.tobytes() not in kept_px]
    part_px = {px.tobytes() for _, px in on.blade_parts}
    assert len(gone) == dropped and all(d.pixel_indices.tobytes() in part_px for d in gone)
    on_frame = score_frame(on.detections, scene.leaves, leaf_id_image=scene.leaf_id)
    off_frame = score_frame(off.detections, scene.leaves, leaf_id_image=scene.leaf_id)
    assert on_frame.found_visible == off_frame.found_visible
    assert on_frame.correct_detections == off_frame.correct_detections
    # untraced pixels: still counted, no blade parts to keep
    untraced = LeafSegDetector(LeafSegParams(trace_pixels=False)).detect(
        scene.depth_m, scene.intrinsics
    )
    assert untraced.rejected_clusters["duplicate"] == dropped
    assert len(untraced.detections) == len(on.detections)
