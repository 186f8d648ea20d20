"""`leafbot sweep`: re-run perception over recorded frames for a grid of parameters.

The paper's offline eps / MinPoints study on a recorded field day (or a simulated one):
every depth frame in the file goes through the detector once per parameter combination.
Where the file holds `world/truth` (simulation), each detection is matched to the nearest
truth leaf within `match_m` in the base frame (candidate `pose_base` against
`LeafTruth.centre_m`), giving precision, recall over the visible leaves, F1 and the
position error. The table is printed and a heat map (F1, or detections per frame without
truth) is written as a PNG.
"""

from __future__ import annotations

import itertools
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from leafbot.schemas import DepthFrame, WorldTruth, keys

from .errors import MessageError, RecorderError, UsageError
from .reading import Recording, decode_recorded

#: A truth leaf counts towards recall when at least this fraction of it is visible.
VISIBLE_FRACTION = 0.5


def _number(text: str) -> int | float | bool:
    t = text.strip()
    if t.lower() in ("true", "false"):
        return t.lower() == "true"
    try:
        return int(t)
    except ValueError:
        pass
    try:
        return float(t)
    except ValueError as exc:
        raise UsageError(f"--grid value {text!r} is not a number") from exc


def parse_grid(specs: Sequence[str]) -> dict[str, list]:
    """``key=v1,v2,...`` or ``key=start:stop:step`` (stop included) -> {key: values}."""
    grid: dict[str, list] = {}
    for spec in specs:
        name, sep, values = spec.partition("=")
        name = name.strip()
        if not sep or not name or not values:
            raise UsageError(f"--grid {spec!r}: expected KEY=V1,V2,... or KEY=START:STOP:STEP")
        if ":" in values:
            parts = values.split(":")
            if len(parts) != 3:
                raise UsageError(f"--grid {spec!r}: a range is START:STOP:STEP")
            a, b, step = (_number(p) for p in parts)
            if not all(math.isfinite(v) for v in (a, b, step)):
                raise UsageError(f"--grid {spec!r}: START, STOP and STEP must be finite")
            if not step or step <= 0 or b < a:
                raise UsageError(f"--grid {spec!r}: needs STEP > 0 and STOP >= START")
            n = math.floor((b - a) / step + 1e-9) + 1
            if n > 1000:
                raise UsageError(f"--grid {spec!r}: {n} values is too many")
            vals = [a + i * step for i in range(n)]
            if all(isinstance(v, int) for v in (a, b, step)):
                vals = [int(v) for v in vals]
            else:
                vals = [round(float(v), 12) for v in vals]
        else:
            vals = [_number(v) for v in values.split(",") if v.strip()]
        if name in grid:
            raise UsageError(f"--grid names {name!r} twice")
        grid[name] = vals
    if not grid:
        raise UsageError("--grid needs at least one KEY=VALUES")
    return grid


def combinations(grid: dict[str, list]) -> list[dict]:
    names = list(grid)
    return [dict(zip(names, vals, strict=True)) for vals in itertools.product(*grid.values())]


@dataclass
class ComboScore:
    params: dict
    frames: int = 0
    detections: int = 0
    errors: int = 0
    matched: int = 0  # detections within match_m of a truth leaf
    truth_visible: int = 0
    truth_found: int = 0  # visible truth leaves some detection matched
    position_err_mm: list[float] = field(default_factory=list, repr=False)
    compute_s: float = 0.0
    has_truth: bool = False

    @property
    def precision(self) -> float | None:
        return self.matched / self.detections if self.has_truth and self.detections else None

    @property
    def recall(self) -> float | None:
        return (
            self.truth_found / self.truth_visible if self.has_truth and self.truth_visible else None
        )

    @property
    def f1(self) -> float | None:
        p, r = self.precision, self.recall
        if r is None:
            return None
        if p is None or p + r == 0:  # nothing detected, or nothing right
            return 0.0
        return 2 * p * r / (p + r)

    def row(self) -> dict:
        err = self.position_err_mm
        return {
            "params": self.params,
            "frames": self.frames,
            "detections_per_frame": self.detections / self.frames if self.frames else 0.0,
            "errors": self.errors,
            "precision": self.precision,
            "recall": self.recall,
            "f1": self.f1,
            "position_error_mm": float(np.mean(err)) if err else None,
            "ms_per_frame": 1e3 * self.compute_s / self.frames if self.frames else 0.0,
        }


def score_frame(
    positions_base: np.ndarray, truth: WorldTruth | None, match_m: float, s: ComboScore
) -> None:
    """Add one frame's detections (N, 3 base-frame positions) to `s`."""
    s.frames += 1
    s.detections += len(positions_base)
    if truth is None:
        return
    s.has_truth = True
    removed = set(truth.removed_ids)
    leaves = [lf for lf in truth.leaves if lf.leaf_id not in removed]
    if not leaves:
        return
    centres = np.array([lf.centre_m for lf in leaves], dtype=float)
    vis = np.array([lf.visible_fraction for lf in leaves])
    visible = vis >= VISIBLE_FRACTION if vis.any() else np.ones(len(leaves), bool)
    s.truth_visible += int(visible.sum())
    if len(positions_base) == 0:
        return
    d = np.linalg.norm(positions_base[:, None, :] - centres[None, :, :], axis=2)
    nearest = d.argmin(axis=1)
    ok = d[np.arange(len(d)), nearest] <= match_m
    s.matched += int(ok.sum())
    s.position_err_mm += [float(x) * 1e3 for x in d[np.arange(len(d)), nearest][ok]]
    found = set(int(i) for i in nearest[ok])
    s.truth_found += sum(1 for i in found if visible[i])


def _truth_for(frame: DepthFrame, truths: dict[str, WorldTruth], latest: WorldTruth | None):
    if frame.scene and frame.scene in truths:
        return truths[frame.scene]
    return latest


def sweep(
    path: str | Path,
    grid: dict[str, list],
    *,
    method: str = "paper",
    every: int = 1,
    max_frames: int | None = None,
    match_m: float = 0.02,
    progress: Callable[[int, int, float], None] | None = None,
) -> list[ComboScore]:
    """Score every combination of `grid` over the file's depth frames."""
    from leafbot.services.perception.errors import PerceptionError
    from leafbot.services.perception.service import frame_depth_m, make_detector, to_candidate

    if every < 1:
        raise UsageError("--every must be at least 1")
    combos = combinations(grid)
    detectors = []
    for c in combos:  # fail now, with the key named, not after the first frame
        try:
            detectors.append(make_detector(method, c))
        except (PerceptionError, TypeError, ValueError) as exc:
            raise UsageError(f"--grid {c}: {exc}") from exc
    scores = [ComboScore(params=c) for c in combos]
    from .inspect import info

    n_frames = sum(
        c["messages"]
        for c in info(path)["channels"]
        if c["topic"].endswith("/" + keys.CAMERA_DEPTH)
    )
    n_frames = math.ceil(n_frames / every)
    if max_frames is not None:
        n_frames = min(n_frames, max_frames)
    total = n_frames * len(combos)
    done = 0
    t_start = time.monotonic()
    truths: dict[str, WorldTruth] = {}
    latest: WorldTruth | None = None
    seen = used = 0
    with Recording(path) as rec:
        pattern = [f"{keys.ROOT}/*/{keys.CAMERA_DEPTH}", f"{keys.ROOT}/*/{keys.WORLD_TRUTH}"]
        for r in rec.messages(pattern):
            try:
                msg = decode_recorded(r, path)
            except MessageError as exc:
                print(f"leafbot sweep: skipped: {exc}", file=sys.stderr)
                continue
            if isinstance(msg, WorldTruth):
                latest = msg
                truths[str(msg.scene_seed)] = msg
                continue
            if not isinstance(msg, DepthFrame):
                continue
            seen += 1
            if (seen - 1) % every:
                continue
            if max_frames is not None and used >= max_frames:
                break
            truth = _truth_for(msg, truths, latest)
            try:
                depth = frame_depth_m(msg)
            except ValueError as exc:  # its array does not hold what it says
                print(f"leafbot sweep: skipped frame {msg.header.seq}: {exc}", file=sys.stderr)
                continue
            used += 1
            intr = msg.intrinsics.as_tuple()
            for det, s in zip(detectors, scores, strict=True):
                t0 = time.perf_counter()
                try:
                    result = det.detect(depth, intr)
                    pos = np.array(
                        [
                            to_candidate(i, d, msg.camera_pose).pose_base.position
                            for i, d in enumerate(result.detections)
                        ],
                        dtype=float,
                    ).reshape(-1, 3)
                except (PerceptionError, ValueError):
                    s.errors += 1
                    pos = np.zeros((0, 3))
                s.compute_s += time.perf_counter() - t0
                score_frame(pos, truth, match_m, s)
                done += 1
                if progress is not None:
                    progress(done, max(total, done), time.monotonic() - t_start)
    if used == 0:
        raise UsageError(f"{path} holds no camera/depth frames to sweep over")
    return scores


# --- output -----------------------------------------------------------------------------


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def format_table(scores: list[ComboScore]) -> str:
    names = list(scores[0].params) if scores else []
    head = "".join(f"{n:>14}" for n in names)
    lines = [
        f"{head}{'frames':>8}{'det/frame':>11}{'precision':>11}{'recall':>8}{'F1':>7}"
        f"{'err mm':>8}{'ms/frame':>10}"
    ]
    best = max(scores, key=lambda s: s.f1 or -1.0) if scores else None
    for s in scores:
        r = s.row()
        vals = "".join(f"{v!s:>14}" for v in s.params.values())
        mark = "  <- best F1" if s is best and s.f1 is not None else ""
        lines.append(
            f"{vals}{r['frames']:>8}{r['detections_per_frame']:>11.1f}"
            f"{_fmt(r['precision'], '.3f'):>11}{_fmt(r['recall'], '.3f'):>8}"
            f"{_fmt(r['f1'], '.3f'):>7}{_fmt(r['position_error_mm'], '.1f'):>8}"
            f"{r['ms_per_frame']:>10.0f}{mark}"
        )
    return "\n".join(lines)


def _colour(t: float) -> tuple[int, int, int]:
    """A perceptual-ish dark-blue -> green -> yellow ramp for t in [0, 1]."""
    stops = [(0.0, (68, 1, 84)), (0.5, (33, 145, 140)), (1.0, (253, 231, 37))]
    t = min(1.0, max(0.0, t))
    for (t0, c0), (t1, c1) in itertools.pairwise(stops):
        if t <= t1:
            f = (t - t0) / (t1 - t0)
            return tuple(int(a + (b - a) * f) for a, b in zip(c0, c1, strict=True))  # type: ignore[return-value]
    return stops[-1][1]


def write_heatmap(scores: list[ComboScore], grid: dict[str, list], out: str | Path) -> Path:
    """A PNG heat map over the first two grid keys (the best over any others)."""
    from PIL import Image, ImageDraw

    names = list(grid)
    xk = names[0]
    yk = names[1] if len(names) > 1 else None
    xs = grid[xk]
    ys = grid[yk] if yk else [""]
    metric = "F1" if any(s.has_truth for s in scores) else "detections/frame"

    def value(s: ComboScore) -> float:
        if metric == "F1":
            return s.f1 or 0.0
        return s.detections / s.frames if s.frames else 0.0

    cells: dict[tuple[int, int], float] = {}
    for s in scores:
        i = xs.index(s.params[xk])
        j = ys.index(s.params[yk]) if yk else 0
        cells[(i, j)] = max(cells.get((i, j), -math.inf), value(s))
    lo, hi = min(cells.values()), max(cells.values())
    cw, ch, left, top = 90, 50, 110, 50
    w, h = left + cw * len(xs) + 20, top + ch * len(ys) + 50
    img = Image.new("RGB", (w, h), "white")
    draw = ImageDraw.Draw(img)
    draw.text((10, 10), f"{metric} over {xk}" + (f" x {yk}" if yk else ""), fill="black")
    for (i, j), v in cells.items():
        t = (v - lo) / (hi - lo) if hi > lo else 1.0
        x0, y0 = left + i * cw, top + j * ch
        draw.rectangle([x0, y0, x0 + cw - 2, y0 + ch - 2], fill=_colour(t))
        draw.text((x0 + 8, y0 + ch // 2 - 6), f"{v:.3g}", fill="white" if t < 0.6 else "black")
    for i, x in enumerate(xs):
        draw.text((left + i * cw + 8, top + ch * len(ys) + 6), str(x), fill="black")
    draw.text((left, top + ch * len(ys) + 24), xk, fill="black")
    for j, y in enumerate(ys):
        draw.text((8, top + j * ch + ch // 2 - 6), f"{yk}={y}" if yk else "", fill="black")
    out = Path(out)
    img.save(out)
    return out


def progress_bar(stream=sys.stderr) -> Callable[[int, int, float], None]:
    def show(done: int, total: int, elapsed_s: float) -> None:
        width = 30
        filled = int(width * done / total) if total else width
        eta = elapsed_s / done * (total - done) if done else 0.0
        stream.write(
            f"\r[{'#' * filled}{'-' * (width - filled)}] {done}/{total} runs  "
            f"{elapsed_s:6.0f} s elapsed, ~{eta:.0f} s left   "
        )
        if done >= total:
            stream.write("\n")
        stream.flush()

    return show


def sweep_command(
    path: str,
    grid_specs: list[str],
    method: str = "paper",
    every: int = 1,
    max_frames: int | None = None,
    heatmap: str | None = None,
    as_json: bool = False,
    match_m: float = 0.02,
) -> int:
    try:
        grid = parse_grid(grid_specs)
        out = Path(heatmap) if heatmap else Path(path).with_suffix(".sweep.png")
        if out.suffix.lower() != ".png":
            raise UsageError(f"--heatmap {out}: the heat map is a .png")
        if not out.parent.is_dir():
            raise UsageError(f"--heatmap {out}: no folder {out.parent}")
        scores = sweep(
            path,
            grid,
            method=method,
            every=every,
            max_frames=max_frames,
            match_m=match_m,
            progress=progress_bar(),
        )
    except RecorderError as exc:
        print(f"\nleafbot sweep: {exc}", file=sys.stderr)
        return 1
    # the table first: the sweep's work is not lost if the picture cannot be written
    if as_json:
        print(json.dumps([s.row() for s in scores], indent=2))
    else:
        print(format_table(scores))
        if not any(s.has_truth for s in scores):
            print("(no world/truth in the recording: detections are counted, not scored)")
    try:
        png = write_heatmap(scores, grid, out)
    except (OSError, ValueError) as exc:
        print(f"leafbot sweep: the heat map {out} was not written: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {png}", file=sys.stderr if as_json else sys.stdout)
    return 0


__all__ = ["ComboScore", "parse_grid", "sweep", "sweep_command", "write_heatmap"]
