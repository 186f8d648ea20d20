"""How much of a detected blade's outline lies under something nearer (pure numpy).

A blade whose outline runs along a nearer leaf or branch may go on under it: what was
seen is part of the leaf, and its size, midrib and stem point are those of the part. On
the demo's first views (seeds 11-30), 10 of the 13 leaves the robot captured had no
nearer surface along their outline, and most of the attempts that failed did (the
blade was longer or turned otherwise than it looked, or its stem was hidden).

For each pixel on a blade's outline (a 4-neighbour is not of the blade) and each of 8
directions, the pixel `ring_px` further out is a sample when it is not of the blade;
the sample is *nearer* when its depth is valid and less than the outline pixel's by more
than `nearer_m` (5 mm) plus three times the stereo noise at that depth (6 mm in all at
0.3 m, 16 mm at 1 m), and *unseen* when it lies outside the image or in the invalid run
that starts a row, within the D435's left band (u < fx * baseline / z: about 85 px at
0.25 m). The fraction of nearer or unseen samples is the blade's hidden outline: a leaf
cut off by the frame may go on past it, as one under a neighbour does. Where the detector
split one region into several leaves (`Detection.region`), a sample on another part of
the same region counts as hidden too: the seam between them was told from their tilt,
not seen as an edge, so neither part's outline is known there.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: The D435's stereo figures (FACTS.md): RMS depth noise ~ z^2 * subpixel / (fx * baseline).
SUBPIXEL = 0.08
BASELINE_M = 0.050


def stereo_sigma_m(z_m: np.ndarray, fx_px: float) -> np.ndarray:
    """The RMS depth noise of a stereo depth z (0.24 mm at 0.25 m, 3.8 mm at 1 m)."""
    return np.square(z_m) * (SUBPIXEL / (fx_px * BASELINE_M))


_DIRECTIONS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)])


def label_edges(lab: np.ndarray) -> np.ndarray:
    """Pixels of a label image with a 4-neighbour of another label (the image border
    does not count)."""
    edge = np.zeros(lab.shape, bool)
    across = lab[:-1] != lab[1:]
    edge[:-1] |= across
    edge[1:] |= across
    along = lab[:, :-1] != lab[:, 1:]
    edge[:, :-1] |= along
    edge[:, 1:] |= along
    return edge


def hidden_outline(
    depth_m: np.ndarray,
    blades: Sequence[np.ndarray | None],
    *,
    ring_px: int = 3,
    nearer_m: float = 0.005,
    noise_sigmas: float = 3.0,
    fx_px: float = 424.0,
    regions: Sequence[int] | None = None,
) -> list[float | None]:
    """Per blade (flat pixel indices into `depth_m`, or None), the fraction of its
    outline samples that see a nearer surface; None for a blade without pixels. A
    surface is nearer by more than `nearer_m` plus `noise_sigmas` times the stereo depth
    noise at the outline pixel's depth (`stereo_sigma_m`, with the camera's `fx_px`).
    Blades with the same nonzero `regions` entry are parts of one region the detector
    split: a sample on another part of it counts as hidden too (the seam is no seen edge
    of either part)."""
    h, w = depth_m.shape
    label = np.full(h * w, -1, np.int32)
    out: list[float | None] = [None] * len(blades)
    sizes = np.zeros(len(blades), np.int64)
    for i, idx in enumerate(blades):
        if idx is None or len(idx) == 0:
            continue
        idx = np.asarray(idx, dtype=np.int64)
        if idx.min() < 0 or idx.max() >= h * w:
            raise ValueError(f"blade {i}: pixel indices outside the {h} x {w} image")
        label[idx] = i
        sizes[i] = len(idx)
    if not sizes.any():
        return out
    lab = label.reshape(h, w)
    # outline: blade pixels with a 4-neighbour of another label (the image border counts)
    edge = label_edges(lab)
    edge[[0, -1], :] = True
    edge[:, [0, -1]] = True
    edge &= lab >= 0
    flat = np.flatnonzero(edge)
    rows, cols = np.divmod(flat, w)
    own = label[flat]
    z_own = depth_m.reshape(-1)[flat]
    # the band is at most fx * baseline / z wide (at the outline's depth): an invalid run
    # wider than that (sky, out of range) is not the band
    band_px = fx_px * BASELINE_M / np.maximum(z_own, 1e-3)
    z = z_own - (nearer_m + noise_sigmas * stereo_sigma_m(z_own, fx_px)).astype(np.float32)
    depth_flat = depth_m.reshape(-1)
    n = len(blades)
    samples = np.zeros(n)
    nearer = np.zeros(n)
    valid = depth_m > 0
    # each row's first valid column: what lies left of it is the band (or all of a row
    # without a valid pixel)
    band_end = np.where(valid.any(axis=1), np.argmax(valid, axis=1), w)
    row_ok = {d: (rows + d >= 0) & (rows + d < h) for d in (-ring_px, 0, ring_px)}
    col_ok = {d: (cols + d >= 0) & (cols + d < w) for d in (-ring_px, 0, ring_px)}
    region = np.zeros(n + 1, np.int64)  # per blade (and -1: none, at the end)
    if regions is not None:
        if len(regions) != n:
            raise ValueError(f"{len(regions)} regions for {n} blades")
        region[:n] = np.asarray(regions, dtype=np.int64)
    own_region = region[own]
    for dv, du in _DIRECTIONS * ring_px:
        inside = row_ok[dv] & col_ok[du]
        q = np.clip(flat + (dv * w + du), 0, h * w - 1)
        other = ~inside | (label[q] != own)
        seam = other & inside & (own_region > 0) & (region[label[q]] == own_region)
        zq = depth_flat[q]
        in_band = (
            inside & (cols + du < band_end[np.clip(rows + dv, 0, h - 1)]) & (cols + du < band_px)
        )
        samples += np.bincount(own, other, n)
        nearer += np.bincount(own, other & (~inside | in_band | seam | ((zq > 0) & (zq < z))), n)
    for i in np.flatnonzero(sizes):
        out[i] = float(nearer[i] / samples[i]) if samples[i] else 0.0
    return out
