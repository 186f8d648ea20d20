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
    # the flat index), one-pixel images: the same labels in the same dtype
    rng = np.random.default_rng(0)
    for _ in range(200):
        cost, markers = _watershed_case(rng, dtype)
        got = kernels.watershed_ift(cost, markers)
        want = ndimage.watershed_ift(cost, markers)
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)


def test_the_watershed_refuses_what_scipy_refuses() -> None:
    with pytest.raises(TypeError, match="unsigned"):
        kernels.watershed_ift(np.zeros((3, 3), np.float32), np.zeros((3, 3), np.int32))


def test_without_numba_the_numpy_passes_give_the_same_answers(numpy_only: None) -> None:
    labels, pts, wts = _cloud(5)
    select = pts[:, 0] > 0
    got = kernels.moments(labels, pts, wts, 40, select=select)
    want = kernels.moments_numpy(labels[select], pts[select], wts[select], 40)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
    cost, markers = _watershed_case(np.random.default_rng(1), np.uint8)
    np.testing.assert_array_equal(
        kernels.watershed_ift(cost, markers), ndimage.watershed_ift(cost, markers)
    )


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
