"""Per-label sums over the pixels of a depth image's regions, the watershed, the pixels
its seeds reach, the box filter, the range gate, the decimation's block statistics, the
full-resolution pixels under decimated ones, the normals, the edge tests, the connected
components and each region's count, depth sum and box, in one compiled pass each.

The default detector's fit (`leafseg`) reduces every region's points to a few sums: the
weighted moments of the points, their offsets along a region's own axes, the normal
equations of the curvature fits. In numpy each sum is a pass of its own (`np.bincount`,
with a weight array built first), some forty passes over all region pixels a frame.
Here each kernel makes one pass, compiled by Numba where it is installed (`numba`, in
the `perception` extra); where it is not, the numpy passes (and scipy's watershed) run
instead. The answers are the same either way: the moments, the curvature sums and the
watershed's labels bit for bit (the sums are taken in the same order), the projections
to rounding (their dot products are not); the tests hold each kernel to its reference.
The normals and the edge mask are float32 images, the same bit for bit too where the
platform's powf is numpy's (the tilt's power); the components and the region statistics
are integers and ordered sums, the same as scipy's and numpy's. With them the detector
runs 1.65x quicker indoors, 1.74x at the robot's home range and 1.68x outdoors (bench
perception's held-out scenes, seeds 1000-1009, one core, the two ways interleaved frame by
frame in one process, `kernels.COMPILED` switched between; the median of the per-frame
ratios, two runs: 1.65 and 1.68, 1.74 and 1.74, 1.68 and 1.68).

Labels are int64 in [0, m); label 0 is "no region" and is summed like any other (but for
the depths `label_stats` leaves out).
"""

from __future__ import annotations

import logging
import os
from typing import NamedTuple

import numpy as np

log = logging.getLogger(__name__)

try:  # the compiled kernels (cached beside this file, or in NUMBA_CACHE_DIR)
    if os.environ.get("LEAFBOT_NO_NUMBA", "").lower() in ("1", "true", "yes"):
        raise ImportError("LEAFBOT_NO_NUMBA is set")
    import numba

    COMPILED = True
except Exception as exc:  # missing, or installed but broken (llvmlite raises OSError)
    log.info("perception kernels run in numpy (%s)", exc)
    numba = None
    COMPILED = False


def _jit(fn):  # type: ignore[no-untyped-def]
    """Numba's njit, cached where a cache folder is writable; the plain function (its
    dispatcher is not used then) where numba is off."""
    if numba is None:
        return fn
    try:
        return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # no writable cache folder (a read-only install): compile each run
        return numba.njit(nogil=True)(fn)


def _labels(labels: np.ndarray, m: int, *per_point: np.ndarray | None) -> np.ndarray:
    """`labels` as contiguous int64, checked before a compiled pass indexes with them (it
    does not check bounds): within [0, m), and as long as every per-point array."""
    labels = np.ascontiguousarray(labels, np.int64)
    n = len(labels)
    if labels.ndim != 1 or any(a is not None and len(a) != n for a in per_point):
        raise ValueError("labels and the per-point arrays differ in length")
    if n and (int(labels.min()) < 0 or int(labels.max()) >= m):
        raise ValueError(f"labels outside [0, {m})")
    return labels


# --- moments -------------------------------------------------------------------------


def moments_numpy(
    labels: np.ndarray, pts: np.ndarray, wts: np.ndarray, m: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`moments` in numpy passes (the reference)."""
    wsum = np.bincount(labels, wts, m)
    inv = 1.0 / np.maximum(wsum, 1e-300)
    origin = pts[0] if len(pts) else np.zeros(3)
    x = pts - origin
    wx = [wts * x[:, j] for j in range(3)]
    mean = np.stack([np.bincount(labels, wx[j], m) for j in range(3)], 1) * inv[:, None]
    cov = np.empty((m, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            raw = np.bincount(labels, wx[a] * x[:, b], m) * inv
            cov[:, a, b] = cov[:, b, a] = raw - mean[:, a] * mean[:, b]
    return wsum, mean + origin, cov


@_jit
def _moment_sums(labels, pts, wts, select, m):  # type: ignore[no-untyped-def]
    s0 = np.zeros(m)
    s1 = np.zeros((m, 3))
    s2 = np.zeros((m, 6))
    origin = np.zeros(3)
    n = labels.shape[0]
    start = 0
    while start < n and not select[start]:
        start += 1
    if start == n:
        return s0, s1, s2, origin
    o0, o1, o2 = pts[start, 0], pts[start, 1], pts[start, 2]
    unit = wts.shape[0] == 0
    for i in range(start, n):
        if not select[i]:
            continue
        lab = labels[i]
        w = 1.0 if unit else wts[i]
        x0 = pts[i, 0] - o0
        x1 = pts[i, 1] - o1
        x2 = pts[i, 2] - o2
        w0, w1, w2 = w * x0, w * x1, w * x2
        s0[lab] += w
        s1[lab, 0] += w0
        s1[lab, 1] += w1
        s1[lab, 2] += w2
        s2[lab, 0] += w0 * x0
        s2[lab, 1] += w0 * x1
        s2[lab, 2] += w0 * x2
        s2[lab, 3] += w1 * x1
        s2[lab, 4] += w1 * x2
        s2[lab, 5] += w2 * x2
    origin[0], origin[1], origin[2] = o0, o1, o2
    return s0, s1, s2, origin


_PAIRS = ((0, 0, 0), (0, 1, 1), (0, 2, 2), (1, 1, 3), (1, 2, 4), (2, 2, 5))


def moments(
    labels: np.ndarray,
    pts: np.ndarray,
    wts: np.ndarray | None,
    m: int,
    select: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per label: weight sum (m,), weighted centroid (m, 3), weighted covariance (m, 3, 3)
    of the points (n, 3) with weights `wts` (None: 1 each), of only those where `select`
    (n,) is true if it is given (as if the arrays were cut to them first). From raw sums
    about one point of the cloud (so no per-point gather of the centroids; about that
    point the cancellation in E[xx] - E[x]E[x] stays far below a leaf's thickness in
    float64)."""
    if not COMPILED:
        if select is not None:
            labels, pts = labels[select], pts[select]
            wts = None if wts is None else wts[select]
        return moments_numpy(labels, pts, np.ones(len(labels)) if wts is None else wts, m)
    labels = _labels(labels, m, pts, wts, select)
    if select is not None and np.asarray(select).dtype != np.bool_:
        raise TypeError("select must be a boolean mask")
    if np.shape(pts)[1:] != (3,):
        raise ValueError("pts must be (n, 3)")
    s0, s1, s2, origin = _moment_sums(
        labels,
        np.ascontiguousarray(pts, np.float64),
        np.empty(0) if wts is None else np.ascontiguousarray(wts, np.float64),
        np.ones(len(labels), np.bool_) if select is None else np.ascontiguousarray(select),
        m,
    )
    inv = 1.0 / np.maximum(s0, 1e-300)
    mean = s1 * inv[:, None]
    cov = np.empty((m, 3, 3))
    for a, b, k in _PAIRS:
        cov[:, a, b] = cov[:, b, a] = s2[:, k] * inv - mean[:, a] * mean[:, b]
    return s0, mean + origin, cov


# --- offsets along each label's own axes -----------------------------------------------


def project_numpy(
    labels: np.ndarray, pts: np.ndarray, centre: np.ndarray, axes: tuple[np.ndarray, ...]
) -> tuple[np.ndarray, ...]:
    """`project` in numpy passes (the reference)."""
    local = pts - np.take(centre, labels, 0)
    return tuple(np.einsum("ij,ij->i", local, np.take(ax, labels, 0)) for ax in axes)


@_jit
def _project(labels, pts, centre, axes):  # type: ignore[no-untyped-def]
    n = labels.shape[0]
    k = axes.shape[0]
    out = np.empty((k, n))
    for i in range(n):
        lab = labels[i]
        d0 = pts[i, 0] - centre[lab, 0]
        d1 = pts[i, 1] - centre[lab, 1]
        d2 = pts[i, 2] - centre[lab, 2]
        for j in range(k):
            out[j, i] = d0 * axes[j, lab, 0] + d1 * axes[j, lab, 1] + d2 * axes[j, lab, 2]
    return out


def project(
    labels: np.ndarray, pts: np.ndarray, centre: np.ndarray, axes: tuple[np.ndarray, ...]
) -> tuple[np.ndarray, ...]:
    """Per point, its offset from its label's `centre` along each of the label's `axes`
    (each (m, 3)): one array (n,) per axis. Equal to the numpy reference to rounding
    (the dot products are summed in another order)."""
    if not COMPILED or not axes:
        return project_numpy(labels, pts, centre, axes)
    m = len(centre)
    stacked = np.ascontiguousarray(np.stack(axes), np.float64)
    if np.shape(centre) != (m, 3) or stacked.shape[1:] != (m, 3) or np.shape(pts)[1:] != (3,):
        raise ValueError("centre and axes must be (m, 3), pts (n, 3)")
    out = _project(
        _labels(labels, m, pts),
        np.ascontiguousarray(pts, np.float64),
        np.ascontiguousarray(centre, np.float64),
        stacked,
    )
    return tuple(out)


# --- the outline ellipse's normal equations ---------------------------------------------


def outline_system_numpy(
    params: np.ndarray,
    labels: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    reach: np.ndarray,
    weight: np.ndarray,
    hinge: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`outline_system` in numpy passes (the reference)."""
    m = len(params)
    pl = np.take(params, labels, 0)
    ct, st = np.cos(pl[:, 2]), np.sin(pl[:, 2])
    a, b = np.exp(pl[:, 3]), np.exp(pl[:, 4])
    big_a, big_b = a + reach, b + reach
    dx, dy = x - pl[:, 0], y - pl[:, 1]
    u, v = dx * ct + dy * st, dy * ct - dx * st
    uu, vv = u / big_a, v / big_b
    r = np.maximum(np.sqrt(uu * uu + vv * vv), 1e-9)
    res = r - 1.0
    on = ~hinge | (res > 0.0)
    res = np.where(on, res, 0.0) * weight
    jac = (
        np.stack(
            [
                (-uu * ct / big_a + vv * st / big_b) / r,
                (-uu * st / big_a - vv * ct / big_b) / r,
                (uu * v / big_a - vv * u / big_b) / r,
                -uu * uu * a / (big_a * r),
                -vv * vv * b / (big_b * r),
            ],
            1,
        )
        * (on * weight)[:, None]
    )
    cost = np.bincount(labels, res * res, m)
    jtr = np.stack([np.bincount(labels, jac[:, i] * res, m) for i in range(5)], 1)
    jtj = np.zeros((m, 5, 5))
    for i in range(5):
        for j in range(i, 5):
            jtj[:, i, j] = jtj[:, j, i] = np.bincount(labels, jac[:, i] * jac[:, j], m)
    return cost, jtj, jtr


@_jit
def _outline_system(params, labels, x, y, reach, weight, hinge):  # type: ignore[no-untyped-def]
    m = params.shape[0]
    cost = np.zeros(m)
    jtj = np.zeros((m, 5, 5))
    jtr = np.zeros((m, 5))
    jac = np.empty(5)
    for i in range(labels.shape[0]):
        lab = labels[i]
        ct = np.cos(params[lab, 2])
        st = np.sin(params[lab, 2])
        a = np.exp(params[lab, 3])
        b = np.exp(params[lab, 4])
        big_a = a + reach[i]
        big_b = b + reach[i]
        dx = x[i] - params[lab, 0]
        dy = y[i] - params[lab, 1]
        u = dx * ct + dy * st
        v = dy * ct - dx * st
        uu = u / big_a
        vv = v / big_b
        r = max(np.sqrt(uu * uu + vv * vv), 1e-9)
        res = r - 1.0
        if hinge[i] and res <= 0.0:
            continue
        w = weight[i]
        res *= w
        jac[0] = w * (-uu * ct / big_a + vv * st / big_b) / r
        jac[1] = w * (-uu * st / big_a - vv * ct / big_b) / r
        jac[2] = w * (uu * v / big_a - vv * u / big_b) / r
        jac[3] = -w * uu * uu * a / (big_a * r)
        jac[4] = -w * vv * vv * b / (big_b * r)
        cost[lab] += res * res
        for p in range(5):
            jtr[lab, p] += jac[p] * res
            for q in range(p, 5):
                jtj[lab, p, q] += jac[p] * jac[q]
    for lab in range(m):
        for p in range(5):
            for q in range(p + 1, 5):
                jtj[lab, q, p] = jtj[lab, p, q]
    return cost, jtj, jtr


def outline_system(
    params: np.ndarray,
    labels: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    reach: np.ndarray,
    weight: np.ndarray,
    hinge: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per label, the cost, J^T J (m, 5, 5) and J^T r (m, 5) of the outline ellipse
    `params` (m, 5: centre x, y, turn, log semi-axes a, b) at the samples: residual
    `weight` x (r - 1), r the sample's radius on the ellipse with semi-axes a + `reach`,
    b + `reach`; where `hinge`, only when r > 1 (a point that must lie inside). Equal to
    the numpy reference to rounding."""
    m = len(params)
    labels = _labels(labels, m, x, y, reach, weight, hinge)
    if not COMPILED:
        return outline_system_numpy(params, labels, x, y, reach, weight, hinge)
    f64 = [np.ascontiguousarray(a, np.float64) for a in (params, x, y, reach, weight)]
    return _outline_system(f64[0], labels, *f64[1:], np.ascontiguousarray(hinge, np.bool_))


# --- the curvature fits' sums ----------------------------------------------------------


def curvature_sums_numpy(
    labels: np.ndarray,
    sx: np.ndarray,
    sy: np.ndarray,
    sh: np.ndarray,
    wn: np.ndarray,
    mx: np.ndarray,
    my: np.ndarray,
    m: int,
    with_twist: bool = True,
) -> np.ndarray:
    """`curvature_sums` in numpy passes (the reference); without `with_twist`, the last
    four columns are zeros."""
    qx, qy = sx * sx - mx[labels], sy * sy - my[labels]
    wqx, wqy = wn * qx, wn * qy
    weights = [wqx * qx, wqy * qy, wqx * qy, wqx * sh, wqy * sh]
    out = np.zeros((m, 9))
    if with_twist:
        qt = sx * sy
        wqt = wn * qt
        weights += [wqx * qt, wqy * qt, wqt * qt, wqt * sh]
    for k, w in enumerate(weights):
        out[:, k] = np.bincount(labels, w, m)
    return out


@_jit
def _curvature_sums(labels, sx, sy, sh, wn, mx, my, m):  # type: ignore[no-untyped-def]
    out = np.zeros((m, 9))
    for i in range(labels.shape[0]):
        lab = labels[i]
        x, y, h, w = sx[i], sy[i], sh[i], wn[i]
        qx = x * x - mx[lab]
        qy = y * y - my[lab]
        qt = x * y
        wqx, wqy, wqt = w * qx, w * qy, w * qt
        out[lab, 0] += wqx * qx
        out[lab, 1] += wqy * qy
        out[lab, 2] += wqx * qy
        out[lab, 3] += wqx * h
        out[lab, 4] += wqy * h
        out[lab, 5] += wqx * qt
        out[lab, 6] += wqy * qt
        out[lab, 7] += wqt * qt
        out[lab, 8] += wqt * h
    return out


def curvature_sums(
    labels: np.ndarray,
    sx: np.ndarray,
    sy: np.ndarray,
    sh: np.ndarray,
    wn: np.ndarray,
    mx: np.ndarray,
    my: np.ndarray,
    m: int,
    with_twist: bool = True,
) -> np.ndarray:
    """Per label (m, 9), the weighted sums of the fits h = a x^2 + b y^2 (+ t x y) about
    each label's means `mx` of x^2 and `my` of y^2 (qx = x^2 - mx, qy = y^2 - my, qt = x y,
    weights `wn`): qx qx, qy qy, qx qy, qx h, qy h, and with `with_twist` (else zeros in
    numpy; the compiled pass sums them anyway) qx qt, qy qt, qt qt, qt h."""
    if not COMPILED:
        return curvature_sums_numpy(labels, sx, sy, sh, wn, mx, my, m, with_twist)
    if len(mx) != m or len(my) != m:
        raise ValueError(f"mx and my must have {m} entries")
    f = [np.ascontiguousarray(a, np.float64) for a in (sx, sy, sh, wn, mx, my)]
    return _curvature_sums(_labels(labels, m, sx, sy, sh, wn), *f, m)


# --- the watershed ------------------------------------------------------------------------


@_jit
def _watershed_ift(cost, markers, out):  # type: ignore[no-untyped-def]
    n = cost.shape[0]
    w = out.shape[1]
    maxval = 0
    for i in range(n):
        if cost[i] > maxval:
            maxval = np.int64(cost[i])
    first = np.full(maxval + 1, -1, np.int32)
    last = np.full(maxval + 1, -1, np.int32)
    nxt = np.full(n, -1, np.int32)
    prv = np.full(n, -1, np.int32)
    best = np.empty(n, np.int32)
    done = np.zeros(n, np.bool_)
    lab = out.reshape(-1)
    for i in range(n):
        label = markers[i]
        lab[i] = label
        if label != 0:
            best[i] = 0
            # A marker whose neighbours are all markers changes nothing when it is taken
            # from the queue (a marker's cost 0 is never bettered): it stays out of it, and
            # the others keep their order.
            if (
                (i < w or markers[i - w] != 0)
                and (i < 1 or markers[i - 1] != 0)
                and (i + 1 >= n or markers[i + 1] != 0)
                and (i + w >= n or markers[i + w] != 0)
            ):
                continue
            if first[0] < 0:
                first[0] = i
                last[0] = i
            elif label > 0:  # object markers first
                nxt[i] = first[0]
                prv[first[0]] = i
                first[0] = i
            else:  # background markers after them
                prv[i] = last[0]
                nxt[last[0]] = i
                last[0] = i
        else:
            best[i] = maxval + 1
    steps = (-w, -1, 1, w)  # the 4-neighbours in raster order
    for level in range(maxval + 1):
        while first[level] >= 0:
            v = first[level]
            first[level] = nxt[v]
            if nxt[v] >= 0:
                prv[nxt[v]] = -1
            prv[v] = -1
            nxt[v] = -1
            done[v] = True
            for step in steps:
                p = v + step
                if p < 0 or p >= n or done[p]:
                    continue
                d = np.int64(cost[p]) - np.int64(cost[v])  # (unsigned: no wrap)
                if d < 0:
                    d = -d
                top = best[v] if best[v] > d else d
                old = best[p]
                if top < old:
                    best[p] = top
                    label = lab[v]
                    lab[p] = label
                    if nxt[p] >= 0 or prv[p] >= 0:  # in a queue: out of it
                        a, b = prv[p], nxt[p]
                        if first[old] == p:
                            first[old] = b
                        if last[old] == p:
                            last[old] = a
                        if a >= 0:
                            nxt[a] = b
                        if b >= 0:
                            prv[b] = a
                    if label < 0:
                        prv[p] = last[top]
                        nxt[p] = -1
                        if last[top] >= 0:
                            nxt[last[top]] = p
                        last[top] = p
                        if first[top] < 0:
                            first[top] = p
                    else:
                        nxt[p] = first[top]
                        prv[p] = -1
                        if first[top] >= 0:
                            prv[first[top]] = p
                        first[top] = p
                        if last[top] < 0:
                            last[top] = p
    return out


def watershed_ift(cost: np.ndarray, markers: np.ndarray) -> np.ndarray:
    """`scipy.ndimage.watershed_ift(cost, markers)` on a 2-D image with its default
    4-connectivity, step for step (the same bucket queue, the same order within a bucket,
    the same neighbour test on the flat index, so the same labels wherever scipy's
    implementation is the one in scipy/ndimage/src/ni_measure.c), in one compiled pass:
    several times quicker than scipy's. `cost` uint8 or uint16; the labels come back in
    the dtype of `markers`."""
    cost = np.asarray(cost)
    markers = np.asarray(markers)
    if not COMPILED or cost.ndim != 2 or cost.shape != markers.shape:
        from scipy import ndimage

        return ndimage.watershed_ift(cost, markers)
    if cost.dtype not in (np.uint8, np.uint16):
        raise TypeError("only 8 and 16 unsigned inputs are supported")
    if cost.size >= 2**31:  # the queue's links are int32
        raise ValueError(f"an image of {cost.size} pixels is too large")
    if markers.dtype.itemsize > 4 and markers.size:
        info = np.iinfo(np.int32)
        if int(markers.max()) > info.max or int(markers.min()) < info.min:
            from scipy import ndimage

            return ndimage.watershed_ift(cost, markers)
    # (the cost in its own type and the markers as int32, as the detector's are: no
    # widened copies of its images, and one compiled form per cost type)
    out = np.empty(cost.shape, np.int32)
    _watershed_ift(
        np.ascontiguousarray(cost).reshape(-1),
        np.ascontiguousarray(markers, np.int32).reshape(-1),
        out,
    )
    return out if markers.dtype == np.int32 else out.astype(markers.dtype)


# --- connected components ----------------------------------------------------------------


@_jit
def _find(parent, i):  # type: ignore[no-untyped-def]
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@_jit
def _label4(mask, out):  # type: ignore[no-untyped-def]
    h, w = mask.shape
    parent = np.empty(h * w // 2 + 2, np.int32)  # (at most one new label per two pixels)
    n = 0
    for r in range(h):
        for c in range(w):
            if not mask[r, c]:
                out[r, c] = 0
                continue
            up = out[r - 1, c] if r > 0 else 0
            left = out[r, c - 1] if c > 0 else 0
            if up == 0 and left == 0:
                n += 1
                parent[n] = n
                out[r, c] = n
            elif up == 0 or left == 0 or up == left:
                out[r, c] = up if left == 0 else left
            else:
                a = _find(parent, up)
                b = _find(parent, left)
                if a < b:
                    parent[b] = a
                elif b < a:
                    parent[a] = b
                out[r, c] = left
    # each set's root is its smallest label, the first its raster scan met: numbered in
    # that order, the components come out as scipy numbers them
    final = np.zeros(n + 1, np.int32)
    k = 0
    for i in range(1, n + 1):
        root = _find(parent, i)
        if root == i:
            k += 1
            final[i] = k
        else:
            final[i] = final[root]
    for r in range(h):
        for c in range(w):
            out[r, c] = final[out[r, c]]
    return k


def label4(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """`scipy.ndimage.label(mask)` of a 2-D mask (4-connectivity, its default): int32
    labels numbered in the raster order of each component's first pixel, and their
    count; by union-find in one compiled pass and a relabelling."""
    mask = np.asarray(mask, bool)
    if not COMPILED or mask.ndim != 2 or mask.size >= 2**31:
        from scipy import ndimage

        labels, n = ndimage.label(mask)
        return labels, int(n)
    out = np.empty(mask.shape, np.int32)
    n = _label4(np.ascontiguousarray(mask), out)
    return out, int(n)


# --- the pixels a seed reaches ----------------------------------------------------------


@_jit
def _seed_reach(labels, start, w, reached):  # type: ignore[no-untyped-def]
    n = labels.shape[0]
    stack = np.empty(n, np.int64)
    top = 0
    for i in range(n):
        if start[i] and labels[i] != 0:
            reached[i] = True
            stack[top] = i
            top += 1
    while top > 0:
        top -= 1
        v = stack[top]
        lab = labels[v]
        c = v % w
        for k in range(4):
            if k == 0:
                p = v - w
            elif k == 1:
                p = v - 1 if c > 0 else -1  # not across the image's side
            elif k == 2:
                p = v + 1 if c < w - 1 else -1
            else:
                p = v + w
            if p < 0 or p >= n or reached[p] or labels[p] != lab:
                continue
            reached[p] = True
            stack[top] = p
            top += 1
    return reached


def seed_reach(labels: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Per pixel of a 2-D label image (0 = none): whether a path of 4-neighbours that all
    hold its label joins it to a pixel of `start` (bool, same shape) with that label."""
    labels = np.asarray(labels)
    start = np.asarray(start, bool)
    if labels.ndim != 2 or start.shape != labels.shape:
        raise ValueError("labels and start must be 2-D images of one shape")
    if not np.issubdtype(labels.dtype, np.integer):
        raise TypeError(f"labels must be integers, got {labels.dtype}")
    h, w = labels.shape
    if COMPILED:
        reached = np.zeros(labels.size, np.bool_)
        # (labels in their own integer type: no copy of the image to widen it)
        _seed_reach(np.ascontiguousarray(labels).reshape(-1),
                    np.ascontiguousarray(start).reshape(-1), w, reached)  # fmt: skip
        return reached.reshape(h, w)
    from scipy import sparse
    from scipy.sparse import csgraph

    flat = labels.reshape(-1)
    on = np.flatnonzero(flat)
    reached = np.zeros(labels.size, bool)
    if len(on) == 0:
        return reached.reshape(h, w)
    node = np.full(flat.size, -1, np.int64)
    node[on] = np.arange(len(on))
    r, c = np.nonzero((labels[:, 1:] == labels[:, :-1]) & (labels[:, 1:] != 0))
    a = r * w + c
    r, c = np.nonzero((labels[1:] == labels[:-1]) & (labels[1:] != 0))
    b = r * w + c
    i, j = node[np.r_[a, b]], node[np.r_[a + 1, b + w]]
    graph = sparse.coo_matrix((np.ones(len(i), np.int8), (i, j)), shape=(len(on),) * 2)
    _, comp = csgraph.connected_components(graph, directed=False)
    seeded = np.zeros(int(comp.max()) + 1, bool)
    seeded[comp[start.reshape(-1)[on]]] = True
    reached[on] = seeded[comp]
    return reached.reshape(h, w)


# --- two groups of normals (the plane split) ------------------------------------------------


def normal_sums_numpy(labels: np.ndarray, nrm: np.ndarray, m: int) -> np.ndarray:
    cols = [np.bincount(labels, minlength=m).astype(np.float64)]
    cols += [np.bincount(labels, nrm[:, j], m) for j in range(3)]
    cols += [np.bincount(labels, nrm[:, i] * nrm[:, j], m) for i in range(3) for j in range(i, 3)]
    return np.stack(cols, 1)


@_jit
def _normal_sums(labels, nrm, m):  # type: ignore[no-untyped-def]
    out = np.zeros((m, 10))
    for k in range(labels.shape[0]):
        o = out[labels[k]]
        x, y, z = nrm[k, 0], nrm[k, 1], nrm[k, 2]
        o[0] += 1.0
        o[1] += x
        o[2] += y
        o[3] += z
        o[4] += x * x
        o[5] += x * y
        o[6] += x * z
        o[7] += y * y
        o[8] += y * z
        o[9] += z * z
    return out


def normal_sums(labels: np.ndarray, nrm: np.ndarray, m: int) -> np.ndarray:
    """Per label (m, 10), of the normals `nrm` (n, 3): their count, their sums (3) and
    the sums of their products xx, xy, xz, yy, yz, zz."""
    labels = _labels(labels, m, nrm)
    if not COMPILED:
        return normal_sums_numpy(labels, nrm, m)
    return _normal_sums(labels, np.ascontiguousarray(nrm, np.float64), m)


def split_sides_numpy(
    labels: np.ndarray, nrm: np.ndarray, ref: np.ndarray, axis: np.ndarray, m: int
) -> tuple[np.ndarray, np.ndarray]:
    side = np.einsum("ij,ij->i", nrm - np.take(ref, labels, 0), np.take(axis, labels, 0)) > 0
    sums = [np.bincount(labels, side, m).astype(np.float64)]
    sums += [np.bincount(labels, nrm[:, j] * side, m) for j in range(3)]
    return side, np.stack(sums, 1)


@_jit
def _split_sides(labels, nrm, ref, axis, side, m):  # type: ignore[no-untyped-def]
    out = np.zeros((m, 4))
    for k in range(labels.shape[0]):
        i = labels[k]
        x, y, z = nrm[k, 0], nrm[k, 1], nrm[k, 2]
        d = (x - ref[i, 0]) * axis[i, 0] + (y - ref[i, 1]) * axis[i, 1]
        d += (z - ref[i, 2]) * axis[i, 2]
        side[k] = d > 0
        if d > 0:
            out[i, 0] += 1.0
            out[i, 1] += x
            out[i, 2] += y
            out[i, 3] += z
    return out


def split_sides(
    labels: np.ndarray, nrm: np.ndarray, ref: np.ndarray, axis: np.ndarray, m: int
) -> tuple[np.ndarray, np.ndarray]:
    """Each normal's side of its label's plane through `ref` (m, 3) across `axis`
    (m, 3): (n - ref) . axis > 0; and per label (m, 4) the count on that side and the
    sums of those normals."""
    labels = _labels(labels, m, nrm)
    if not COMPILED:
        return split_sides_numpy(labels, nrm, ref, axis, m)
    side = np.empty(len(labels), np.bool_)
    f = [np.ascontiguousarray(a, np.float64) for a in (nrm, ref, axis)]
    return side, _split_sides(labels, *f, side, m)


def group_fit_sums_numpy(
    labels: np.ndarray, nrm: np.ndarray, uu: np.ndarray, vv: np.ndarray, side: np.ndarray,
    a: np.ndarray, b: np.ndarray, mean: np.ndarray, inv: np.ndarray, m: int,
) -> np.ndarray:  # fmt: skip
    near = np.where(side[:, None], np.take(a, labels, 0), np.take(b, labels, 0))
    sse_two = np.bincount(labels, np.square(nrm - near).sum(axis=1), m)
    u = uu - np.take(np.bincount(labels, uu, m) * inv, labels)
    v = vv - np.take(np.bincount(labels, vv, m) * inv, labels)
    cols = [sse_two] + [np.bincount(labels, x, m) for x in (u * u, u * v, v * v)]
    cols.append(np.bincount(labels, np.square(nrm - np.take(mean, labels, 0)).sum(axis=1), m))
    cols += [np.bincount(labels, u * nrm[:, j], m) for j in range(3)]
    cols += [np.bincount(labels, v * nrm[:, j], m) for j in range(3)]
    return np.stack(cols, 1)


@_jit
def _group_fit_sums(labels, nrm, uu, vv, side, a, b, mean, inv, m):  # type: ignore[no-untyped-def]
    n = labels.shape[0]
    su = np.zeros(m)
    sv = np.zeros(m)
    for k in range(n):
        su[labels[k]] += uu[k]
        sv[labels[k]] += vv[k]
    for i in range(m):
        su[i] *= inv[i]
        sv[i] *= inv[i]
    out = np.zeros((m, 11))
    for k in range(n):
        i = labels[k]
        x, y, z = nrm[k, 0], nrm[k, 1], nrm[k, 2]
        g = a if side[k] else b
        dx, dy, dz = x - g[i, 0], y - g[i, 1], z - g[i, 2]
        out[i, 0] += dx * dx + dy * dy + dz * dz
        u = uu[k] - su[i]
        v = vv[k] - sv[i]
        out[i, 1] += u * u
        out[i, 2] += u * v
        out[i, 3] += v * v
        dx, dy, dz = x - mean[i, 0], y - mean[i, 1], z - mean[i, 2]
        out[i, 4] += dx * dx + dy * dy + dz * dz
        out[i, 5] += u * x
        out[i, 6] += u * y
        out[i, 7] += u * z
        out[i, 8] += v * x
        out[i, 9] += v * y
        out[i, 10] += v * z
    return out


def group_fit_sums(
    labels: np.ndarray, nrm: np.ndarray, uu: np.ndarray, vv: np.ndarray, side: np.ndarray,
    a: np.ndarray, b: np.ndarray, mean: np.ndarray, inv: np.ndarray, m: int,
) -> np.ndarray:  # fmt: skip
    """Per label (m, 11), for normals `nrm` at image pixels (`uu`, `vv`) in two groups
    (`side`: group `a`, else `b`, each (m, 3)) about their `mean` (m, 3): the squared
    residuals from the groups, the sums uu, uv, vv of the pixels' offsets from their
    label's mean pixel (`inv`: 1 / the label's count), the squared residuals from the
    mean, and the sums u n (3) and v n (3)."""
    labels = _labels(labels, m, nrm, uu, vv, side)
    if not COMPILED:
        return group_fit_sums_numpy(labels, nrm, uu, vv, side, a, b, mean, inv, m)
    f = [np.ascontiguousarray(x, np.float64) for x in (nrm, uu, vv)]
    g = [np.ascontiguousarray(x, np.float64) for x in (a, b, mean, inv)]
    return _group_fit_sums(labels, *f, np.ascontiguousarray(side, np.bool_), *g, m)


# --- the range and the gate -------------------------------------------------------------


def depth_in_range_numpy(
    depth: np.ndarray, lo: np.float32, hi: np.float32
) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(invalid="ignore"):
        z = np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        return z, (z >= lo) & (z <= hi)


@_jit
def _depth_in_range(depth, lo, hi, z, valid):  # type: ignore[no-untyped-def]
    h, w = depth.shape
    for r in range(h):
        for c in range(w):
            v = np.float32(depth[r, c])
            if not np.isfinite(v):
                v = np.float32(0.0)
            z[r, c] = v
            valid[r, c] = v >= lo and v <= hi


def depth_in_range(depth: np.ndarray, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """A depth image (2-D, floating point metres) as float32 with 0 for NaN and inf, and
    which of its pixels lie in [`lo`, `hi`] (compared in float32, as numpy compares a
    float32 image with a Python float)."""
    lo32, hi32 = np.float32(lo), np.float32(hi)
    if not COMPILED or depth.ndim != 2 or depth.dtype not in (np.float32, np.float64):
        return depth_in_range_numpy(depth, lo32, hi32)  # (float16 and the like)
    z = np.empty(depth.shape, np.float32)
    valid = np.empty(depth.shape, np.bool_)
    _depth_in_range(np.ascontiguousarray(depth), lo32, hi32, z, valid)
    return z, valid


def range_gate_numpy(
    z: np.ndarray, valid: np.ndarray, cutoff: np.float32, top: np.float32
) -> np.ndarray:
    gated = valid & (z > cutoff) & (z <= top)
    valid &= z <= cutoff
    z[~valid] = 0.0
    return gated


@_jit
def _range_gate(z, valid, cutoff, top, gated):  # type: ignore[no-untyped-def]
    h, w = z.shape
    for r in range(h):
        for c in range(w):
            v = z[r, c]
            ok = valid[r, c]
            gated[r, c] = ok and v > cutoff and v <= top
            ok = ok and v <= cutoff
            valid[r, c] = ok
            if not ok:
                z[r, c] = 0.0


def range_gate(z: np.ndarray, valid: np.ndarray, cutoff: float, top: float) -> np.ndarray:
    """The range gate, in place: `valid` keeps only pixels at `cutoff` or nearer and `z`
    is 0 wherever `valid` is not; returns the pixels that were valid and lay beyond the
    cutoff up to `top` (compared in float32)."""
    cut32, top32 = np.float32(cutoff), np.float32(top)
    if not COMPILED:
        return range_gate_numpy(z, valid, cut32, top32)
    if not (z.flags.c_contiguous and valid.flags.c_contiguous) or z.dtype != np.float32:
        return range_gate_numpy(z, valid, cut32, top32)  # (in place: no copies to write)
    gated = np.empty(z.shape, np.bool_)
    _range_gate(z, valid, cut32, top32, gated)
    return gated


# --- normals and edges --------------------------------------------------------------------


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


def normals_numpy(
    zs: np.ndarray, r: int, uu: np.ndarray, vv: np.ndarray, fx: np.float32, fy: np.float32
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`image_normals` in numpy passes (the reference)."""
    zu = (_shift(zs, 0, r) - _shift(zs, 0, -r)) * np.float32(1.0 / (2 * r))
    zv = (_shift(zs, r, 0) - _shift(zs, -r, 0)) * np.float32(1.0 / (2 * r))
    uu, vv = np.reshape(uu, (1, -1)), np.reshape(vv, (-1, 1))
    # Tangents of P(u, v) = z(u, v) * (uu, vv, 1): a = dP/du * fx, b = dP/dv * fy.
    ax, ay, az = zs + uu * (zu * fx), vv * (zu * fx), zu * fx
    bx, by, bz = uu * (zv * fy), zs + vv * (zv * fy), zv * fy
    nx = ay * bz - az * by
    ny = az * bx - ax * bz
    nz = ax * by - ay * bx
    inv = np.float32(-1.0) / (np.sqrt(nx * nx + ny * ny + nz * nz) + np.float32(1e-20))
    inv = np.where(nz > 0, inv, -inv)  # towards the camera: nz < 0
    return nx * inv, ny * inv, nz * inv


@_jit
def _normals(zs, r, uu, vv, fx, fy, half, tiny, nx_out, ny_out, nz_out):  # type: ignore[no-untyped-def]
    h, w = zs.shape
    zero = np.float32(0.0)
    for row in range(h):
        up, down = row - r, row + r
        for c in range(w):
            left, right = c - r, c + r
            zr = zs[row, right] if right < w else zero
            zl = zs[row, left] if left >= 0 else zero
            zd = zs[down, c] if down < h else zero
            zt = zs[up, c] if up >= 0 else zero
            z = zs[row, c]
            zu = (zr - zl) * half
            zv = (zd - zt) * half
            u, v = uu[c], vv[row]
            zuf, zvf = zu * fx, zv * fy
            ax, ay, az = z + u * zuf, v * zuf, zuf
            bx, by, bz = u * zvf, z + v * zvf, zvf
            nx = ay * bz - az * by
            ny = az * bx - ax * bz
            nz = ax * by - ay * bx
            if nx == zero and ny == zero and nz == zero:
                # no surface about it (the most of a far frame): the signed zeros times
                # the positive 1e20 the division gives, without it
                nx_out[row, c] = nx
                ny_out[row, c] = ny
                nz_out[row, c] = nz
                continue
            inv = np.float32(-1.0) / (np.sqrt(nx * nx + ny * ny + nz * nz) + tiny)
            if not nz > 0:
                inv = -inv
            nx_out[row, c] = nx * inv
            ny_out[row, c] = ny * inv
            nz_out[row, c] = nz * inv


def image_normals(
    zs: np.ndarray, r: int, uu: np.ndarray, vv: np.ndarray, fx: float, fy: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit normals (towards the camera, nz < 0) of a float32 depth image `zs` from central
    differences `r` pixels out (0 beyond the image), on the rays (uu[u], vv[v], 1) (float32
    rows); the same float32 operations in the same order as `normals_numpy`, in one
    compiled pass."""
    fx32, fy32 = np.float32(fx), np.float32(fy)
    uu = np.ascontiguousarray(uu, np.float32).reshape(-1)
    vv = np.ascontiguousarray(vv, np.float32).reshape(-1)
    if not COMPILED or zs.dtype != np.float32 or zs.ndim != 2:
        return normals_numpy(zs, r, uu, vv, fx32, fy32)
    zs = np.ascontiguousarray(zs)
    out = tuple(np.empty(zs.shape, np.float32) for _ in range(3))
    _normals(zs, r, uu, vv, fx32, fy32, np.float32(1.0 / (2 * r)), np.float32(1e-20), *out)
    return out  # type: ignore[return-value]


class EdgeTerms(NamedTuple):
    """The edge test's numbers (float32 where they meet float32 images; see `edge_mask`)."""

    window: int  # the smoothing window's side s
    fx_px: float  # the (decimated) focal length
    noise_coef: float  # sigma(z) = sqrt((z^2 * noise_coef)^2 + noise_floor) / decimation
    noise_floor: float
    decimation: int
    bend_coef: float  # a blade's own curvature per pixel footprint: 0.05 s
    min_cos: float  # the tilt's cosine is taken no smaller (tilt_power 0: no tilt term)
    tilt_power: float
    d2_sigmas: float  # the second difference's noise, in sigmas: depth_edge_sigmas 2.45 / s
    cos_edge: float  # cos(normal_edge_deg): normals across the window closer than this
    jump_sigmas: float
    jump_pixels: float
    jump_cap_px: float  # max_jump_sigma_px
    grown: bool  # the window grew past max_window_m: shifts onto no surface say nothing


def _sigma_numpy(z: np.ndarray, t: EdgeTerms) -> np.ndarray:
    noise = np.square(z) * np.float32(t.noise_coef)
    return np.sqrt(noise**2 + np.float32(t.noise_floor)) / np.float32(t.decimation)


def edge_mask_numpy(
    zs: np.ndarray,
    z: np.ndarray,
    valid: np.ndarray,
    support: np.ndarray,
    n: tuple[np.ndarray, np.ndarray, np.ndarray],
    uu: np.ndarray,
    vv: np.ndarray,
    t: EdgeTerms,
) -> tuple[np.ndarray, np.ndarray]:
    """`edge_mask` in numpy passes (the reference)."""
    s = t.window
    sig = _sigma_numpy(zs, t)
    pixel = zs / np.float32(t.fx_px)
    bend = np.float32(t.bend_coef) * pixel
    if t.tilt_power:
        nx, ny, nz = n
        uu, vv = np.reshape(uu, (1, -1)), np.reshape(vv, (-1, 1))
        cos_v = np.abs(nx * uu + ny * vv + nz) / np.sqrt(uu * uu + vv * vv + np.float32(1.0))
        bend = bend * np.maximum(cos_v, np.float32(t.min_cos)) ** np.float32(-t.tilt_power)
    d2_thr = np.float32(t.d2_sigmas) * sig + bend
    smooth = support & valid
    grown = support if t.grown else None
    step = s // 2 + 1
    for dv, du in ((0, step), (step, 0)):
        d2 = _shift(zs, dv, du) + _shift(zs, -dv, -du) - np.float32(2.0) * zs
        edge = ~(np.abs(d2) <= d2_thr)
        if grown is not None:
            edge &= _shift(grown, dv, du, False) & _shift(grown, -dv, -du, False)
        smooth &= ~edge
    # Normals across the window (curvature and creases).
    cos_t = np.float32(t.cos_edge)
    r = max(1, s // 2)
    if grown is not None:
        # a normal says something where its differences at +-r all land on a surface
        sure = grown.copy()
        for dv, du in ((0, r), (r, 0), (0, -r), (-r, 0)):
            sure &= _shift(grown, dv, du, False)
    for dv, du in ((0, r), (r, 0)):
        dot = sum(_shift(c, dv, du) * _shift(c, -dv, -du) for c in n)
        edge = ~(dot >= cos_t)
        if grown is not None:
            edge &= _shift(sure, dv, du, False) & _shift(sure, -dv, -du, False)
        smooth &= ~edge
    # Raw jumps between neighbours mark the exact edge line.
    pix_z = z / np.float32(t.fx_px)
    cap = np.float32(t.jump_cap_px) * pix_z
    sig_z = _sigma_numpy(z, t)
    jump_thr = (
        np.float32(t.jump_sigmas) * np.minimum(sig_z, cap) + np.float32(t.jump_pixels) * pix_z
    )
    jh = np.abs(z[:, 1:] - z[:, :-1]) > jump_thr[:, 1:]
    jv = np.abs(z[1:, :] - z[:-1, :]) > jump_thr[1:, :]
    smooth[:, 1:] &= ~jh
    smooth[:, :-1] &= ~jh
    smooth[1:, :] &= ~jv
    smooth[:-1, :] &= ~jv
    return smooth, jump_thr


@_jit
def _sigma32(z, coef, floor, d):  # type: ignore[no-untyped-def]
    noise = (z * z) * coef
    return np.sqrt(noise * noise + floor) / d


@_jit
def _min_nan(a, b):  # type: ignore[no-untyped-def]
    """np.minimum of two scalars (a NaN in either wins)."""
    return a if (a < b or a != a) else b


@_jit
def _sure(g, row, c, r):  # type: ignore[no-untyped-def]
    """grown at (row, c) and at its four neighbours r out (False beyond the image)."""
    h, w = g.shape
    if row < 0 or row >= h or c < 0 or c >= w or not g[row, c]:
        return False
    return (
        c + r < w and g[row, c + r] and c - r >= 0 and g[row, c - r]
        and row + r < h and g[row + r, c] and row - r >= 0 and g[row - r, c]
    )  # fmt: skip


@_jit
def _edge_mask(zs, z, valid, support, nx, ny, nz, uu, vv, s, fx, coef, floor, d, bend_coef,
               min_cos, neg_power, tilt, d2_sigmas, cos_t, js, jp, jcap, grown,
               smooth, jump_thr):  # type: ignore[no-untyped-def]  # fmt: skip
    h, w = zs.shape
    zero = np.float32(0.0)
    two = np.float32(2.0)
    one = np.float32(1.0)
    step = s // 2 + 1
    r = max(1, s // 2)
    sig_zero = _sigma32(zero, coef, floor, d)  # (the most of a far frame is no depth)
    for row in range(h):
        for c in range(w):
            zc = zs[row, c]
            ok = support[row, c] and valid[row, c]
            if ok:
                # the second differences across non-overlapping windows
                sig = _sigma32(zc, coef, floor, d)
                bend = bend_coef * (zc / fx)
                thr = d2_sigmas * sig + bend
                a = zs[row, c + step] if c + step < w else zero
                b = zs[row, c - step] if c - step >= 0 else zero
                d2u = a + b - two * zc
                a = zs[row + step, c] if row + step < h else zero
                b = zs[row - step, c] if row - step >= 0 else zero
                d2v = a + b - two * zc
                # (a grown window: a shift onto no surface says nothing)
                says_u = not grown or (
                    c + step < w and support[row, c + step]
                    and c - step >= 0 and support[row, c - step]
                )  # fmt: skip
                says_v = not grown or (
                    row + step < h and support[row + step, c]
                    and row - step >= 0 and support[row - step, c]
                )  # fmt: skip
                ok = (abs(d2u) <= thr or not says_u) and (abs(d2v) <= thr or not says_v)
                if tilt:
                    u, v = uu[c], vv[row]
                    cos_v = abs(nx[row, c] * u + ny[row, c] * v + nz[row, c]) / np.sqrt(
                        u * u + v * v + one
                    )
                    if not (cos_v >= min_cos or cos_v != cos_v):
                        cos_v = min_cos
                    # The tilt only widens the allowance where cos_v <= 1 (its power is
                    # >= 1 then): a pixel the plain allowance passes, it passes too, and
                    # the power (a slow call) is taken only for the rest.
                    if not ok or not (cos_v <= one and neg_power <= zero):
                        thr = d2_sigmas * sig + bend * cos_v**neg_power
                        ok = (abs(d2u) <= thr or not says_u) and (abs(d2v) <= thr or not says_v)
            # the normals across the window
            if ok:
                if c + r < w and c - r >= 0:
                    dot = (
                        nx[row, c + r] * nx[row, c - r]
                        + ny[row, c + r] * ny[row, c - r]
                        + nz[row, c + r] * nz[row, c - r]
                    )
                else:
                    dot = zero
                says = not grown or (
                    _sure(support, row, c + r, r) and _sure(support, row, c - r, r)
                )
                ok = dot >= cos_t or not says
            if ok:
                if row + r < h and row - r >= 0:
                    dot = (
                        nx[row + r, c] * nx[row - r, c]
                        + ny[row + r, c] * ny[row - r, c]
                        + nz[row + r, c] * nz[row - r, c]
                    )
                else:
                    dot = zero
                says = not grown or (
                    _sure(support, row + r, c, r) and _sure(support, row - r, c, r)
                )
                ok = dot >= cos_t or not says
            smooth[row, c] = ok
            # the raw jump's threshold at the raw depth
            zr = z[row, c]
            pix = zr / fx
            sig_r = sig_zero if zr == zero else _sigma32(zr, coef, floor, d)
            jump_thr[row, c] = js * _min_nan(sig_r, jcap * pix) + jp * pix
    # raw jumps between neighbours mark the exact edge line
    for row in range(h):
        for c in range(w):
            if c > 0 and abs(z[row, c] - z[row, c - 1]) > jump_thr[row, c]:
                smooth[row, c] = False
                smooth[row, c - 1] = False
            if row > 0 and abs(z[row, c] - z[row - 1, c]) > jump_thr[row, c]:
                smooth[row, c] = False
                smooth[row - 1, c] = False


def edge_mask(
    zs: np.ndarray,
    z: np.ndarray,
    valid: np.ndarray,
    support: np.ndarray,
    n: tuple[np.ndarray, np.ndarray, np.ndarray],
    uu: np.ndarray,
    vv: np.ndarray,
    t: EdgeTerms,
) -> tuple[np.ndarray, np.ndarray]:
    """(smooth, jump_thr): the pixels of `support & valid` that no edge test marks, and each
    pixel's raw depth step that is an edge (float32, from the raw depth `z`), from the
    smoothed depth `zs`, its normals `n` and the rays (uu[u], vv[v], 1). The tests: second
    differences across non-overlapping windows over their noise and a blade's own bend
    (more where it is seen obliquely), normals across the window, raw jumps between
    neighbours. In one compiled pass with the same float32 operations in the same order
    as `edge_mask_numpy` (the mask the same bit for bit where the platform's powf is
    numpy's), or in numpy."""
    uu = np.ascontiguousarray(uu, np.float32).reshape(-1)
    vv = np.ascontiguousarray(vv, np.float32).reshape(-1)
    arrays = (zs, z, *n)
    if not COMPILED or any(a.dtype != np.float32 or a.shape != zs.shape for a in arrays):
        return edge_mask_numpy(zs, z, valid, support, n, uu, vv, t)
    f32 = np.float32
    smooth = np.empty(zs.shape, np.bool_)
    jump_thr = np.empty(zs.shape, np.float32)
    c = np.ascontiguousarray
    _edge_mask(c(zs), c(z), c(valid, np.bool_), c(support, np.bool_), *(c(a) for a in n),
               uu, vv, int(t.window), f32(t.fx_px), f32(t.noise_coef), f32(t.noise_floor),
               f32(t.decimation), f32(t.bend_coef), f32(t.min_cos), f32(-t.tilt_power),
               bool(t.tilt_power), f32(t.d2_sigmas), f32(t.cos_edge), f32(t.jump_sigmas),
               f32(t.jump_pixels), f32(t.jump_cap_px), bool(t.grown),
               smooth, jump_thr)  # fmt: skip
    return smooth, jump_thr


# --- a label image's counts, depth sums and boxes -----------------------------------------


def label_stats_numpy(
    labels: np.ndarray, z: np.ndarray, m: int
) -> tuple[np.ndarray, np.ndarray, list[tuple[slice, slice] | None]]:
    """`label_stats` in numpy passes (the reference)."""
    from scipy import ndimage

    flat = labels.reshape(-1)
    counts = np.bincount(flat, minlength=m)
    zsum = np.bincount(flat, z.reshape(-1), m)
    zsum[0] = 0.0
    boxes = ndimage.find_objects(labels, m - 1)
    return counts, zsum, [None, *boxes]


@_jit
def _label_stats(labels, z, counts, zsum, box):  # type: ignore[no-untyped-def]
    h, w = labels.shape
    for lab in range(counts.shape[0]):
        box[lab, 0] = h
        box[lab, 2] = w
    zeros = 0
    for row in range(h):
        for c in range(w):
            lab = labels[row, c]
            if lab == 0:
                zeros += 1
                continue
            counts[lab] += 1
            zsum[lab] += np.float64(z[row, c])
            if box[lab, 0] == h:
                box[lab, 0] = row
            box[lab, 1] = row
            if c < box[lab, 2]:
                box[lab, 2] = c
            if c > box[lab, 3]:
                box[lab, 3] = c
    counts[0] = zeros


def label_stats(
    labels: np.ndarray, z: np.ndarray, m: int
) -> tuple[np.ndarray, np.ndarray, list[tuple[slice, slice] | None]]:
    """Per label in [0, m) of a 2-D label image: its pixel count (int64), the sum of `z`
    over its pixels (float64, summed in raster order as `np.bincount` sums; 0 for label 0,
    "no region", whose depths are not summed) and its bounding box as
    `scipy.ndimage.find_objects` gives it (None for label 0 and for a label with no
    pixel), in one compiled pass."""
    labels = np.asarray(labels)
    if not COMPILED or labels.ndim != 2 or z.shape != labels.shape:
        return label_stats_numpy(labels, z, m)
    if labels.size and (int(labels.min()) < 0 or int(labels.max()) >= m):
        raise ValueError(f"labels outside [0, {m})")
    counts = np.zeros(m, np.int64)
    zsum = np.zeros(m)
    box = np.zeros((m, 4), np.int64)
    _label_stats(np.ascontiguousarray(labels), np.ascontiguousarray(z), counts, zsum, box)
    out: list[tuple[slice, slice] | None] = [
        (slice(b[0], b[1] + 1), slice(b[2], b[3] + 1)) if n else None
        for b, n in zip(box.tolist(), counts.tolist(), strict=True)
    ]
    out[0] = None  # (find_objects has no box of label 0)
    return counts, zsum, out


# --- the box filter ------------------------------------------------------------------------


@_jit
def _box_columns(a, size, out):  # type: ignore[no-untyped-def]
    h, w = a.shape
    s1 = size // 2
    tmp = np.zeros(w)
    for ll in range(size):
        r = ll - s1
        for c in range(w):
            tmp[c] += np.float64(a[r, c]) if 0 <= r < h else 0.0
    for c in range(w):
        out[0, c] = tmp[c] / size
    for row in range(1, h):
        r2 = row - s1 + size - 1
        r1 = row - s1 - 1
        for c in range(w):
            v2 = np.float64(a[r2, c]) if r2 < h else 0.0
            v1 = np.float64(a[r1, c]) if r1 >= 0 else 0.0
            tmp[c] += v2 - v1
            out[row, c] = tmp[c] / size


@_jit
def _box_rows(a, size, out):  # type: ignore[no-untyped-def]
    h, w = a.shape
    s1 = size // 2
    for row in range(h):
        tmp = 0.0
        for ll in range(size):
            c = ll - s1
            tmp += np.float64(a[row, c]) if 0 <= c < w else 0.0
        out[row, 0] = tmp / size
        for c in range(1, w):
            c2 = c - s1 + size - 1
            c1 = c - s1 - 1
            v2 = np.float64(a[row, c2]) if c2 < w else 0.0
            v1 = np.float64(a[row, c1]) if c1 >= 0 else 0.0
            tmp += v2 - v1
            out[row, c] = tmp / size


def box_mean(image: np.ndarray, size: int) -> np.ndarray:
    """`scipy.ndimage.uniform_filter(image, size, mode="constant")` of a 2-D float32
    image, bit for bit: scipy's running sums in double (columns, then rows, through a
    float32 image between), in two compiled passes that walk the image in memory order,
    2.0-2.7x quicker (a 240 x 424 depth image, size 7, two runs: 0.34 / 0.22 ms against
    0.67 / 0.58 ms)."""
    image = np.asarray(image)
    if not COMPILED or image.ndim != 2 or image.dtype != np.float32 or min(image.shape) == 0:
        from scipy import ndimage

        return ndimage.uniform_filter(image, size, mode="constant")
    if size < 1:
        raise ValueError(f"a box of side {size}")
    image = np.ascontiguousarray(image)  # (one compiled form: views are copied)
    between = np.empty(image.shape, np.float32)
    out = np.empty(image.shape, np.float32)
    _box_columns(image, size, between)
    _box_rows(between, size, out)
    return out


# --- decimation ----------------------------------------------------------------------------


def block_stats_numpy(z: np.ndarray, d: int) -> tuple[np.ndarray, ...]:
    """`block_stats` in numpy: a pass over the image per pixel of the block."""
    h, w = z.shape[0] // d, z.shape[1] // d
    zf = z[: h * d, : w * d]
    total = np.zeros((h, w), np.float32)
    count = np.zeros((h, w), np.float32)
    hi = np.zeros((h, w), np.float32)
    lo = np.full((h, w), np.inf, np.float32)
    for i in range(d):
        for j in range(d):
            b = zf[i::d, j::d]
            total += b
            ok = b > 0
            count += ok
            np.maximum(hi, b, out=hi)
            np.minimum(lo, b, out=lo, where=ok)
    return total, count, hi, lo


@_jit
def _block_stats(z, d, total, count, hi, lo):  # type: ignore[no-untyped-def]
    h, w = total.shape
    total[:] = 0.0
    count[:] = 0.0
    hi[:] = 0.0
    lo[:] = np.inf
    for r in range(h):  # a row of blocks, its image rows in turn: each read in order
        t, n, top, low = total[r], count[r], hi[r], lo[r]
        for i in range(d):
            row = z[r * d + i]
            for c in range(w):
                for j in range(d):
                    v = row[c * d + j]
                    t[c] += v
                    ok = v > 0
                    n[c] += np.float32(1.0) if ok else np.float32(0.0)
                    top[c] = max(top[c], v)
                    low[c] = min(low[c], v if ok else np.float32(np.inf))


def block_stats(z: np.ndarray, d: int) -> tuple[np.ndarray, ...]:
    """Per d x d block of the depth image `z` (float32 metres, 0 = invalid; its last rows
    and columns short of a block left out): the sum of its depths, the count of the valid
    ones, the highest depth (0 where none is valid) and the lowest valid one (inf where
    none), each (h // d, w // d) float32, the sums in the same order as the numpy passes
    (so bit for bit the same)."""
    z = np.asarray(z)
    if z.ndim != 2 or z.dtype != np.float32 or d < 1:
        raise ValueError("block_stats takes a 2-D float32 image and a block side >= 1")
    if not COMPILED:
        return block_stats_numpy(z, d)
    shape = (z.shape[0] // d, z.shape[1] // d)
    out = tuple(np.empty(shape, np.float32) for _ in range(4))
    _block_stats(np.ascontiguousarray(z), d, *out)
    return out


def block_pixels_numpy(
    labels: np.ndarray, rows: np.ndarray, cols: np.ndarray, d: int, valid: np.ndarray,
    width: int, origin: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """`block_pixels` in numpy: every block's d x d offsets as (n, d^2) index arrays."""
    wc = valid.shape[1]
    oi, oj = np.divmod(np.arange(d * d), d)
    crop = ((rows * d) * wc + cols * d)[:, None] + (oi * wc + oj)[None, :]
    v0, u0 = origin
    flat = ((rows * d + v0) * width + (cols * d + u0))[:, None] + (oi * width + oj)[None, :]
    ok = valid.reshape(-1)[crop.reshape(-1)]
    return np.repeat(labels, d * d)[ok], flat.reshape(-1)[ok]


@_jit
def _block_pixels(labels, rows, cols, d, valid, width, v0, u0, out_lab, out_flat):  # type: ignore[no-untyped-def]
    k = 0
    for t in range(labels.shape[0]):
        r0 = rows[t] * d
        c0 = cols[t] * d
        for i in range(d):
            for j in range(d):
                if valid[r0 + i, c0 + j]:
                    out_lab[k] = labels[t]
                    out_flat[k] = (r0 + i + v0) * width + c0 + j + u0
                    k += 1
    return k


def block_pixels(
    labels: np.ndarray, rows: np.ndarray, cols: np.ndarray, d: int, valid: np.ndarray,
    width: int, origin: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The full-resolution pixels under decimated ones: for each decimated pixel (`rows`,
    `cols`, with its `labels`), the pixels of its d x d block that `valid` (the crop's
    full-resolution mask) marks, as their labels and their flat indices into an image
    `width` pixels wide whose crop starts at `origin` (row, column); in the order of the
    decimated pixels, each block's pixels in raster order."""
    labels = np.ascontiguousarray(labels, np.int64)
    rows = np.ascontiguousarray(rows, np.int64)
    cols = np.ascontiguousarray(cols, np.int64)
    valid = np.ascontiguousarray(valid, np.bool_)
    if not (len(labels) == len(rows) == len(cols)) or valid.ndim != 2:
        raise ValueError("labels, rows and cols differ in length, or valid is not 2-D")
    if len(rows) and (
        rows.min() < 0 or cols.min() < 0
        or (rows.max() + 1) * d > valid.shape[0] or (cols.max() + 1) * d > valid.shape[1]
    ):  # fmt: skip
        raise ValueError("a block lies outside the valid mask")
    if not COMPILED:
        return block_pixels_numpy(labels, rows, cols, d, valid, width, origin)
    out_lab = np.empty(len(labels) * d * d, np.int64)
    out_flat = np.empty(len(labels) * d * d, np.int64)
    k = _block_pixels(labels, rows, cols, d, valid, width, origin[0], origin[1], out_lab, out_flat)
    return out_lab[:k], out_flat[:k]


_warm = False


def warm_up() -> None:
    """Compile (or load from Numba's cache) every kernel for the types the detector
    passes, once per process: a detector's first frame then takes as long as any other
    (cold, the compilation takes about 10 s on this project's 2-core machine, 9.5 s
    measured with an empty `NUMBA_CACHE_DIR`; cached, about 0.3 s)."""
    global _warm, COMPILED
    if _warm or not COMPILED:
        return
    try:
        _compile_all()
    except Exception as exc:  # a numba that cannot compile here: numpy, said once
        log.warning("perception kernels run in numpy: numba failed to compile them (%s)", exc)
        COMPILED = False
    _warm = True


def _compile_all() -> None:
    labels = np.array([0, 1, 1], np.int64)
    pts = np.arange(9.0).reshape(3, 3)
    moments(labels, pts, None, 2, select=np.ones(3, bool))
    moments(labels, pts, np.ones(3), 2)
    axes = np.eye(3)[:2]
    project(labels, pts, pts[:2], (axes, axes, axes))
    curvature_sums(labels, *pts.T, np.ones(3), np.ones(2), np.ones(2), 2)
    ones = np.ones(3)
    outline_system(np.zeros((2, 5)), labels, *pts[:, :3].T, ones, np.zeros(3, bool))
    seed_reach(np.array([[1, 0], [1, 2]], np.int32), np.array([[1, 0], [0, 0]], bool))
    cost = np.zeros((2, 2), np.uint8)
    watershed_ift(cost, np.array([[1, 0], [0, 0]], np.int32))  # (any markers: as int32)
    block_stats(np.ones((4, 4), np.float32), 2)
    label4(np.array([[1, 0], [1, 1]], bool))
    box_mean(np.ones((4, 4), np.float32), 3)
    for dtype in (np.float32, np.float64):
        z, valid = depth_in_range(np.ones((2, 2), dtype), 0.1, 2.0)
    range_gate(z, valid, 1.5, 1.6)
    normal_sums(labels, pts, 2)
    side, _ = split_sides(labels, pts, pts[:2], pts[:2], 2)
    group_fit_sums(labels, pts, ones, ones, side, pts[:2], pts[:2], pts[:2], np.ones(2), 2)
    block_pixels(labels, labels, labels, 2, np.ones((4, 4), bool), 8, (0, 0))
    label_stats(np.array([[0, 1], [2, 1]], np.int32), np.ones((2, 2), np.float32), 3)
    zs = np.ones((4, 4), np.float32)
    normals = image_normals(zs, 1, np.zeros(4, np.float32), np.zeros(4, np.float32), 1.0, 1.0)
    terms = EdgeTerms(3, 1.0, 1.0, 1.0, 1, 0.15, 0.3, 2.0, 4.0, 0.9, 6.0, 3.0, 1.0, True)
    flags = np.ones((4, 4), bool)
    edge_mask(zs, zs, flags, flags, normals, np.zeros(4), np.zeros(4), terms)
