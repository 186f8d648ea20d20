"""The perception service's message: candidates and the blade pixels they came from."""

from __future__ import annotations

import numpy as np

from leafbot.services.perception.service import blade_mask_bits
from leafbot.services.perception.types import Detection


def detection(pixels: list[int] | None) -> Detection:
    return Detection(
        position_m=np.array([0.0, 0.0, 0.3]),
        quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
        size_m=(0.09, 0.05, 0.003),
        stem_m=None,
        points=10,
        score=1.0,
        pixel_indices=None if pixels is None else np.array(pixels),
    )


def test_the_blade_mask_is_every_detections_pixels() -> None:
    bits = blade_mask_bits([detection([0, 1, 21]), detection([39])], (4, 10))
    assert bits is not None
    mask = bits.to_mask((4, 10))
    assert sorted(np.flatnonzero(mask).tolist()) == [0, 1, 21, 39]


def test_no_mask_when_a_detector_does_not_trace_pixels() -> None:
    assert blade_mask_bits([detection([0]), detection(None)], (4, 10)) is None
    empty = blade_mask_bits([], (4, 10))
    assert empty is not None and not empty.to_mask((4, 10)).any()
