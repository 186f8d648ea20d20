"""The detector's compiled per-label sums and watershed against the numpy / scipy passes
they replace, and the detector's output with and without them."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from leafbot.bench.perception import make_scene
from leafbot.services.perception import kernels
from leafbot.services.perception.leafseg import LeafSegDetector

needs_numba = pytest.mark.skipif(not kernels.COMPILED, reason="numba is not installed")


@pytest.fixture
def numpy_only(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(kernels, "COMPILED", False)


def _cloud(seed: int, n: int = 5000, m: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, m, n)
    pts = rng.normal([0.0, 0.0, 0.4], 0.05, (n, 3))
    return labels, pts, rng.uniform(0.1, 2.0, n)


@needs_numba
@pytest.mark.parametrize("seed", range(5))
def test_moments_equal_the_numpy_passes_to_the_last_bit(seed: int) -> None:
    labels, pts, wts = _cloud(seed)
    m = 45  # labels 40-44 have no points
    for got, want in zip(kernels.moments(labels, pts, wts, m),
                         kernels.moments_numpy(labels, pts, wts, m), strict=True):  # fmt: skip
        np.testing.assert_array_equal(got, want)
    # a selection: as if the arrays were cut to it first (its first point is the origin)
    select = np.random.default_rng(seed).random(len(labels)) < 0.5
    select[0] = False
    got = kernels.moments(labels, pts, None, m, select=select)
    want = kernels.moments_numpy(labels[select], pts[select], np.ones(select.sum()), m)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)


@needs_numba
def test_moments_of_nothing_are_zeros() -> None:
    wsum, mean, cov = kernels.moments(np.zeros(0, np.int64), np.zeros((0, 3)), None, 3)
    assert wsum.shape == (3,) and not wsum.any() and not mean.any() and not cov.any()
    wsum, _, _ = kernels.moments(np.zeros(4, np.int64), np.ones((4, 3)), None, 2,
                                 select=np.zeros(4, bool))  # fmt: skip
    assert not wsum.any()


@needs_numba
def test_projections_and_curvature_sums_equal_the_numpy_passes() -> None:
    labels, pts, wts = _cloud(11)
    m = 40
    rng = np.random.default_rng(3)
    centre = rng.normal(size=(m, 3))
    axes = tuple(rng.normal(size=(m, 3)) for _ in range(3))
    for k in (1, 2, 3):
        got = kernels.project(labels, pts, centre, axes[:k])
        want = kernels.project_numpy(labels, pts, centre, axes[:k])
        assert len(got) == k
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    sx, sy, sh = kernels.project(labels, pts, centre, axes)
    mx, my = rng.uniform(size=m), rng.uniform(size=m)
    full = kernels.curvature_sums(labels, sx, sy, sh, wts, mx, my, m)
    np.testing.assert_array_equal(
        full, kernels.curvature_sums_numpy(labels, sx, sy, sh, wts, mx, my, m)
    )
    # without the twist the numpy passes leave its four columns out (zeros)
    five = kernels.curvature_sums_numpy(labels, sx, sy, sh, wts, mx, my, m, with_twist=False)
    np.testing.assert_array_equal(five[:, :5], full[:, :5])
    assert not five[:, 5:].any()


def _watershed_case(rng: np.random.Generator, dtype: type) -> tuple[np.ndarray, np.ndarray]:
    h, w = (int(v) for v in rng.integers(1, 40, 2))
    top = int(rng.choice([2, 5, 64, 256])) if dtype is np.uint8 else int(rng.choice([3, 1000]))
    cost = rng.integers(0, top, (h, w)).astype(dtype)
    markers = np.zeros((h, w), rng.choice([np.int16, np.int32]))
    k = min(int(rng.integers(0, 8)), h * w)
    at = rng.choice(h * w, k, replace=False)
    markers.reshape(-1)[at] = rng.integers(-2, 6, k)  # background markers too
    return cost, markers


@needs_numba
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_the_watershed_is_scipys_label_for_label(dtype: type) -> None:
    # ties, plateaus, background markers, rows that wrap (scipy's neighbour test is on
    # the flat index), single rows, columns and pixels, the full range of the cost's type:
    # the same labels in the same dtype
    rng = np.random.default_rng(0 if dtype is np.uint8 else 1)
    cases = [_watershed_case(rng, dtype) for _ in range(200)]
    top = np.iinfo(dtype).max
    for shape in ((1, 1), (1, 9), (9, 1)):
        cost = rng.integers(0, top, shape, endpoint=True).astype(dtype)
        markers = np.zeros(shape, np.int32)
        markers.reshape(-1)[0] = 1
        markers.reshape(-1)[-1] = -1 if markers.size > 1 else 1
        cases.append((cost, markers))
    cases.append((np.array([[0, top, 0], [top, 0, top]], dtype), np.array([[1, 0, 2], [0, 0, 0]])))
    # markers in blobs, as the detector's seeds are (most of them inside a blob, which
    # the compiled pass leaves out of its queue), and invalid plateaus at the top cost
    for _ in range(40):
        h, w = (int(v) for v in rng.integers(2, 50, 2))
        blobs, _ = ndimage.label(ndimage.uniform_filter(rng.random((h, w)), 5) > 0.55)
        cost = rng.integers(0, min(int(top), 200), (h, w)).astype(dtype)
        cost[rng.random((h, w)) < 0.2] = top
        cases.append((cost, blobs.astype(np.int32)))
    for cost, markers in cases:
        got = kernels.watershed_ift(cost, markers)
        want = ndimage.watershed_ift(cost, markers)
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)


def test_a_seeds_reach_runs_through_its_own_label_only() -> None:
    labels = np.array([[1, 1, 0, 1], [2, 1, 1, 1], [2, 2, 0, 1]], np.int32)
    start = np.zeros(labels.shape, bool)
    start[0, 0] = True
    want = np.array([[1, 1, 0, 1], [0, 1, 1, 1], [0, 0, 0, 1]], bool)
    np.testing.assert_array_equal(kernels.seed_reach(labels, start), want)
    # a start on no label reaches nothing; the flat index's wrap is no neighbour
    wrap = np.array([[0, 1], [1, 0]], np.int32)
    start = np.array([[0, 1], [0, 0]], bool)
    np.testing.assert_array_equal(kernels.seed_reach(wrap, start), start)
    assert not kernels.seed_reach(wrap, ~start & (wrap == 0)).any()
    with pytest.raises(ValueError, match="shape"):
        kernels.seed_reach(wrap, start[:1])
    with pytest.raises(TypeError, match="integers"):
        kernels.seed_reach(wrap.astype(float), start)


@needs_numba
def test_a_seeds_reach_is_the_same_compiled_and_in_scipy(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(4)
    cases = []
    for _ in range(200):
        h, w = (int(v) for v in rng.integers(1, 30, 2))
        cases.append((rng.integers(0, 4, (h, w)).astype(np.int32), rng.random((h, w)) < 0.1))
    compiled = [kernels.seed_reach(lab, start) for lab, start in cases]
    monkeypatch.setattr(kernels, "COMPILED", False)
    for (lab, start), got in zip(cases, compiled, strict=True):
        np.testing.assert_array_equal(got, kernels.seed_reach(lab, start))


@needs_numba
def test_the_compiled_passes_refuse_what_they_would_read_or_write_past() -> None:
    labels, pts = np.array([0, 1, 5]), np.zeros((3, 3))
    with pytest.raises(ValueError, match="outside"):
        kernels.moments(labels, pts, None, 3)
    with pytest.raises(ValueError, match="length"):
        kernels.moments(labels[:2], pts, None, 6)
    with pytest.raises(TypeError, match="boolean"):
        kernels.moments(labels, pts, None, 6, select=np.array([0, 1, 2]))
    with pytest.raises(ValueError, match="outside"):
        kernels.project(labels, pts, np.zeros((3, 3)), (np.zeros((3, 3)),))
    with pytest.raises(ValueError, match="entries"):
        kernels.curvature_sums(labels, *pts.T, np.ones(3), np.ones(2), np.ones(6), 6)


@needs_numba
def test_the_watershed_gives_wide_markers_back_in_their_type() -> None:
    cost = np.array([[0, 3, 0], [5, 1, 2]], np.uint8)
    for value in (7, 2**40):  # within int32, and past it (scipy's pass then)
        markers = np.zeros((2, 3), np.int64)
        markers[0, 0], markers[1, 2] = value, 2
        got = kernels.watershed_ift(cost, markers)
        assert got.dtype == np.int64
        np.testing.assert_array_equal(got, ndimage.watershed_ift(cost, markers))


def test_the_watershed_refuses_what_scipy_refuses() -> None:
    with pytest.raises(TypeError, match="unsigned"):
        kernels.watershed_ift(np.zeros((3, 3), np.float32), np.zeros((3, 3), np.int32))


def test_without_numba_the_numpy_passes_give_the_moments_and_the_watershed(
    numpy_only: None,
) -> None:
    # against a direct computation: each label's weighted mean and covariance
    labels, pts, wts = _cloud(5, n=600, m=6)
    select = pts[:, 0] > 0
    wsum, mean, cov = kernels.moments(labels, pts, wts, 6, select=select)
    for label in range(6):
        mine = select & (labels == label)
        assert wsum[label] == pytest.approx(wts[mine].sum())
        np.testing.assert_allclose(mean[label], np.average(pts[mine], 0, wts[mine]), atol=1e-12)
        want = np.cov(pts[mine].T, aweights=wts[mine], bias=True)
        np.testing.assert_allclose(cov[label], want, atol=1e-12)
    # a ridge of cost 9 between two markers: each side floods to its own marker
    cost = np.array([[0, 1, 9, 1, 0]], np.uint8)
    got = kernels.watershed_ift(cost, np.array([[1, 0, 0, 0, 2]], np.int32))
    np.testing.assert_array_equal(got[0, [0, 1, 3, 4]], [1, 1, 2, 2])


@needs_numba
def test_the_detector_finds_the_same_leaves_with_and_without_the_kernels(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    scene = make_scene(3, "indoor")
    det = LeafSegDetector()
    compiled = det.detect(scene.depth_m, scene.intrinsics).detections
    monkeypatch.setattr(kernels, "COMPILED", False)
    plain = det.detect(scene.depth_m, scene.intrinsics).detections
    assert len(compiled) == len(plain) > 10
    for a, b in zip(compiled, plain, strict=True):
        np.testing.assert_array_equal(a.pixel_indices, b.pixel_indices)
        np.testing.assert_allclose(a.position_m, b.position_m, atol=1e-12)
        np.testing.assert_allclose(a.quat_xyzw, b.quat_xyzw, atol=1e-9)
        np.testing.assert_allclose(a.stem_m, b.stem_m, atol=1e-12)
        assert a.score == pytest.approx(b.score, abs=1e-12)


def test_a_numba_that_cannot_compile_leaves_the_numpy_passes(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(kernels, "_warm", False)
    monkeypatch.setattr(kernels, "COMPILED", True)

    def broken() -> None:
        raise RuntimeError("no LLVM here")

    monkeypatch.setattr(kernels, "_compile_all", broken)
    kernels.warm_up()
    assert kernels.COMPILED is False
    assert "no LLVM here" in caplog.text
    labels, pts, wts = _cloud(2, n=50, m=3)
    wsum, _, _ = kernels.moments(labels, pts, wts, 3)
    assert wsum.sum() == pytest.approx(wts.sum())


def _outline_case(seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    m, n = 12, 3000
    params = np.column_stack(
        [
            rng.normal(0, 0.005, m),
            rng.normal(0, 0.005, m),
            rng.uniform(-0.5, 0.5, m),
            np.log(rng.uniform(0.02, 0.06, m)),
            np.log(rng.uniform(0.01, 0.03, m)),
        ]
    )
    labels = rng.integers(0, m, n)
    x, y = rng.normal(0, 0.03, (2, n))
    reach = np.where(rng.uniform(size=n) < 0.5, rng.uniform(0, 0.004, n), 0.0)
    return params, labels, x, y, reach, rng.uniform(0.1, 2.0, n), rng.uniform(size=n) < 0.4


@needs_numba
@pytest.mark.parametrize("seed", range(3))
def test_the_outline_system_equals_the_numpy_passes(seed: int) -> None:
    case = _outline_case(seed)
    got = kernels.outline_system(*case)
    want = kernels.outline_system_numpy(*case)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-14)
    cost, jtj, _ = got
    assert (cost >= 0).all() and cost.any()
    np.testing.assert_allclose(jtj, np.swapaxes(jtj, 1, 2))  # symmetric


def test_the_outline_systems_hinge_costs_only_points_outside() -> None:
    # one ellipse a = 0.04, b = 0.02 at the origin; a point inside and one outside it
    params = np.array([[0.0, 0.0, 0.0, np.log(0.04), np.log(0.02)]])
    labels = np.zeros(2, np.int64)
    x, y = np.array([0.02, 0.06]), np.zeros(2)
    none = np.zeros(2)
    hinge = np.ones(2, bool)
    cost, jtj, jtr = kernels.outline_system(params, labels, x, y, none, np.ones(2), hinge)
    assert cost[0] == pytest.approx(0.5**2)  # r = 1.5 for the outer one, the inner is free
    # the same outer point on an outline (no hinge): both count, (0.5 - 1)^2 + 0.5^2
    cost2, _, _ = kernels.outline_system(params, labels, x, y, none, np.ones(2), ~hinge)
    assert cost2[0] == pytest.approx(0.25 + 0.25)
    # a reach moves the outline out: the outer point lies on a = 0.04 + 0.02
    cost3, _, _ = kernels.outline_system(
        params, labels[1:], x[1:], y[1:], np.array([0.02]), np.ones(1), np.zeros(1, bool)
    )
    assert cost3[0] == pytest.approx(0.0, abs=1e-12)
    assert jtj.shape == (1, 5, 5) and jtr.shape == (1, 5)


def test_without_numba_the_outline_system_is_the_numpy_pass(numpy_only: None) -> None:
    case = _outline_case(7)
    got, want = kernels.outline_system(*case), kernels.outline_system_numpy(*case)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)


def _depth(seed: int, shape: tuple[int, int]) -> np.ndarray:
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.2, 1.5, shape).astype(np.float32)
    z[rng.uniform(size=shape) < 0.3] = 0.0  # invalid pixels, some blocks all invalid
    z[:4, :4] = 0.0
    return z


@needs_numba
@pytest.mark.parametrize(("d", "shape"), [(2, (48, 86)), (3, (49, 85)), (1, (5, 7))])
def test_the_block_stats_equal_the_numpy_passes_to_the_last_bit(
    d: int, shape: tuple[int, int]
) -> None:
    z = _depth(d, shape)
    got, want = kernels.block_stats(z, d), kernels.block_stats_numpy(z, d)
    for a, b in zip(got, want, strict=True):
        assert a.shape == (shape[0] // d, shape[1] // d) and a.dtype == np.float32
        np.testing.assert_array_equal(a, b)
    total, count, hi, lo = got
    if d == 2:  # the all-invalid corner block, and one block against a direct count
        assert (count[0, 0], hi[0, 0], lo[0, 0]) == (0.0, 0.0, np.inf)
        block = z[10:12, 20:22]
        assert count[5, 10] == np.count_nonzero(block)
        assert total[5, 10] == pytest.approx(block.sum())


def test_the_block_stats_refuse_what_they_cannot_read() -> None:
    with pytest.raises(ValueError, match="float32"):
        kernels.block_stats(np.zeros((4, 4)), 2)
    with pytest.raises(ValueError, match="block side"):
        kernels.block_stats(np.zeros((4, 4), np.float32), 0)


@needs_numba
def test_the_block_pixels_equal_the_numpy_passes() -> None:
    rng = np.random.default_rng(4)
    d, valid = 2, rng.uniform(size=(40, 60)) < 0.7
    rows, cols = rng.integers(0, 20, 300), rng.integers(0, 30, 300)
    labels = rng.integers(1, 9, 300)
    got = kernels.block_pixels(labels, rows, cols, d, valid, 100, (7, 11))
    want = kernels.block_pixels_numpy(labels, rows, cols, d, valid, 100, (7, 11))
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
    # each pixel lies in its block, shifted by the crop's origin, and is valid
    lab, flat = got
    r, c = np.divmod(flat, 100)
    assert valid[r - 7, c - 11].all() and len(flat) == valid[r - 7, c - 11].sum()
    assert np.isin(lab, labels).all()


def test_the_block_pixels_refuse_a_block_outside_the_mask() -> None:
    one = np.ones(1, np.int64)
    with pytest.raises(ValueError, match="outside"):
        kernels.block_pixels(one, one * 5, one, 2, np.ones((10, 10), bool), 10, (0, 0))


@needs_numba
@pytest.mark.parametrize("seed", range(3))
def test_the_two_groups_sums_equal_the_numpy_passes_to_the_last_bit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    m, n = 9, 4000
    labels = rng.integers(0, m, n)
    nrm = rng.normal([0, 0, -1], 0.3, (n, 3))
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    uu, vv = rng.integers(0, 400, n), rng.integers(0, 200, n)
    np.testing.assert_array_equal(
        kernels.normal_sums(labels, nrm, m), kernels.normal_sums_numpy(labels, nrm, m)
    )
    ref, axis = rng.normal(0, 1, (2, m, 3))
    side, sums = kernels.split_sides(labels, nrm, ref, axis, m)
    side0, sums0 = kernels.split_sides_numpy(labels, nrm, ref, axis, m)
    np.testing.assert_array_equal(side, side0)
    np.testing.assert_array_equal(sums, sums0)
    assert 0 < side.sum() < n  # both sides hold normals
    a, b, mean = rng.normal(0, 1, (3, m, 3))
    inv = 1.0 / np.maximum(np.bincount(labels, minlength=m), 1)
    got = kernels.group_fit_sums(labels, nrm, uu, vv, side, a, b, mean, inv, m)
    want = kernels.group_fit_sums_numpy(labels, nrm, uu, vv, side, a, b, mean, inv, m)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.float16])
def test_the_range_and_the_gate_equal_the_numpy_passes(dtype: type) -> None:
    rng = np.random.default_rng(9)
    depth = rng.uniform(0.0, 3.0, (37, 53)).astype(dtype)
    depth[0, :4] = [np.nan, np.inf, -np.inf, -1.0]
    depth[1, :2] = [np.float32(0.1), np.float32(2.5)]  # exactly on the limits, in float32
    z, valid = kernels.depth_in_range(depth, 0.1, 2.5)
    z0, valid0 = kernels.depth_in_range_numpy(depth, np.float32(0.1), np.float32(2.5))
    np.testing.assert_array_equal(z, z0)
    np.testing.assert_array_equal(valid, valid0)
    assert z.dtype == np.float32 and (z[0, :3] == 0).all() and not valid[0, :4].any()
    if dtype != np.float16:
        assert valid[1, 0] and valid[1, 1]
    gated = kernels.range_gate(z, valid, 1.2, 1.3)
    gated0 = kernels.range_gate_numpy(z0, valid0, np.float32(1.2), np.float32(1.3))
    np.testing.assert_array_equal(gated, gated0)
    np.testing.assert_array_equal(valid, valid0)
    np.testing.assert_array_equal(z, z0)
    assert gated.any() and not (gated & valid).any() and (z[~valid] == 0).all()
    assert (z[valid] <= np.float32(1.2)).all()


@needs_numba
@pytest.mark.parametrize("size", [1, 2, 3, 7, 8, 25, 60])
def test_the_box_mean_is_scipys_uniform_filter_to_the_last_bit(size: int) -> None:
    z = _depth(size, (41, 57))
    for image in (z, (z > 0).astype(np.float32)):  # depths, and a mask's share
        got = kernels.box_mean(image, size)
        want = ndimage.uniform_filter(image, size, mode="constant")
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, want)
    assert kernels.box_mean(np.ones((9, 9), np.float32), 3)[4, 4] == 1.0
    with pytest.raises(ValueError, match="side"):
        kernels.box_mean(z, 0)


def _surface(seed: int, shape: tuple[int, int]) -> np.ndarray:
    """A depth image of tilted planes with steps between them, noise and holes."""
    rng = np.random.default_rng(seed)
    h, w = shape
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    z = 0.4 + 0.002 * uu - 0.001 * vv + 0.03 * (uu > w / 2) + 0.05 * (vv > h / 3)
    # the right half steep and bent: its second differences need the tilt's allowance
    z += (uu > w / 2) * (0.004 * uu + 1e-4 * (uu - 0.75 * w) ** 2)
    z = (z + rng.normal(0.0, 0.0002, shape)).astype(np.float32)
    v0, u0 = (int(x) for x in rng.integers(2, min(h, w) - 8, 2))
    z[v0 : v0 + 4, u0 : u0 + 6] = 0.0  # a hole
    return z


def _edge_case(seed: int, grown: bool, tilt: float):  # type: ignore[no-untyped-def]
    z = _surface(seed, (37, 53))
    zs = ndimage.uniform_filter(z, 5, mode="constant").astype(np.float32)
    uu = ((np.arange(53, dtype=np.float32) - 26.0) / 420.0)[None, :]
    vv = ((np.arange(37, dtype=np.float32) - 18.0) / 420.0)[:, None]
    n = kernels.image_normals(zs, 2, uu, vv, 420.0, 420.0)
    support = ndimage.uniform_filter((z > 0).astype(np.float32), 5) > 0.6
    terms = kernels.EdgeTerms(window=5, fx_px=420.0, noise_coef=0.01 / (420 * 0.05),
                              noise_floor=1e-6 / 12, decimation=1, bend_coef=0.25,
                              min_cos=0.3, tilt_power=tilt, d2_sigmas=5.0 * 2.45 / 5,
                              cos_edge=float(np.cos(np.radians(10.0))), jump_sigmas=6.0,
                              jump_pixels=3.0, jump_cap_px=1.0, grown=grown)  # fmt: skip
    return zs, z, z > 0, support, n, uu, vv, terms


@needs_numba
@pytest.mark.parametrize("seed", range(3))
def test_the_normals_equal_the_numpy_passes_to_the_last_bit(seed: int) -> None:
    zs = ndimage.uniform_filter(_surface(seed, (41, 67)), 3, mode="constant")
    uu = (np.arange(67, dtype=np.float32) - 33.0) / 400.0
    vv = (np.arange(41, dtype=np.float32) - 20.0) / 410.0
    for r in (1, 3, 40):  # a reach past the image's side: 0 there
        got = kernels.image_normals(zs, r, uu, vv, 400.0, 410.0)
        want = kernels.normals_numpy(zs, r, uu, vv, np.float32(400.0), np.float32(410.0))
        for a, b in zip(got, want, strict=True):
            assert a.dtype == np.float32
            np.testing.assert_array_equal(a.view(np.uint32), b.view(np.uint32))  # zeros' signs
        assert np.all(got[2] <= 0.0)  # towards the camera


@needs_numba
@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize(("grown", "tilt"), [(False, 2.0), (True, 2.0), (False, 0.0)])
def test_the_edge_mask_equals_the_numpy_passes_to_the_last_bit(
    seed: int, grown: bool, tilt: float
) -> None:
    args = _edge_case(seed, grown, tilt)
    smooth, jump_thr = kernels.edge_mask(*args)
    want_smooth, want_thr = kernels.edge_mask_numpy(*args)
    np.testing.assert_array_equal(jump_thr.view(np.uint32), want_thr.view(np.uint32))
    np.testing.assert_array_equal(smooth, want_smooth)
    # the case tests something: the step down the middle is an edge, the planes are
    # smooth, and the bent right half only with the tilt's allowance (the power is taken)
    assert not smooth[:, 26:28].any()
    assert smooth[:, :24].mean() > 0.05
    assert smooth[:, 30:].any() == bool(tilt)


def test_without_numba_the_edges_are_the_numpy_passes(
    numpy_only: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    def compiled(*_: object) -> None:
        raise AssertionError("a compiled pass ran with numba off")

    monkeypatch.setattr(kernels, "_normals", compiled)
    monkeypatch.setattr(kernels, "_edge_mask", compiled)
    args = _edge_case(0, True, 2.0)  # (its normals through image_normals, numba off)
    smooth, jump_thr = kernels.edge_mask(*args)
    assert not smooth[:, 26:28].any()  # the step down the middle
    assert smooth[:, :24].mean() > 0.05
    assert jump_thr.dtype == np.float32 and np.all(jump_thr >= 0)


@needs_numba
@pytest.mark.parametrize("dtype", [np.int32, np.int64])
def test_the_label_stats_equal_bincount_and_find_objects(dtype: type) -> None:
    rng = np.random.default_rng(4)
    labels, _ = ndimage.label(rng.random((45, 70)) > 0.6)
    labels = labels.astype(dtype)
    m = int(labels.max()) + 3  # two labels with no pixel
    z = _depth(2, labels.shape)
    counts, zsum, boxes = kernels.label_stats(labels, z, m)
    want_counts, want_zsum, want_boxes = kernels.label_stats_numpy(labels, z, m)
    np.testing.assert_array_equal(counts, want_counts)
    np.testing.assert_array_equal(zsum, want_zsum)  # summed in the same order
    assert boxes == want_boxes
    assert boxes[0] is None and boxes[-1] is None and boxes[1] is not None
    with pytest.raises(ValueError, match="outside"):
        kernels.label_stats(labels, z, int(labels.max()))


def test_without_numba_the_label_stats_are_the_numpy_passes(numpy_only: None) -> None:
    labels = np.array([[0, 1, 1], [2, 0, 1]], np.int32)
    counts, zsum, boxes = kernels.label_stats(labels, np.ones((2, 3), np.float32), 4)
    assert counts.tolist() == [2, 3, 1, 0]
    assert zsum.tolist() == [0.0, 3.0, 1.0, 0.0]  # (label 0: not summed)
    assert boxes == [None, (slice(0, 2), slice(1, 3)), (slice(1, 2), slice(0, 1)), None]


@needs_numba
def test_the_components_are_scipys_label_for_label() -> None:
    # blobs of every size, single rows and columns, one pixel, nothing, everything, and a
    # checkerboard (the most components a mask can hold): the same numbers, dtype, count
    rng = np.random.default_rng(5)
    masks = [
        ndimage.uniform_filter(rng.random((h, w)), size) > level
        for h, w, size, level in zip(
            rng.integers(1, 40, 300), rng.integers(1, 40, 300), rng.integers(1, 5, 300),
            rng.uniform(0.3, 0.7, 300), strict=True,
        )
    ]  # fmt: skip
    masks += [np.ones((1, 1), bool), np.zeros((3, 4), bool), np.ones((5, 6), bool)]
    masks.append(np.add.outer(np.arange(33), np.arange(35)) % 2 == 0)
    for mask in masks:
        got, n = kernels.label4(mask)
        want, n_want = ndimage.label(mask)
        assert n == n_want
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)


def test_without_numba_the_components_are_scipys(numpy_only: None) -> None:
    labels, n = kernels.label4(np.array([[1, 0, 1], [1, 0, 0]], bool))
    assert n == 2
    assert labels.tolist() == [[1, 0, 2], [1, 0, 0]]


def test_views_of_an_image_compile_nothing_after_the_warm_up() -> None:
    # a detector's first frame takes as long as any other: a crop (a strided view) of a
    # depth image takes the form of the kernels compiled at the warm-up
    kernels.warm_up()
    compiled = [kernels._box_columns, kernels._box_rows, kernels._block_stats,
                kernels._depth_in_range, kernels._range_gate, kernels._normals,
                kernels._edge_mask]  # fmt: skip
    before = [len(k.signatures) for k in compiled]
    image = _depth(1, (60, 90))
    view = image[5:50, 7:80]
    kernels.box_mean(view, 5)
    kernels.block_stats(view, 2)
    z, valid = kernels.depth_in_range(view.astype(np.float64), 0.1, 2.0)
    kernels.range_gate(z, valid, 1.0, 1.1)
    kernels.depth_in_range(image[:, ::2], 0.1, 2.0)
    zs, z, valid, support, _, uu, vv, terms = _edge_case(0, True, 2.0)
    n = kernels.image_normals(zs[3:30, 2:40], 2, uu[:, 2:40], vv[3:30], 420.0, 420.0)
    kernels.edge_mask(zs[3:30, 2:40], z[3:30, 2:40], valid[3:30, 2:40], support[3:30, 2:40],
                      n, uu[:, 2:40], vv[3:30], terms)  # fmt: skip
    assert [len(k.signatures) for k in compiled] == before
