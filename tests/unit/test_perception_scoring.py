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
