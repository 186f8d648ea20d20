"""Small synthetic recordings for tests and benchmarks: flat leaves in front of the camera.

`leaf_frame` renders flat elliptical leaves (given in the camera frame, facing it) into an
848x480 depth image with the D435 intrinsics' shape; `leaf_truth` is the matching
`WorldTruth`. With the camera at the base origin (the default pose) camera and base frames
coincide, so sweeps and diffs over these files can be checked by hand.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from leafbot.schemas import (
    ArmState,
    DepthFrame,
    Header,
    Intrinsics,
    LeafTruth,
    NDArray,
    Pose,
    WorldTruth,
)

#: (centre x, y, z in the camera frame, length, width), metres.
DEFAULT_LEAVES: tuple[tuple[float, float, float, float, float], ...] = (
    (-0.08, 0.0, 0.30, 0.09, 0.045),
    (0.05, -0.04, 0.28, 0.10, 0.05),
    (0.06, 0.07, 0.32, 0.08, 0.04),
)
INTRINSICS = Intrinsics(fx=424.0, fy=424.0, cx=424.0, cy=240.0, width=848, height=480)
CAMERA_POSE = Pose(position=(0.0, 0.0, 0.0))


def header(seq: int, stamp_ns: int, source: str, frame_id: str = "camera") -> Header:
    return Header(stamp_ns=stamp_ns, seq=seq, frame_id=frame_id, source=source)


def leaf_frame(
    seq: int,
    stamp_ns: int,
    leaves: Sequence[tuple[float, float, float, float, float]] = DEFAULT_LEAVES,
    intrinsics: Intrinsics = INTRINSICS,
    noise_mm: float = 0.0,
    seed: int = 0,
) -> DepthFrame:
    h, w = intrinsics.height, intrinsics.width
    vs, us = np.mgrid[0:h, 0:w].astype(np.float32)
    depth = np.zeros((h, w), np.float32)
    for x, y, z, length, width in leaves:
        # the ellipse's extent on the image at depth z (leaf facing the camera)
        cu, cv = intrinsics.cx + x * intrinsics.fx / z, intrinsics.cy + y * intrinsics.fy / z
        a, b = 0.5 * length * intrinsics.fx / z, 0.5 * width * intrinsics.fy / z
        inside = ((us - cu) / a) ** 2 + ((vs - cv) / b) ** 2 <= 1.0
        depth[inside & ((depth == 0) | (depth > z))] = z
    if noise_mm:
        rng = np.random.default_rng(seed + seq)
        depth = np.where(depth > 0, depth + rng.normal(0, noise_mm / 1e3, depth.shape), 0)
    mm = np.round(depth * 1000.0).astype(np.uint16)
    return DepthFrame(
        header=header(seq, stamp_ns, "camera"),
        depth=NDArray.from_numpy(mm),
        intrinsics=intrinsics,
        camera_pose=CAMERA_POSE,
        scene="1",
    )


def leaf_truth(
    seq: int,
    stamp_ns: int,
    leaves: Sequence[tuple[float, float, float, float, float]] = DEFAULT_LEAVES,
) -> WorldTruth:
    return WorldTruth(
        header=header(seq, stamp_ns, "world", "base"),
        scene_seed=1,
        crop="avocado",
        leaves=[
            LeafTruth(
                leaf_id=i,
                centre_m=(x, y, z),
                normal=(0.0, 0.0, -1.0),
                axis=(1.0, 0.0, 0.0),
                length_m=length,
                width_m=width,
                petiole_base_m=(x - length / 2 - 0.01, y, z),
                blade_start_m=(x - length / 2, y, z),
                visible_fraction=1.0,
            )
            for i, (x, y, z, length, width) in enumerate(leaves)
        ],
        removed_ids=[],
    )


def arm_state(seq: int, stamp_ns: int) -> ArmState:
    return ArmState(
        header=header(seq, stamp_ns, "arm", "base"),
        joints_rad=[0.0] * 6,
        tool_pose=Pose(position=(0.0, 0.0, -0.05)),
        moving=False,
    )
