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
import zipfile
import zlib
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
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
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
    if path.stat().st_size == 0:
        raise InputFileError(path, "an empty file")
    expected, problem = cloud_header(path)
    if problem:
        raise InputFileError(path, problem)
    # (Open3D's own warnings go to stdout, where the JSON goes: quiet, and said here)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points, dtype=np.float64)
    if expected is not None and len(points) != expected:
        raise InputFileError(
            path, f"its header says {expected} points, {len(points)} could be read: truncated "
            "or corrupt"
        )  # fmt: skip
    return Frame(path.stem, points_m=points)


# bytes per value of each PLY property type and PCD (TYPE, SIZE)
_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2,
              "int16": 2, "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4,
              "float": 4, "float32": 4, "double": 8, "float64": 8}  # fmt: skip
_HEADER_MAX_BYTES = 65536


def cloud_header(path: Path) -> tuple[int | None, str]:
    """(the number of points a PLY / PCD file's header promises, or None where it does
    not say; a problem, or ""): a header that is no PLY / PCD header, or a binary body
    shorter than the points it promises (Open3D reads a cut-short binary file as the
    whole cloud, the missing points at the origin)."""
    with open(path, "rb") as f:
        head = f.read(_HEADER_MAX_BYTES)
    size = path.stat().st_size
    if head.startswith(b"ply"):
        end = head.find(b"end_header")
        if end < 0:
            return None, "a PLY file with no end_header"
        body_at = head.index(b"\n", end) + 1 if b"\n" in head[end:] else len(head)
        lines = head[:end].decode("ascii", "replace").splitlines()
        fmt, vertices, record, in_vertex = "", None, 0, False
        for line in lines:
            words = line.split()
            if not words:
                continue
            if words[0] == "format" and len(words) > 1:
                fmt = words[1]
            elif words[0] == "element" and len(words) == 3:
                in_vertex = words[1] == "vertex"
                if in_vertex:
                    try:
                        vertices = int(words[2])
                    except ValueError:
                        return None, f"a PLY header with a bad vertex count {words[2]!r}"
            elif words[0] == "property" and in_vertex:
                if len(words) != 3 or words[1] not in _PLY_SIZES:
                    record = -1  # a list or an unknown type: no size check
                elif record >= 0:
                    record += _PLY_SIZES[words[1]]
        if vertices is None:
            return None, "a PLY file with no vertex element"
        # (the vertices' bytes, or rows, are a lower bound of the body whatever other
        # elements follow: faces, a camera)
        binary = fmt.startswith("binary") and record > 0
        if binary and size - body_at < vertices * record:
            return vertices, (
                f"its header says {vertices} points of {record} bytes, the file holds "
                f"{max(size - body_at, 0)} bytes after it: truncated"
            )
        if fmt == "ascii":
            problem = _ascii_rows_short(path, body_at, vertices)
            if problem:
                return vertices, problem
        return vertices, ""
    text = head.decode("ascii", "replace")
    if text.startswith("#") or text.startswith("VERSION") or "\nPOINTS" in text:
        fields: dict[str, list[str]] = {}
        offset = 0
        for line in text.splitlines(keepends=True):
            offset += len(line.encode("ascii", "replace"))
            words = line.split()
            if not words or words[0].startswith("#"):
                continue
            fields[words[0].upper()] = words[1:]
            if words[0].upper() == "DATA":
                break
        if "DATA" not in fields:
            return None, "a PCD file with no DATA line"
        try:
            points = int(fields["POINTS"][0]) if "POINTS" in fields else None
        except ValueError:
            return None, f"a PCD header with a bad POINTS {fields['POINTS']!r}"
        data = fields["DATA"][0].lower() if fields["DATA"] else ""
        if data == "binary" and points is not None and "SIZE" in fields:
            try:
                counts = [int(c) for c in fields.get("COUNT", ["1"] * len(fields["SIZE"]))]
                record = sum(int(b) * c for b, c in zip(fields["SIZE"], counts, strict=False))
            except ValueError:
                return points, ""
            if size - offset < points * record:
                return points, (
                    f"its header says {points} points of {record} bytes, the file holds "
                    f"{max(size - offset, 0)} bytes after it: truncated"
                )
        if data == "ascii" and points is not None:
            problem = _ascii_rows_short(path, offset, points)
            if problem:
                return points, problem
        return points, ""
    return None, "not a PLY / PCD point cloud"


def _ascii_rows_short(path: Path, body_at: int, rows: int) -> str:
    """A problem if an ASCII cloud's body has fewer rows than its header promises (Open3D
    fills the missing ones with zeros), else ""."""
    with open(path, "rb") as f:
        f.seek(body_at)
        have = sum(1 for line in f if line.strip())
    if have < rows:
        return f"its header says {rows} points, the file holds {have} rows: truncated"
    return ""


def read_mcap(path: Path) -> Iterator[Frame]:
    """Every depth frame of a recording, read as `leafbot mcap` reads it: past a corrupt
    chunk (said, and its frames lost) and up to a cut-short tail (said; the frames before
    it stand), each frame that does not decode passed over with a warning."""
    try:
        from leafbot.schemas import DecodeError, DepthFrame, decode, keys
        from leafbot.services.recorder.errors import RecordingError
        from leafbot.services.recorder.reading import Recording

        from .service import frame_depth_m
    except ImportError as exc:
        raise InputFileError(path, f"reading recordings needs mcap and zenoh ({exc})") from exc
    count = 0  # depth frames met, read or not (their names keep their place)
    try:
        with Recording(path) as rec:
            for r in rec.messages([f"{keys.ROOT}/*/{keys.CAMERA_DEPTH}"], skip_corrupt=True):
                name = f"{path.stem}_{count:05d}"
                count += 1
                try:
                    frame = decode(r.data, DepthFrame, r.key)
                    depth = frame_depth_m(frame)
                    k = Intrinsics(*frame.intrinsics.as_tuple())
                except (DecodeError, ValueError, TypeError) as exc:  # this frame, not the file
                    log.warning("%s: skipped depth frame %s: %s", path, name, exc)
                    continue
                yield Frame(name, depth_m=depth, intrinsics=k)
            for skipped in rec.skipped:
                log.warning("%s: %s (its frames are lost)", path, skipped)
            if rec.damage is not None:
                log.warning("%s: %s; the %d depth frame(s) before it stand", path, rec.damage,
                            count)  # fmt: skip
    except RecordingError as exc:
        if count == 0:
            raise InputFileError(path, f"not a readable MCAP recording ({exc.problem})") from exc
        # damage after some frames: those stand, what follows is lost
        log.warning("%s: unreadable after %d depth frame(s) (%s): stopped there", path, count,
                    exc.problem)  # fmt: skip
        return
    if count == 0:
        raise InputFileError(path, f"no depth frames on {keys.ROOT}/*/{keys.CAMERA_DEPTH}")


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
    pixel_of_row = None  # a cloud's: each point's flat pixel in the projection (-1: none)
    if depth is None or k is None:
        points = frame.points_m if frame.points_m is not None else np.zeros((0, 3))
        depth, k, pixel_of_row = _project(points)
    rgb = depth_rgb(depth)
    h, w = depth.shape
    colours = palette(len(result.detections))
    for i, d in enumerate(result.detections):
        if d.pixel_indices is None:
            continue
        flat = d.pixel_indices
        if pixel_of_row is not None:  # a cloud's detection: its rows, projected
            rows = flat[(flat >= 0) & (flat < len(pixel_of_row))]
            flat = pixel_of_row[rows]
            flat = flat[flat >= 0]
        mask = np.zeros(h * w, bool)
        mask[flat[(flat >= 0) & (flat < h * w)]] = True
        # (a cloud's points are sparser than pixels: its blade closed over one-pixel gaps)
        if pixel_of_row is not None:
            from scipy import ndimage

            mask = ndimage.binary_closing(mask.reshape(h, w), iterations=2).reshape(-1)
        rgb[outline(mask.reshape(h, w))] = colours[i]
    image = Image.fromarray(rgb)
    draw_midribs(ImageDraw.Draw(image), result.detections, (k.fx_px, k.fy_px, k.cx_px, k.cy_px),
                 colours)  # fmt: skip
    image.save(path)


def _project(points: np.ndarray) -> tuple[np.ndarray, Intrinsics, np.ndarray]:
    """A cloud drawn as a D435's 848 x 480 depth image: (the image, its intrinsics, each
    point's flat pixel index, -1 where it falls outside or is not finite / in front)."""
    k = Intrinsics(425.0, 425.0, 423.0, 240.0, 848, 480)
    depth = np.zeros((k.height_px, k.width_px), np.float32)
    pixel = np.full(len(points), -1, np.int64)
    with np.errstate(invalid="ignore", over="ignore"):
        seen = np.all(np.isfinite(points), axis=1) & (points[:, 2] > 1e-6)
        idx = np.flatnonzero(seen)
        pts = points[idx]
        if len(pts):
            u = np.round(k.fx_px * pts[:, 0] / pts[:, 2] + k.cx_px)
            v = np.round(k.fy_px * pts[:, 1] / pts[:, 2] + k.cy_px)
            ok = (u >= 0) & (u < k.width_px) & (v >= 0) & (v < k.height_px)
            u, v, idx, z = u[ok].astype(np.int64), v[ok].astype(np.int64), idx[ok], pts[ok, 2]
            pixel[idx] = v * k.width_px + u
            order = np.argsort(-z)  # nearest written last
            depth[v[order], u[order]] = z[order]
    return depth, k, pixel


def output_stems(frames: Sequence[Frame]) -> list[str]:
    return [f.name for f in frames]
