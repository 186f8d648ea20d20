"""Perception inputs and outputs on disk: depth archives, clouds, recordings; JSON, PNG.

Inputs (`read_input`), each giving one or more `Frame`s:
- `.npz`: `depth_mm` (uint16, H x W, 0 = invalid) and `intrinsics` = [fx, fy, cx, cy, w, h];
- `.ply` / `.pcd`: a point cloud in the camera frame (metres), read with Open3D;
- `.mcap`: every `DepthFrame` on a `leafbot/<robot>/camera/depth` channel.

Every failure to read raises `InputFileError` (a `PerceptionError`) naming the file.
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import PerceptionError
from .occlusion import hidden_outline
from .types import DetectionResult, Intrinsics

log = logging.getLogger("leafbot.perception")

SUFFIXES = (".npz", ".ply", ".pcd", ".mcap")


class InputFileError(PerceptionError):
    """An input file is missing, corrupt or not of a kind perception reads."""

    def __init__(self, path: Path | str, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


@dataclass(frozen=True)
class Frame:
    """One input to a detector: a depth image (metres) with intrinsics, or a cloud."""

    name: str  # the output stem
    depth_m: np.ndarray | None = None
    intrinsics: Intrinsics | None = None
    points_m: np.ndarray | None = None


def read_input(path: Path | str) -> list[Frame]:
    """The frames in `path` (see the module docs)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise InputFileError(path, f"unknown input type {suffix!r}; use one of {SUFFIXES}")
    if not path.is_file():
        raise InputFileError(path, "no such file")
    if suffix == ".npz":
        return [read_npz(path)]
    if suffix in (".ply", ".pcd"):
        return [read_cloud(path)]
    return list(read_mcap(path))


def read_npz(path: Path) -> Frame:
    try:
        with np.load(path, allow_pickle=False) as archive:
            if "depth_mm" not in archive or "intrinsics" not in archive:
                raise InputFileError(path, "needs arrays 'depth_mm' and 'intrinsics'")
            depth = np.asarray(archive["depth_mm"])
            intr = np.asarray(archive["intrinsics"], dtype=np.float64).reshape(-1)
    except InputFileError:
        raise
    except (OSError, ValueError, KeyError, EOFError) as exc:
        raise InputFileError(path, f"not a readable .npz archive ({exc})") from exc
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.integer):
        raise InputFileError(path, f"depth_mm must be integer H x W, got {depth.dtype} "
                                   f"{depth.shape}")  # fmt: skip
    if intr.shape != (6,) or not np.all(np.isfinite(intr)):
        raise InputFileError(path, f"intrinsics must be 6 finite numbers, got {intr.tolist()}")
    k = Intrinsics(float(intr[0]), float(intr[1]), float(intr[2]), float(intr[3]),
                   int(intr[4]), int(intr[5]))  # fmt: skip
    return Frame(path.stem, depth_m=depth.astype(np.float32) * np.float32(0.001), intrinsics=k)


def read_cloud(path: Path) -> Frame:
    try:
        import open3d as o3d
    except ImportError as exc:
        raise InputFileError(path, f"reading clouds needs open3d ({exc})") from exc
    cloud = o3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points, dtype=np.float64)
    if len(points) == 0 and path.stat().st_size > 0:
        head = path.read_bytes()[:16]
        if not (head.startswith(b"ply") or b"PCD" in head or head.startswith(b"#")):
            raise InputFileError(path, "not a PLY / PCD point cloud")
    return Frame(path.stem, points_m=points)


def read_mcap(path: Path) -> Iterator[Frame]:
    try:
        from mcap.reader import make_reader

        from leafbot.schemas import DecodeError, DepthFrame, decode
    except ImportError as exc:
        raise InputFileError(path, f"reading recordings needs mcap ({exc})") from exc
    count = 0  # depth frames met, read or not (their names keep their place)
    try:
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            for _, channel, message in reader.iter_messages():
                topic = channel.topic
                if not (topic.startswith("leafbot/") and topic.endswith("/camera/depth")):
                    continue
                name = f"{path.stem}_{count:05d}"
                count += 1
                try:
                    frame = decode(message.data, DepthFrame, topic)
                    depth = frame.depth.to_numpy().astype(np.float32)
                    depth *= np.float32(frame.depth_scale_m)
                    k = Intrinsics(*frame.intrinsics.as_tuple())
                except (DecodeError, ValueError, TypeError) as exc:  # this frame, not the file
                    log.warning("%s: skipped depth frame %s: %s", path, name, exc)
                    continue
                yield Frame(name, depth_m=depth, intrinsics=k)
    except PerceptionError:
        raise
    except Exception as exc:  # the mcap reader raises many kinds on corrupt files
        if count == 0:
            raise InputFileError(path, f"not a readable MCAP recording ({exc})") from exc
        # damage after some frames: those stand, what follows is lost
        log.warning("%s: unreadable after %d depth frame(s) (%s): stopped there", path, count, exc)


def result_to_dict(
    result: DetectionResult,
    depth_m: np.ndarray | None = None,
    intrinsics: Sequence[float] | None = None,
) -> dict:
    """The JSON form of a result (issue 3), in the input's camera frame, metres. Given the
    depth image (and its intrinsics, for the noise at each depth), each candidate also says
    how much of its outline is hidden ("hidden_outline", `occlusion.hidden_outline`; null
    where not measured)."""
    hidden: list[float | None] = [None] * len(result.detections)
    if depth_m is not None:
        # (pixel indices of another image: left unmeasured)
        with contextlib.suppress(ValueError):
            blades = [d.pixel_indices for d in result.detections]
            fx = {} if intrinsics is None else {"fx_px": float(intrinsics[0])}
            hidden = hidden_outline(depth_m, blades, **fx)
    candidates = []
    for d, h in zip(result.detections, hidden, strict=True):
        candidates.append(
            {
                "position": [float(v) for v in d.position_m],
                "orientation": [float(v) for v in d.quat_xyzw],
                "size": [float(v) for v in d.size_m],
                "stem": None if d.stem_m is None else [float(v) for v in d.stem_m],
                "points": int(d.points),
                "score": float(d.score),
                "hidden_outline": h,
            }
        )
    timing = {"total": float(result.timing_ms.get("total", 0.0))}
    timing.update({k: float(v) for k, v in result.timing_ms.items() if k != "total"})
    return {"candidates": candidates, "timing_ms": timing}


def write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n")


def write_png(path: Path, frame: Frame, result: DetectionResult) -> None:
    """The depth image (grey, near = bright) with each leaf outlined, its midrib drawn
    from the stem (red dot) to the tip, for depth-image inputs; clouds are drawn as a
    projection of their points."""
    from PIL import Image, ImageDraw

    from leafbot.images import depth_rgb, draw_midribs, outline, palette

    depth, k = frame.depth_m, frame.intrinsics
    if depth is None or k is None:
        depth, k = _project(frame.points_m if frame.points_m is not None else np.zeros((0, 3)))
    rgb = depth_rgb(depth)
    h, w = depth.shape
    colours = palette(len(result.detections))
    for i, d in enumerate(result.detections):
        if d.pixel_indices is None or frame.depth_m is None:
            continue
        mask = np.zeros(h * w, bool)
        mask[d.pixel_indices[d.pixel_indices < h * w]] = True
        rgb[outline(mask.reshape(h, w))] = colours[i]
    image = Image.fromarray(rgb)
    draw_midribs(ImageDraw.Draw(image), result.detections, (k.fx_px, k.fy_px, k.cx_px, k.cy_px),
                 colours)  # fmt: skip
    image.save(path)


def _project(points: np.ndarray) -> tuple[np.ndarray, Intrinsics]:
    k = Intrinsics(425.0, 425.0, 423.0, 240.0, 848, 480)
    depth = np.zeros((k.height_px, k.width_px), np.float32)
    pts = points[np.all(np.isfinite(points), axis=1) & (points[:, 2] > 1e-6)]
    if len(pts):
        u = np.round(k.fx_px * pts[:, 0] / pts[:, 2] + k.cx_px).astype(np.int64)
        v = np.round(k.fy_px * pts[:, 1] / pts[:, 2] + k.cy_px).astype(np.int64)
        ok = (u >= 0) & (u < k.width_px) & (v >= 0) & (v < k.height_px)
        order = np.argsort(-pts[ok, 2])  # nearest written last
        depth[v[ok][order], u[ok][order]] = pts[ok, 2][order]
    return depth, k


def output_stems(frames: Sequence[Frame]) -> list[str]:
    return [f.name for f in frames]
