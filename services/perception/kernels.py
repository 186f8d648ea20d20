"""Per-label sums over the pixels of a depth image's regions, the watershed and the
pixels its seeds reach, in one compiled pass each.

The default detector's fit (`leafseg`) reduces every region's points to a few sums: the
weighted moments of the points, their offsets along a region's own axes, the normal
equations of the curvature fits. In numpy each sum is a pass of its own (`np.bincount`,
with a weight array built first), some forty passes over all region pixels a frame.
Here each kernel makes one pass, compiled by Numba where it is installed (`numba`, in
the `perception` extra); where it is not, the numpy passes (and scipy's watershed) run
instead. The answers are the same either way: the moments, the curvature sums and the
watershed's labels bit for bit (the sums are taken in the same order), the projections
to rounding (their dot products are not); the tests hold each kernel to its reference.
With them the detector ran 1.31-1.33x quicker on the demo's home-view frames (full
resolution, one core), and 1.16-1.21x on the perception bench's indoor and outdoor scenes.

Labels are int64 in [0, m); label 0 is "no region" and is summed like any other.
"""

from __future__ import annotations

import logging
import os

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
            maxval = cost[i]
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
                d = cost[p] - cost[v]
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
    out = np.empty(cost.shape, markers.dtype)
    _watershed_ift(
        np.ascontiguousarray(cost).reshape(-1).astype(np.int32),
        np.ascontiguousarray(markers).reshape(-1).astype(np.int64),
        out,
    )
    return out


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


_warm = False


def warm_up() -> None:
    """Compile (or load from Numba's cache) every kernel for the types the detector
    passes, once per process: a detector's first frame then takes as long as any other
    (cold, the compilation takes about 5 s on this project's 2-core machine; cached,
    about 0.3 s)."""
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
    for dtype in (np.int32, np.int16):
        watershed_ift(cost, np.array([[1, 0], [0, 0]], dtype))
