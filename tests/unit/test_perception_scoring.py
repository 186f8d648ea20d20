"""Matching detections to known leaves."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from leafbot.services.perception.scoring import Score, TruthLeaf, score_frame
from leafbot.services.perception.types import Detection


def leaf(leaf_id: int, centre, visible: float = 1.0) -> TruthLeaf:
    c = np.asarray(centre, float)
    return TruthLeaf(leaf_id, c, np.array([0, 0, -1.0]), np.array([0, -1.0, 0]),
                     np.add(c, [0, 0.04, 0]), 0.09, 0.05, visible)  # fmt: skip


def detection(centre, *, flip: bool = False, pixels=None, stem=True) -> Detection:
    x = np.array([0, 1.0, 0]) if flip else np.array([0, -1.0, 0])
    z = np.array([0, 0, -1.0])
    frame = np.column_stack([x, np.cross(z, x), z])
    c = np.asarray(centre, float)
    return Detection(c, Rotation.from_matrix(frame).as_quat(), (0.09, 0.05, 0.002),
                     np.add(c, [0, 0.045, 0]) if stem else None, 10, 0.9, pixels)  # fmt: skip


def test_distance_matching_counts_recall_precision_and_errors() -> None:
    leaves = [leaf(0, [0, 0, 0.3]), leaf(1, [0.1, 0, 0.3]), leaf(2, [0.2, 0, 0.3], 0.2)]
    dets = [detection([0.003, 0, 0.3]), detection([0.1, 0.004, 0.3], flip=True),
            detection([0.5, 0, 0.3]), detection([0.2, 0, 0.3])]  # fmt: skip
    frame = score_frame(dets, leaves)
    assert frame.visible_leaves == 2 and frame.found_visible == 2
    assert frame.correct_detections == 3  # the hidden leaf's detection is not a false one
    s = Score([frame]).summary()
    assert s["recall"] == 1.0 and s["precision"] == 0.75
    assert s["dx_mm"] == pytest.approx(1.5) and s["dy_mm"] == pytest.approx(2.0)
    assert s["normal_deg"] == pytest.approx(0.0, abs=1e-6)
    assert s["midrib_deg"] == pytest.approx(90.0)  # one right, one reversed (180)
    assert s["stem_median_mm"] == pytest.approx(7.4, abs=0.1)  # 5.8 and 9.0 mm


def test_one_detection_per_leaf() -> None:
    leaves = [leaf(0, [0, 0, 0.3])]
    frame = score_frame([detection([0, 0, 0.3]), detection([0.002, 0, 0.3])], leaves)
    assert frame.correct_detections == 1 and frame.found_visible == 1


def test_pixel_matching_uses_the_majority_label() -> None:
    ids = np.full((10, 10), -3, np.int32)
    ids[:, :5] = 0
    ids[:, 5:] = 1
    leaves = [leaf(0, [0, 0, 0.3]), leaf(1, [0.1, 0, 0.3])]
    left = np.flatnonzero(ids.reshape(-1) == 0)
    background = np.flatnonzero(ids.reshape(-1) == 1)[:3]
    dets = [detection([0.05, 0, 0.3], pixels=np.r_[left, background]),
            detection([0.05, 0, 0.3], pixels=np.arange(100, dtype=np.int64)[::10])]  # fmt: skip
    frame = score_frame(dets, leaves, leaf_id_image=ids)
    assert frame.matches == {0: 0}
    assert frame.found_visible == 1 and frame.correct_detections == 1


def test_empty_inputs() -> None:
    s = Score([score_frame([], [])]).summary()
    assert np.isnan(s["recall"]) and np.isnan(s["precision"])
    s = Score([score_frame([detection([0, 0, 0.3], stem=False)], [leaf(0, [0, 0, 0.3])])])
    assert s.summary()["recall"] == 1.0 and np.isnan(s.summary()["stem_median_mm"])


def test_recall_is_split_by_the_angle_of_view() -> None:
    # one blade facing the camera, one seen 80 deg off (nearly edge-on); only the first found
    edge_on = Rotation.from_euler("x", 80, degrees=True).apply([0, 0, -1.0])
    c = np.array([0.1, 0, 0.3])
    side = TruthLeaf(1, c, edge_on, np.array([0, -1.0, 0]), c + [0, 0.04, 0], 0.09, 0.05, 1.0)
    s = Score([score_frame([detection([0.0, 0, 0.3])], [leaf(0, [0, 0, 0.3]), side])]).summary()
    assert s["recall"] == 0.5
    assert s["visible_view_0_60"] == 1 and s["recall_view_0_60"] == 1.0
    assert s["visible_view_75_90"] == 1 and s["recall_view_75_90"] == 0.0
    assert s["visible_view_60_75"] == 0 and np.isnan(s["recall_view_60_75"])


def test_recall_is_split_by_the_depth_of_the_blade() -> None:
    # blades at 0.3, 0.8 and 1.4 m; the near two found, the far one missed
    leaves = [leaf(0, [0, 0, 0.3]), leaf(1, [0.2, 0, 0.8]), leaf(2, [-0.2, 0, 1.4])]
    found = [detection([0, 0, 0.3]), detection([0.2, 0, 0.8])]
    s = Score([score_frame(found, leaves)]).summary()
    assert s["visible_depth_0_50"] == 1 and s["recall_depth_0_50"] == 1.0
    assert s["visible_depth_50_100"] == 1 and s["recall_depth_50_100"] == 1.0
    assert s["visible_depth_100_130"] == 0 and np.isnan(s["recall_depth_100_130"])
    assert s["visible_depth_130_1000"] == 1 and s["recall_depth_130_1000"] == 0.0
    # the bench prints the bins that hold leaves, and none for one bin alone
    from leafbot.bench.perception import format_table

    table = format_table({("default", "outdoor"): s})
    assert (
        "recall by depth (default, outdoor; blade centre, leaves): 0.0-0.5 m 1.000 (1), "
        "0.5-1.0 m 1.000 (1), 1.3 m and beyond 0.000 (1)" in table
    )
    near = Score([score_frame(found[:1], leaves[:1])]).summary()
    assert "recall by depth" not in format_table({("default", "indoor"): near})


def test_false_detections_are_told_apart_by_what_they_show() -> None:
    from leafbot.services.perception.scoring import LABEL_BACKGROUND, LABEL_BRANCH
    from leafbot.services.world import render

    # the scoring's labels are the renderer's
    assert (LABEL_BRANCH, LABEL_BACKGROUND) == (render.LABEL_BRANCH, render.LABEL_BACKGROUND)
    ids = np.full((10, 10), LABEL_BACKGROUND, np.int32)
    ids[:, :4] = 0  # a leaf on the left
    ids[:5, 4:7] = LABEL_BRANCH  # wood at the top middle
    flat = ids.reshape(-1)
    on = {v: np.flatnonzero(flat == v) for v in (0, LABEL_BRANCH, LABEL_BACKGROUND)}
    dets = [
        detection([0, 0, 0.3], pixels=on[0][:30]),  # the leaf
        detection([0, 0, 0.3], pixels=on[0][30:]),  # the rest of it again: a duplicate
        detection([0, 0, 0.3], pixels=on[LABEL_BRANCH]),
        detection([0, 0, 0.3], pixels=on[LABEL_BACKGROUND][:10]),
        detection(
            [0, 0, 0.3], pixels=np.r_[on[LABEL_BRANCH][:5], on[LABEL_BACKGROUND][:5], on[0][:2]]
        ),
        detection([0, 0, 0.3], pixels=None),
    ]
    frame = score_frame(dets, [leaf(0, [0, 0, 0.3])], leaf_id_image=ids)
    assert frame.matches == {0: 0}
    assert frame.false_kinds == {1: "duplicate", 2: "branch", 3: "background", 4: "mixed",
                                 5: "other"}  # fmt: skip
    s = Score([frame]).summary()
    assert [s[f"false_{k}"] for k in ("duplicate", "branch", "background", "mixed", "other")] == [
        1.0, 1.0, 1.0, 1.0, 1.0,
    ]  # fmt: skip
    from leafbot.bench.perception import format_table

    s["median_ms"] = s["p90_ms"] = 1.0
    assert (
        "false detections (default, indoor): 5 of 6: 1 duplicate, 1 branch, 1 background, "
        "1 mixed, 1 other" in format_table({("default", "indoor"): s})
    )
    # matched by distance, nothing is known of what a false detection shows: no line
    near = Score([score_frame(dets[:2], [leaf(0, [0, 0, 0.3])])]).summary()
    near["median_ms"] = near["p90_ms"] = 1.0
    assert "false detections" not in format_table({("default", "indoor"): near})


def test_reversed_midribs_are_counted_apart() -> None:
    leaves = [leaf(i, [0.1 * i, 0, 0.3]) for i in range(4)]
    turned = Rotation.from_euler("z", 20, degrees=True)
    dets = [detection([0.1 * i, 0, 0.3], flip=i == 3) for i in range(4)]
    # one 20 deg off, two right, one reversed
    d0 = dets[0]
    dets[0] = Detection(d0.position_m, (turned * Rotation.from_quat(d0.quat_xyzw)).as_quat(),
                        d0.size_m, d0.stem_m, 10, 0.9, None)  # fmt: skip
    s = Score([score_frame(dets, leaves)]).summary()
    assert s["midrib_flips"] == 0.25
    assert s["midrib_unflipped_deg"] == pytest.approx(20.0 / 3)
    assert s["midrib_unflipped_median_deg"] == pytest.approx(0.0, abs=1e-6)
    assert s["midrib_deg"] == pytest.approx((20.0 + 180.0) / 4)
    from leafbot.bench.perception import format_table

    s["median_ms"] = s["p90_ms"] = 1.0
    assert (
        "midrib (default, indoor): 25.0 % reversed (stem and tip swapped), the rest a mean "
        "6.7 deg (median 0.0)" in format_table({("default", "indoor"): s})
    )


def test_the_bench_picture_shows_each_detection_by_its_outcome() -> None:
    from leafbot.bench.perception import KIND_COLOURS, Scene, scored_picture

    h, w = 40, 60
    ids = np.full((h, w), -3, np.int32)
    ids[5:25, 5:25] = 0  # a leaf, found
    ids[5:25, 35:55] = 1  # a leaf seen whole, not found
    ids[30:34, :] = -2  # a branch, detected as a leaf
    depth = np.where(ids == -3, 1.0, 0.3).astype(np.float32)
    k = (50.0, 50.0, 30.0, 20.0, w, h)
    leaves = (leaf(0, [-0.09, -0.03, 0.3]), leaf(1, [0.09, -0.03, 0.3]))
    flat = ids.reshape(-1)
    dets = [
        detection(leaves[0].centre_m, pixels=np.flatnonzero(flat == 0)),
        detection([0, 0.07, 0.3], pixels=np.flatnonzero(flat == -2)),
    ]
    frame = score_frame(dets, leaves, leaf_id_image=ids)
    scene = Scene(7, "indoor", 0.3, depth, k, ids, leaves)
    rgb = np.asarray(scored_picture(scene, dets, frame, "default").convert("RGB"))
    band = rgb.shape[0] - h
    assert rgb.shape == (h + band, w, 3) and band > 0
    body = rgb[band:].astype(int)
    # the found leaf tinted green, the branch red (inside, away from the midrib lines)
    r, g, b = body[8, 8]
    assert g > r + 40 and g > b + 40
    r, g, b = body[31, 2]
    assert r > g + 40 and r > b + 40
    # the leaf nothing found is outlined in yellow, and its inside left as it was
    assert tuple(body[5, 45]) == KIND_COLOURS["missed"]
    assert body[15, 40, 0] == body[15, 40, 1] == body[15, 40, 2]
    # the caption band holds text
    assert rgb[:band].max() > 0
