import numpy as np
import pytest

from leafbot.services.world import raster
from leafbot.services.world.canopy import Canopy, generate_canopy
from leafbot.services.world.errors import InvalidIntrinsicsError, UnknownLeafError, WorldError
from leafbot.services.world.render import (
    LABEL_BACKGROUND,
    D435Model,
    DepthRenderer,
    intrinsics_d435,
    look_at_quat,
    visible_fraction,
)

K848 = intrinsics_d435()
CENTRE = np.array([0.6, 0.0, 0.5])
FACING = np.array([-1.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def canopy():
    return generate_canopy(0, centre_m=CENTRE, facing=FACING)


def _front_view(canopy, distance_m):
    cam = canopy.centre_m + distance_m * canopy.facing
    return cam, look_at_quat(cam, canopy.centre_m)


def _wall_at(depth_m, **model):
    empty = Canopy(0, "avocado", CENTRE, FACING, (), ())
    renderer = DepthRenderer(empty, wall_distance_m=1.2, model=D435Model(**model))
    cam = CENTRE + (depth_m - 1.2) * FACING
    return renderer, cam, look_at_quat(cam, cam - FACING)


def test_intrinsics_match_the_facts():
    assert tuple(intrinsics_d435(848)) == (425.0, 425.0, 423.0, 240.0, 848, 480)
    assert tuple(intrinsics_d435(640)) == (384.0, 384.0, 320.0, 236.0, 640, 480)
    with pytest.raises(InvalidIntrinsicsError):
        intrinsics_d435(1280)


@pytest.mark.parametrize("depth_m", [0.5, 1.0])
def test_noise_on_a_flat_wall_follows_the_d435_formula(depth_m):
    renderer, cam, q = _wall_at(depth_m)
    frame = renderer.render(cam, q, K848, np.random.default_rng(1))
    assert frame.depth_m.dtype == np.float32 and frame.depth_m.shape == (480, 848)
    assert frame.leaf_id.dtype == np.int32
    assert np.all(frame.leaf_id == LABEL_BACKGROUND)
    np.testing.assert_allclose(frame.true_depth_m, depth_m, atol=1e-5)
    centre = frame.depth_m[100:380, 200:650]
    assert np.all(centre > 0)
    expected = depth_m**2 * 0.08 / (425.0 * 0.050)
    measured = np.sqrt(np.var(centre - depth_m) - 0.001**2 / 12)  # minus 1 mm quantisation
    assert measured == pytest.approx(expected, rel=0.3)
    np.testing.assert_allclose(np.round(centre / 0.001) * 0.001, centre, atol=1e-6)


def test_sunlight_factor_scales_the_noise():
    renderer, cam, q = _wall_at(1.0, sunlight_factor=3.0)
    frame = renderer.render(cam, q, K848, np.random.default_rng(2))
    measured = np.std(frame.depth_m[100:380, 200:650] - 1.0)
    assert measured == pytest.approx(3 * 1.0 * 0.08 / (425.0 * 0.05), rel=0.3)


def test_left_band_is_invalid_and_the_rest_valid():
    renderer, cam, q = _wall_at(0.5)
    frame = renderer.render(cam, q, K848, None)
    # the band: 425 px x 0.050 m / 0.5 m = 42.5 px
    assert np.all(frame.depth_m[:, :42] == 0)
    assert np.all(frame.depth_m[:, 44:] > 0)
    no_band = DepthRenderer(
        Canopy(0, "avocado", CENTRE, FACING, (), ()), model=D435Model(left_band=False)
    ).render(cam, q, K848, None)
    assert np.all(no_band.depth_m > 0)


def test_inside_min_range_is_invalid():
    renderer, cam, q = _wall_at(0.12)
    frame = renderer.render(cam, q, K848, np.random.default_rng(0))
    assert np.all(frame.depth_m == 0)
    assert np.all(frame.true_depth_m > 0)


def test_canopy_frame_has_leaves_branches_edges_and_invalid_pixels(canopy):
    renderer = DepthRenderer(canopy)
    cam, q = _front_view(canopy, 0.35)
    frame = renderer.render(cam, q, K848, np.random.default_rng(0))
    labels = set(np.unique(frame.leaf_id).tolist())
    assert sum(1 for x in labels if x >= 0) >= 20
    assert -2 in labels  # a branch is in view
    valid = frame.depth_m > 0
    assert 0.5 < valid.mean() < 0.97
    hit = frame.true_depth_m > 0
    err = np.abs(frame.depth_m - frame.true_depth_m)[valid & hit]
    assert np.median(err) < 0.002  # noise ~0.4 mm at 0.35 m
    assert np.mean(err > 0.02) > 0.001  # flying pixels at leaf edges
    # same rng seed -> same frame
    again = renderer.render(cam, q, K848, np.random.default_rng(0))
    np.testing.assert_array_equal(frame.depth_m, again.depth_m)


def test_adaptive_casting_matches_per_pixel_casting(canopy):
    cam, q = _front_view(canopy, 0.3)
    fast = DepthRenderer(canopy, backend="raycast").render(cam, q, K848, None)
    exact = DepthRenderer(canopy, backend="raycast", adaptive=False).render(cam, q, K848, None)
    same = fast.leaf_id == exact.leaf_id
    assert same.mean() > 0.998
    diff = np.abs(fast.true_depth_m - exact.true_depth_m)[same]
    assert np.quantile(diff, 0.999) < 0.001


@pytest.mark.parametrize("width", [848, 640])
def test_rasterising_matches_a_ray_per_pixel(canopy, width):
    """The default renderer here is OpenGL (make setup installs EGL and Mesa); it samples
    every pixel centre as a ray would, before and after leaves are removed."""
    k = intrinsics_d435(width)
    cam, q = _front_view(canopy, 0.3)
    gl = DepthRenderer(canopy)
    rays = DepthRenderer(canopy, backend="raycast", adaptive=False)
    assert gl.backend == "raster" and rays.backend == "raycast"
    for removed in ([], [3, 5, 8]):
        gl.remove_leaves(removed)
        rays.remove_leaves(removed)
        a, b = gl.render(cam, q, k, None), rays.render(cam, q, k, None)
        assert a.depth_m.shape == (480, width) and a.depth_m.dtype == np.float32
        same = a.leaf_id == b.leaf_id
        assert same.mean() > 0.9995  # only ties on triangle edges differ
        assert not np.isin(a.leaf_id, removed).any()
        both = same & (a.true_depth_m > 0)
        diff = np.abs(a.true_depth_m - b.true_depth_m)[both]
        # a label can be two surfaces (blade and petiole, wall and ground): ties again
        assert np.mean(diff > 1e-4) < 1e-4
        assert np.mean((a.depth_m > 0) == (b.depth_m > 0)) > 0.9995


def test_without_opengl_auto_casts_rays_and_raster_says_why(canopy, monkeypatch):
    def missing():
        raise raster.RasterUnavailableError("OpenGL through EGL is not available (test)")

    monkeypatch.setattr(raster, "_context", missing)
    renderer = DepthRenderer(canopy)
    assert renderer.backend == "raycast"
    cam, q = _front_view(canopy, 0.3)
    assert (renderer.render(cam, q, K848, None).leaf_id >= 0).any()
    with pytest.raises(raster.RasterUnavailableError, match="EGL"):
        DepthRenderer(canopy, backend="raster")
    with pytest.raises(WorldError, match="backend"):
        DepthRenderer(canopy, backend="vulkan")


def test_removed_leaves_vanish(canopy):
    renderer = DepthRenderer(canopy)
    cam, q = _front_view(canopy, 0.3)
    before = renderer.render(cam, q, K848, None)
    ids, counts = np.unique(before.leaf_id[before.leaf_id >= 0], return_counts=True)
    gone = [int(i) for i in ids[np.argsort(counts)[-3:]]]
    renderer.remove_leaves(gone)
    after = renderer.render(cam, q, K848, None)
    assert not np.isin(after.leaf_id, gone).any()
    assert renderer.removed_leaf_ids == frozenset(gone)
    was = np.isin(before.leaf_id, gone)
    # what was behind them shows
    assert np.mean(after.true_depth_m[was] >= before.true_depth_m[was] - 1e-6) > 0.999
    with pytest.raises(UnknownLeafError):
        renderer.remove_leaves([10_000])


def test_dense_view_from_a_quarter_metre_shows_ten_half_visible_leaves(canopy):
    cam, q = _front_view(canopy, 0.25)
    frame = DepthRenderer(canopy).render(cam, q, K848, None)
    fractions = visible_fraction(frame.leaf_id, canopy, cam, q, K848)
    assert all(0.0 <= f <= 1.0 for f in fractions.values())
    half_visible = [i for i, f in fractions.items() if f >= 0.5]
    assert len(half_visible) >= 10
    assert any(f < 0.5 for f in fractions.values())  # leaves hide each other


def test_outdoor_background_and_bad_inputs(canopy):
    renderer = DepthRenderer(canopy, background="outdoor")
    cam, q = _front_view(canopy, 0.6)
    frame = renderer.render(cam, q, K848, np.random.default_rng(0))
    assert (frame.leaf_id == LABEL_BACKGROUND).any()
    with pytest.raises(InvalidIntrinsicsError):
        renderer.render(cam, q, (425.0, 425.0, 423.0), None)
    with pytest.raises(WorldError, match="unit quaternion"):
        renderer.render(cam, (0, 0, 0, 0.5), K848, None)
    with pytest.raises(WorldError, match="background"):
        DepthRenderer(canopy, background="mars")
