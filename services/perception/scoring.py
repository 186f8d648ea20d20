"""Scoring leaf detections against known leaves (simulation truth), in the camera frame.

A detection is matched to the leaf most of its pixels show (`leaf_id` image, when both
are known), else to the nearest leaf centre within `max_distance_m`; each leaf takes at
most one detection (the one with most overlap, or the nearest) and any further
detection of it counts against precision. Recall counts only the leaves that are
"visible": at least `min_visible` of the blade seen (default 0.5, as issue 3 asks).
Precision counts a detection as right when it lies on any leaf, visible or not, since a
correct detection of a mostly hidden leaf is not a false one.

Errors, over the matched visible leaves: position (blade centroid) per axis and
Euclidean; the angle between normals (the truth normal turned towards the camera);
the angle between midribs (stem to tip, so a reversed midrib counts 180 deg); the
distance between stem points.

Recall is also split by the view: the angle between the blade's normal and the line of
sight to its centre (`VIEW_BINS_DEG`). A blade seen edge-on is all in view but shows as a
strip a few pixels wide; the split says how much of the recall such blades cost. It is
split by the depth of the blade's centre too (`DEPTH_BINS_M`): outdoors, the noise at 1.5
m is 6x that at 0.6 m.

With the `leaf_id` image, each false detection is also given what it mostly shows
(`FALSE_KINDS`): a leaf another detection was matched to ("duplicate": a fragment of a
blade split by an occluder, or a piece of it cut off), wood ("branch"), what lies behind
the canopy ("background"), no one thing over half of its pixels ("mixed": two blades, or a
blade and a branch, as one region), or none of these ("other": mostly pixels of nothing,
or of a leaf not scored). The midrib's error is also split into reversed midribs (stem
and tip swapped, over 90 deg: a flip costs 180 deg of the mean) and the rest.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .types import Detection

#: Upper edges of the view-angle bins (deg) of `Score.summary`'s recall_view_<lo>_<hi>
#: and visible_view_<lo>_<hi>.
VIEW_BINS_DEG = (60.0, 75.0, 90.0)
#: Upper edges of the depth bins (m, the blade centre's z) of recall_depth_<lo>_<hi> and
#: visible_depth_<lo>_<hi>; the last takes everything beyond.
DEPTH_BINS_M = (0.5, 1.0, 1.3, 10.0)
#: What a false detection mostly shows (see the module docs), in the order the bench prints.
FALSE_KINDS = ("duplicate", "branch", "background", "mixed", "other")
#: The renderer's labels in the `leaf_id` image for what is no leaf
#: (`services/world/render.py`: LABEL_BRANCH, LABEL_BACKGROUND).
LABEL_BRANCH = -2
LABEL_BACKGROUND = -3


def view_angle_deg(leaf: TruthLeaf) -> float:
    """The angle between the blade's normal (either side) and the line of sight to it."""
    ray = np.asarray(leaf.centre_m, dtype=float)
    norm = float(np.linalg.norm(ray)) * float(np.linalg.norm(leaf.normal))
    if norm < 1e-12:
        return 0.0
    return float(np.degrees(np.arccos(min(1.0, abs(float(ray @ leaf.normal)) / norm))))


def view_bins() -> list[tuple[float, float, str]]:
    """(lo, hi, key suffix) per view-angle bin: `Score.summary` has recall_view_<suffix>
    and visible_view_<suffix>."""
    edges = (0.0, *VIEW_BINS_DEG)
    return [(lo, hi, f"{lo:.0f}_{hi:.0f}") for lo, hi in itertools.pairwise(edges)]


def depth_bins() -> list[tuple[float, float, str]]:
    """(lo, hi, key suffix) per depth bin (m): `Score.summary` has recall_depth_<suffix>
    and visible_depth_<suffix>, the suffix in cm (depth_50_100: 0.5-1.0 m)."""
    edges = (0.0, *DEPTH_BINS_M)
    return [(lo, hi, f"{lo * 100:.0f}_{hi * 100:.0f}") for lo, hi in itertools.pairwise(edges)]


def _bin_index(value: float, tops: Sequence[float]) -> int:
    """The first bin whose upper edge lies above `value`; the last bin takes the rest."""
    return next((i for i, top in enumerate(tops) if value < top), len(tops) - 1)


def _depth_bin(leaf: TruthLeaf) -> int:
    return _bin_index(float(leaf.centre_m[2]), DEPTH_BINS_M)


def _view_bin(leaf: TruthLeaf) -> int:
    return _bin_index(view_angle_deg(leaf), VIEW_BINS_DEG)


@dataclass(frozen=True)
class TruthLeaf:
    """One known leaf in the camera frame. `visible` is the fraction of its blade seen."""

    leaf_id: int
    centre_m: np.ndarray
    normal: np.ndarray
    axis: np.ndarray
    stem_m: np.ndarray
    length_m: float
    width_m: float
    visible: float


@dataclass
class FrameScore:
    """The outcome of one frame; `Score.add` sums them."""

    visible_leaves: int = 0
    found_visible: int = 0
    detections: int = 0
    correct_detections: int = 0
    position_err_m: list[np.ndarray] = field(default_factory=list)  # (dx, dy, dz) each
    normal_err_deg: list[float] = field(default_factory=list)
    midrib_err_deg: list[float] = field(default_factory=list)
    stem_err_m: list[float] = field(default_factory=list)
    matches: dict[int, int] = field(default_factory=dict)  # detection index -> leaf id
    # unmatched detection index -> what it mostly shows (FALSE_KINDS); only with pixels
    false_kinds: dict[int, str] = field(default_factory=dict)
    # visible leaves and those found, per view-angle bin (VIEW_BINS_DEG)
    visible_by_view: list[int] = field(default_factory=lambda: [0] * len(VIEW_BINS_DEG))
    found_by_view: list[int] = field(default_factory=lambda: [0] * len(VIEW_BINS_DEG))
    # ... and per depth bin (DEPTH_BINS_M)
    visible_by_depth: list[int] = field(default_factory=lambda: [0] * len(DEPTH_BINS_M))
    found_by_depth: list[int] = field(default_factory=lambda: [0] * len(DEPTH_BINS_M))


def _angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    nu, nv = np.linalg.norm(u), np.linalg.norm(v)
    if nu < 1e-12 or nv < 1e-12:
        return 180.0
    return float(np.degrees(np.arccos(np.clip(np.dot(u, v) / (nu * nv), -1.0, 1.0))))


def _match_by_pixels(
    detections: Sequence[Detection], leaf_id_image: np.ndarray, known: set[int]
) -> dict[int, int]:
    flat = np.asarray(leaf_id_image).reshape(-1)
    candidates: list[tuple[int, int, int]] = []  # (overlap, detection, leaf)
    for i, d in enumerate(detections):
        if d.pixel_indices is None or len(d.pixel_indices) == 0:
            continue
        labels = flat[d.pixel_indices]
        labels = labels[labels >= 0]
        if labels.size == 0:
            continue
        ids, counts = np.unique(labels, return_counts=True)
        best = int(np.argmax(counts))
        # The leaf must make up at least half of the detection's pixels.
        if counts[best] * 2 >= len(d.pixel_indices) and int(ids[best]) in known:
            candidates.append((int(counts[best]), i, int(ids[best])))
    return _greedy(candidates, reverse=True)


def _false_kinds(
    detections: Sequence[Detection], matches: dict[int, int], leaf_id_image: np.ndarray
) -> dict[int, str]:
    """What each unmatched detection mostly shows: the label of over half of its pixels."""
    flat = np.asarray(leaf_id_image).reshape(-1)
    matched = set(matches.values())
    out: dict[int, str] = {}
    for i, d in enumerate(detections):
        if i in matches:
            continue
        pixels = d.pixel_indices
        pixels = None if pixels is None else pixels[(pixels >= 0) & (pixels < flat.size)]
        if pixels is None or len(pixels) == 0:
            out[i] = "other"
            continue
        ids, counts = np.unique(flat[pixels], return_counts=True)
        best = int(np.argmax(counts))
        top = int(ids[best])
        if counts[best] * 2 < len(pixels):
            out[i] = "mixed"
        elif top in matched:
            out[i] = "duplicate"
        elif top == LABEL_BRANCH:
            out[i] = "branch"
        elif top == LABEL_BACKGROUND:
            out[i] = "background"
        else:
            out[i] = "other"
    return out


def _match_by_distance(
    detections: Sequence[Detection], leaves: Sequence[TruthLeaf], max_distance_m: float
) -> dict[int, int]:
    candidates: list[tuple[float, int, int]] = []
    for i, d in enumerate(detections):
        for leaf in leaves:
            dist = float(np.linalg.norm(d.position_m - leaf.centre_m))
            if dist <= max(max_distance_m, 0.25 * leaf.length_m):
                candidates.append((dist, i, leaf.leaf_id))
    return _greedy(candidates, reverse=False)


def _greedy(candidates: list, *, reverse: bool) -> dict[int, int]:
    candidates.sort(key=lambda c: c[0], reverse=reverse)
    taken_det: set[int] = set()
    taken_leaf: set[int] = set()
    out: dict[int, int] = {}
    for _, i, leaf_id in candidates:
        if i in taken_det or leaf_id in taken_leaf:
            continue
        out[i] = leaf_id
        taken_det.add(i)
        taken_leaf.add(leaf_id)
    return out


def score_frame(
    detections: Sequence[Detection],
    leaves: Sequence[TruthLeaf],
    *,
    leaf_id_image: np.ndarray | None = None,
    min_visible: float = 0.5,
    max_distance_m: float = 0.02,
) -> FrameScore:
    """Match and score one frame's detections (see the module docs)."""
    by_id = {leaf.leaf_id: leaf for leaf in leaves}
    if leaf_id_image is not None:
        matches = _match_by_pixels(detections, leaf_id_image, set(by_id))
    else:
        matches = _match_by_distance(detections, leaves, max_distance_m)
    out = FrameScore(detections=len(detections), correct_detections=len(matches))
    out.matches = matches
    if leaf_id_image is not None:
        out.false_kinds = _false_kinds(detections, matches, leaf_id_image)
    out.visible_leaves = sum(1 for leaf in leaves if leaf.visible >= min_visible)
    for leaf in leaves:
        if leaf.visible >= min_visible:
            out.visible_by_view[_view_bin(leaf)] += 1
            out.visible_by_depth[_depth_bin(leaf)] += 1
    for i, leaf_id in matches.items():
        leaf = by_id[leaf_id]
        if leaf.visible < min_visible:
            continue
        d = detections[i]
        out.found_visible += 1
        out.found_by_view[_view_bin(leaf)] += 1
        out.found_by_depth[_depth_bin(leaf)] += 1
        out.position_err_m.append(np.abs(np.asarray(d.position_m) - leaf.centre_m))
        normal = leaf.normal if np.dot(leaf.normal, -leaf.centre_m) >= 0 else -leaf.normal
        out.normal_err_deg.append(_angle_deg(d.normal, normal))
        out.midrib_err_deg.append(_angle_deg(d.midrib, leaf.axis))
        if d.stem_m is not None:
            out.stem_err_m.append(float(np.linalg.norm(np.asarray(d.stem_m) - leaf.stem_m)))
    return out


@dataclass
class Score:
    """Sums of `FrameScore`s and the figures the bench prints."""

    frames: list[FrameScore] = field(default_factory=list)

    def add(self, frame: FrameScore) -> None:
        self.frames.append(frame)

    def summary(self) -> dict[str, float]:
        visible = sum(f.visible_leaves for f in self.frames)
        found = sum(f.found_visible for f in self.frames)
        dets = sum(f.detections for f in self.frames)
        correct = sum(f.correct_detections for f in self.frames)
        pos = [e for f in self.frames for e in f.position_err_m]
        pos_arr = np.array(pos).reshape(-1, 3) * 1e3
        normal = [e for f in self.frames for e in f.normal_err_deg]
        midrib = [e for f in self.frames for e in f.midrib_err_deg]
        stem = [e * 1e3 for f in self.frames for e in f.stem_err_m]
        unflipped = [e for e in midrib if e <= 90.0]
        kinds = [k for f in self.frames for k in f.false_kinds.values()]

        def mean(values: Sequence[float] | np.ndarray) -> float:
            return float(np.mean(values)) if len(values) else float("nan")

        return {
            "visible": float(visible),
            "recall": found / visible if visible else float("nan"),
            "precision": correct / dets if dets else float("nan"),
            "detections": float(dets),
            "dx_mm": mean(pos_arr[:, 0]),
            "dy_mm": mean(pos_arr[:, 1]),
            "dz_mm": mean(pos_arr[:, 2]),
            "pos_mm": mean(np.linalg.norm(pos_arr, axis=1)),
            "normal_deg": mean(normal),
            "midrib_deg": mean(midrib),
            "midrib_median_deg": float(np.median(midrib)) if midrib else float("nan"),
            # reversed midribs (over 90 deg) and the error of the rest
            "midrib_flips": (len(midrib) - len(unflipped)) / len(midrib)
            if midrib
            else float("nan"),
            "midrib_unflipped_deg": mean(unflipped),
            "midrib_unflipped_median_deg": float(np.median(unflipped))
            if unflipped
            else float("nan"),
            # false detections by what they show (with the leaf_id image only)
            **{f"false_{k}": float(kinds.count(k)) for k in FALSE_KINDS},
            "stem_median_mm": float(np.median(stem)) if stem else float("nan"),
            "stem_found": len(stem) / found if found else float("nan"),
            **self._by_bin("view", view_bins()),
            **self._by_bin("depth", depth_bins()),
        }

    def _by_bin(self, kind: str, bins: list[tuple[float, float, str]]) -> dict[str, float]:
        """recall_<kind>_<lo>_<hi> and visible_<kind>_<lo>_<hi> per bin of `kind` ('view'
        or 'depth': the frames' visible_by_<kind> and found_by_<kind>)."""
        out: dict[str, float] = {}
        for b, (_, _, name) in enumerate(bins):
            n = sum(getattr(f, f"visible_by_{kind}")[b] for f in self.frames)
            found = sum(getattr(f, f"found_by_{kind}")[b] for f in self.frames)
            out[f"visible_{kind}_{name}"] = float(n)
            out[f"recall_{kind}_{name}"] = found / n if n else float("nan")
        return out
