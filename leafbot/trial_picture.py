"""A picture of one trial: the first depth frame of the trial with perception's candidates,
the leaves the robot went for, and the world's judgement of each cut."""

from __future__ import annotations

from collections.abc import Collection, Sequence
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from leafbot.schemas import CutOutcome, DepthFrame, LeafCandidates, Pose

OUTCOME_COLOURS = {
    "clean": (40, 220, 40),
    "near_miss": (250, 200, 0),
    "middle": (250, 120, 0),
    "miss": (230, 40, 40),
}


def _to_camera(points_base: np.ndarray, camera_pose: Pose) -> np.ndarray:
    rot = Rotation.from_quat(camera_pose.orientation).as_matrix()
    return (np.atleast_2d(points_base) - np.asarray(camera_pose.position)) @ rot


def draw_trial(
    path: Path,
    frame: DepthFrame,
    candidates: LeafCandidates | None,
    targets: Sequence[tuple[int, tuple[float, float, float]]],
    outcomes: Sequence[CutOutcome],
    title: str,
    retreat_collisions: Collection[int] = (),
) -> None:
    """Candidates as cyan circles at their stem points (numbered by id), each target the
    robot went for as a red cross with its attempt number, each cut as a ring at the
    chamber's centre coloured by its outcome, and a legend of the outcomes (with the cuts,
    by cut index, whose way back touched a branch)."""
    from PIL import Image, ImageDraw

    from leafbot.images import depth_rgb, project_px

    depth_m = frame.depth.to_numpy().astype(np.float32) * frame.depth_scale_m
    k = frame.intrinsics
    img = Image.fromarray(depth_rgb(depth_m))
    draw = ImageDraw.Draw(img)

    def uv(p_cam: np.ndarray) -> tuple[float, float] | None:
        q = project_px(p_cam, k.fx, k.fy, k.cx, k.cy, min_z_m=1e-3)
        if q is None or not (-50 <= q[0] < k.width + 50 and -50 <= q[1] < k.height + 50):
            return None
        return q

    if candidates is not None:
        for c in candidates.candidates:
            p = np.asarray(c.stem_camera if c.stem_camera is not None else c.pose_camera.position)
            if (q := uv(p)) is not None:
                draw.ellipse([q[0] - 5, q[1] - 5, q[0] + 5, q[1] + 5], outline=(0, 220, 255))
                draw.text((q[0] + 6, q[1] - 6), str(c.candidate_id), fill=(0, 220, 255))
    for attempt, stem in targets:
        if (q := uv(_to_camera(np.asarray(stem), frame.camera_pose)[0])) is not None:
            draw.line([q[0] - 7, q[1] - 7, q[0] + 7, q[1] + 7], fill=(255, 0, 0), width=3)
            draw.line([q[0] - 7, q[1] + 7, q[0] + 7, q[1] - 7], fill=(255, 0, 0), width=3)
            draw.text((q[0] + 9, q[1] + 2), f"#{attempt}", fill=(255, 60, 60))
    for o in outcomes:
        colour = OUTCOME_COLOURS[o.category]
        p = _to_camera(np.asarray(o.cutter_pose.position), frame.camera_pose)[0]
        if (q := uv(p)) is not None:
            draw.ellipse([q[0] - 11, q[1] - 11, q[0] + 11, q[1] + 11], outline=colour, width=3)
    legend = [title, *outcome_lines(outcomes, retreat_collisions)]
    box_h = 14 * len(legend) + 6
    draw.rectangle([0, 0, 300, box_h], fill=(0, 0, 0))
    for i, line in enumerate(legend):
        colour = (255, 255, 255)
        if i and outcomes and i <= len(outcomes):
            colour = OUTCOME_COLOURS[outcomes[i - 1].category]
        draw.text((4, 3 + 14 * i), line, fill=colour)
    img.save(path)


def outcome_lines(
    outcomes: Sequence[CutOutcome], retreat_collisions: Collection[int] = ()
) -> list[str]:
    """The legend's line per cut (or "no cut")."""
    lines = []
    for i, o in enumerate(outcomes, 1):
        extra = []
        if not o.captured_ids:
            extra.append("nothing captured")
        if o.collateral_ids:
            extra.append(f"{len(o.collateral_ids)} collateral")
        if o.collision:
            extra.append("collision")
        if o.cut_index in retreat_collisions:
            extra.append("branch on the way back")
        lines.append(f"cut {i}: {o.category}" + (f" ({', '.join(extra)})" if extra else ""))
    return lines or ["no cut"]
