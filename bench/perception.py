"""`leafbot bench perception`: both perception methods on seeded simulated canopies.

Scenes come from the world simulator: a dense avocado canopy (`generate_canopy`, leaves
overlapping in layers, petioles and branches), seen by the D435i model of the renderer
(noise sigma(z) = z^2 * 0.08 / (fx * 0.05), holes and flying pixels at depth edges,
petiole dropout, the invalid left band, 1 mm quantisation). Indoor scenes put the front of
the canopy 0.2-0.3 m from the camera in front of a wall; outdoor scenes 0.5-1.6 m, with
ground and far trees behind and the noise raised by `sunlight_factor` (1.5 by default,
*unverified*: FACTS.md only says sunlight worsens it). The camera looks at a jittered
point of the canopy from a slightly oblique direction.

The reported seeds (`--seeds`, default 1000-1009) are kept apart from the seeds the
default method's parameters were chosen on (0-99): `--tune` runs the latter.

`--cores N` pins the run to N of the machine's cores and Open3D's (OpenMP) threads to N,
for both methods: the issue's time goal is on one core (`--cores 1`). The default method
is single-threaded numpy; the paper's DBSCAN and outlier removal use Open3D's threads.

Besides the table, per method and range: the false detections by what they show
(duplicate fragments of a found leaf, branches, background, two things as one), and how
many midribs came out reversed (stem and tip swapped) with the error of the rest.
`--images DIR` writes a picture per scene and method, `<range>-<seed>-<method>.png`: the
depth image with every detection tinted by its outcome (green: a leaf; orange, red, blue,
magenta, cyan: a false one by kind, as in `KIND_COLOURS`), the leaves seen half or more
that nothing found outlined in yellow, each detection's midrib and stem point, and a
caption with the frame's counts.

The paper method runs with its indoor defaults indoors and with parameters retuned for
distance outdoors (`PAPER_OUTDOOR`), as the paper itself had to.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# The two ranges, and "home": the robot's own view of the demo's canopy from its
# home pose (world.distance_m 0.40; the nearest leaves about 0.30 m, a median depth about
# 0.40 m), which lies between them. Full resolution there (a decimated pixel would exceed
# max_pixel_m), so the slowest of the three; not run unless asked for.
RANGES_M: dict[str, tuple[float, float]] = {
    "indoor": (0.2, 0.3),
    "outdoor": (0.5, 1.6),
    "home": (0.36, 0.44),
}
DEFAULT_RANGES = ("indoor", "outdoor")
REPORT_SEEDS = range(1000, 1010)
SCENE_BATCH = 10  # frames made at a time, each method then timed over them in turn
TUNE_SEEDS = range(0, 100)
# The paper retuned for distance: a farther background cut, coarser voxels, larger eps,
# fewer MinPoints (*unverified*: the paper gives no values). Chosen on the outdoor tuning
# scenes 0-7 (`run_bench` of the paper method on them per value), recall of leaves seen
# half or more /
# precision over voxel 4-12 mm, eps 6-20 mm, MinPoints 3-6: 10 mm, 9 mm, 3 gave
# 0.641 / 0.346, the best recall and F1; eps must stay just under the voxel (10 mm, 10 mm:
# 0.374; 11 mm: 0.135), and the values used before (8 mm, 20 mm, 6), which merged the
# canopy into a few clusters of too many points, found 0.006.
PAPER_OUTDOOR = {
    "max_distance_m": 2.0,
    "voxel_m": 0.010,
    "eps_m": 0.009,
    "min_points": 3,
    "min_cluster_points": 10,
}


#: The pictures' colours (RGB): a detection matched to a leaf, a false one by what it shows
#: (scoring.FALSE_KINDS), and the outline of a leaf seen half or more that nothing found.
KIND_COLOURS: dict[str, tuple[int, int, int]] = {
    "leaf": (40, 200, 70),
    "duplicate": (255, 150, 0),
    "branch": (230, 30, 30),
    "background": (50, 110, 255),
    "mixed": (220, 50, 220),
    "other": (0, 210, 210),
    "missed": (255, 240, 0),
}


@dataclass(frozen=True)
class Scene:
    """One rendered frame and its truth, all in the camera frame."""

    seed: int
    range_name: str
    distance_m: float
    depth_m: np.ndarray
    intrinsics: tuple[float, float, float, float, int, int]
    leaf_id: np.ndarray
    leaves: tuple  # of scoring.TruthLeaf


def make_scene(seed: int, range_name: str, *, sunlight_factor: float = 1.5) -> Scene:
    """Render the scene `seed` of `range_name` ('indoor', 'outdoor' or 'home')."""
    from leafbot.services.perception.scoring import TruthLeaf
    from leafbot.services.world.canopy import generate_canopy
    from leafbot.services.world.render import D435Model, DepthRenderer, intrinsics_d435
    from leafbot.services.world.views import leaves_in_view, view_pose

    lo, hi = RANGES_M[range_name]
    rng = np.random.default_rng([seed, list(RANGES_M).index(range_name)])
    canopy = generate_canopy(seed)
    distance = float(rng.uniform(lo, hi))
    cam, quat = view_pose(canopy, distance, rng)
    outdoor = range_name == "outdoor"
    model = D435Model(sunlight_factor=sunlight_factor if outdoor else 1.0)
    renderer = DepthRenderer(
        canopy, background="outdoor" if outdoor else "indoor", model=model, seed=seed
    )
    k = intrinsics_d435()
    frame = renderer.render(cam, quat, k, np.random.default_rng([seed, 7]))
    leaves = tuple(
        TruthLeaf(
            leaf_id=v.leaf_id,
            centre_m=v.centre_m,
            normal=v.normal,
            axis=v.axis,
            stem_m=v.blade_start_m,
            length_m=v.length_m,
            width_m=v.width_m,
            # seen fraction of the blade x fraction in the image x fraction with a depth
            visible=v.visible_fraction,
        )
        for v in leaves_in_view(canopy, frame.leaf_id, cam, quat, k, frame.depth_m)
    )
    return Scene(seed, range_name, distance, frame.depth_m, tuple(k), frame.leaf_id, leaves)


def _paper_params(range_name: str) -> dict:
    return dict(PAPER_OUTDOOR) if range_name == "outdoor" else {}


def run_bench(
    seeds: Sequence[int],
    ranges: Sequence[str],
    methods: Sequence[str],
    *,
    default_params: dict | None = None,
    sunlight_factor: float = 1.5,
    repeats: int = 1,
    progress: bool = False,
    images: Path | None = None,
) -> dict[tuple[str, str], dict[str, float]]:
    """Score each method on each range; returns {(method, range): summary}. With `images`,
    a picture per scene and method goes there (`scored_picture`)."""
    from leafbot.services.perception.scoring import Score, score_frame
    from leafbot.services.perception.service import make_detector

    out: dict[tuple[str, str], dict[str, float]] = {}
    for range_name in ranges:
        detectors = {
            m: make_detector(m, _paper_params(range_name) if m == "paper" else default_params)
            for m in methods
        }
        scores = {m: Score() for m in methods}
        times: dict[str, list[float]] = {m: [] for m in methods}
        # Each method runs over a batch of frames in a pass of its own, the frames made
        # first, as a robot runs one method frame after frame. Timed one after the other
        # on each frame, each ran just after the other's and the scene's rendering had
        # churned the memory: held out, outdoors, one core, six runs each, the default's
        # median 60.5-76.6 ms a frame (51.8 and 52.4 alone), in passes 47.4-76.0 (median 51.5);
        # the paper's 596-779, in passes 453-658
        for i in range(0, len(seeds), SCENE_BATCH):
            batch = list(seeds[i : i + SCENE_BATCH])
            scenes = [make_scene(s, range_name, sunlight_factor=sunlight_factor) for s in batch]
            for m, det in detectors.items():
                for seed, scene in zip(batch, scenes, strict=True):
                    for _ in range(repeats):
                        t0 = time.perf_counter()
                        result = det.detect(scene.depth_m, scene.intrinsics)
                        times[m].append((time.perf_counter() - t0) * 1e3)
                    frame = score_frame(
                        result.detections, scene.leaves, leaf_id_image=scene.leaf_id
                    )
                    scores[m].add(frame)
                    if images is not None:
                        name = f"{range_name}-{seed}-{m}.png"
                        scored_picture(scene, result.detections, frame, m).save(images / name)
                    if progress:
                        print(
                            f"  {range_name} seed {seed} {m}: {frame.found_visible}/"
                            f"{frame.visible_leaves} found, {frame.correct_detections}/"
                            f"{frame.detections} right, {times[m][-1]:.0f} ms",
                            flush=True,
                        )
        for m in methods:
            summary = scores[m].summary()
            summary["median_ms"] = float(np.median(times[m]))
            summary["p90_ms"] = float(np.percentile(times[m], 90))
            out[(m, range_name)] = summary
    return out


def scored_picture(scene: Scene, detections: Sequence[Any], frame: Any, method: str) -> Any:
    """A PIL image of one scored frame (see the module docs): `frame` is the FrameScore of
    `detections` on `scene`, scored with its leaf_id image."""
    from PIL import Image, ImageDraw

    from leafbot.images import depth_rgb, draw_midribs, outline

    h, w = scene.depth_m.shape
    rgb = depth_rgb(scene.depth_m)
    colours, kinds = [], []
    for i, d in enumerate(detections):
        kind = "leaf" if i in frame.matches else frame.false_kinds.get(i, "other")
        kinds.append(kind)
        colour = np.array(KIND_COLOURS[kind], np.uint8)
        colours.append(colour)
        if d.pixel_indices is None:
            continue
        mask = np.zeros(h * w, bool)
        mask[d.pixel_indices[(d.pixel_indices >= 0) & (d.pixel_indices < h * w)]] = True
        mask = mask.reshape(h, w)
        rgb[mask] = (rgb[mask] // 2 + colour // 2).astype(np.uint8)
        rgb[outline(mask)] = colour
    found = set(frame.matches.values())
    for leaf in scene.leaves:
        if leaf.visible >= 0.5 and leaf.leaf_id not in found:
            rgb[outline(scene.leaf_id == leaf.leaf_id)] = KIND_COLOURS["missed"]
    band = 30
    image = Image.new("RGB", (w, h + band))
    image.paste(Image.fromarray(rgb), (0, band))
    draw = ImageDraw.Draw(image)
    fx, fy, cx, cy = scene.intrinsics[:4]
    # (darker than the tint, to stand out on it)
    draw_midribs(draw, detections, (fx, fy, cx, cy + band), [c // 3 for c in colours])
    false = ", ".join(f"{kinds.count(k)} {k}" for k in KIND_COLOURS if k != "leaf" and k in kinds)
    draw.text(
        (4, 2),
        f"{scene.range_name} seed {scene.seed} ({scene.distance_m:.2f} m), {method}: "
        f"{frame.found_visible} of {frame.visible_leaves} leaves seen half or more found, "
        f"{len(detections) - frame.correct_detections} of {len(detections)} detections false"
        + (f" ({false})" if false else ""),
        fill=(255, 255, 255),
    )
    x = 4
    for k, colour in KIND_COLOURS.items():
        draw.text((x, 16), k, fill=colour)
        x += 8 + int(draw.textlength(k))
    return image


_COLUMNS = (
    ("recall", "recall", "{:.3f}"),
    ("precision", "prec", "{:.3f}"),
    ("dx_mm", "|dx|mm", "{:.1f}"),
    ("dy_mm", "|dy|mm", "{:.1f}"),
    ("dz_mm", "|dz|mm", "{:.1f}"),
    ("pos_mm", "pos mm", "{:.1f}"),
    ("normal_deg", "normal°", "{:.1f}"),
    ("midrib_deg", "midrib°", "{:.1f}"),
    ("stem_median_mm", "stem p50mm", "{:.1f}"),
    ("median_ms", "p50 ms", "{:.1f}"),
    ("p90_ms", "p90 ms", "{:.1f}"),
)


def format_table(results: dict[tuple[str, str], dict[str, float]]) -> str:
    from leafbot.services.perception.scoring import (
        DEPTH_BINS_M,
        FALSE_KINDS,
        depth_bins,
        view_bins,
    )

    header = f"{'method':<8} {'range':<8} {'leaves':>6} " + " ".join(
        f"{h:>10}" for _, h, _ in _COLUMNS
    )
    lines = [header, "-" * len(header)]
    for (method, range_name), s in results.items():
        cells = []
        for key, _, fmt in _COLUMNS:
            value = s.get(key, float("nan"))
            cells.append(f"{'-' if math.isnan(value) else fmt.format(value):>10}")
        lines.append(f"{method:<8} {range_name:<8} {int(s['visible']):>6} " + " ".join(cells))
    for (method, range_name), s in results.items():
        bins = []
        for lo, hi, name in view_bins():
            n = int(s.get(f"visible_view_{name}", 0))
            r = s.get(f"recall_view_{name}", float("nan"))
            bins.append(f"{lo:.0f}-{hi:.0f} deg {'-' if math.isnan(r) else f'{r:.3f}'} ({n})")
        lines.append(f"recall by view ({method}, {range_name}; blade normal to line of sight, "
                     f"leaves): " + ", ".join(bins))  # fmt: skip
        # by depth: only the bins that hold leaves (indoors all lie in the first)
        bins = []
        for lo, hi, name in depth_bins():
            n = int(s.get(f"visible_depth_{name}", 0))
            if n:
                r = s[f"recall_depth_{name}"]
                upper = f"-{hi:.1f} m" if hi < DEPTH_BINS_M[-1] else " m and beyond"
                bins.append(f"{lo:.1f}{upper} {r:.3f} ({n})")
        if len(bins) > 1:
            lines.append(f"recall by depth ({method}, {range_name}; blade centre, leaves): "
                         + ", ".join(bins))  # fmt: skip
        # what the false detections show (known only where they were scored by pixels:
        # then every false one has its kind)
        kinds = {k: int(s.get(f"false_{k}", 0)) for k in FALSE_KINDS}
        if false := sum(kinds.values()):
            lines.append(
                f"false detections ({method}, {range_name}): {false} of "
                f"{int(s['detections'])}: " + ", ".join(f"{n} {k}" for k, n in kinds.items())
            )
        flips = s.get("midrib_flips", float("nan"))
        if not math.isnan(flips):
            lines.append(
                f"midrib ({method}, {range_name}): {100 * flips:.1f} % reversed (stem and tip "
                f"swapped), the rest a mean {s['midrib_unflipped_deg']:.1f} deg (median "
                f"{s['midrib_unflipped_median_deg']:.1f})"
            )
    ranges = sorted({r for _, r in results}, key=list(RANGES_M).index)
    for range_name in ranges:
        paper = results.get(("paper", range_name))
        default = results.get(("default", range_name))
        if paper and default and default["median_ms"] > 0:
            lines.append(
                f"time ratio paper/default ({range_name}, median): "
                f"{paper['median_ms'] / default['median_ms']:.1f}x"
            )
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=int, nargs="+", help="scene seeds (default 1000-1009)")
    p.add_argument("--count", type=int, help="use this many seeds from the first one")
    p.add_argument("--tune", action="store_true", help="the tuning seeds 0-99 instead")
    p.add_argument("--ranges", nargs="+", choices=list(RANGES_M), default=list(DEFAULT_RANGES),
                   help="indoor 0.2-0.3 m, outdoor 0.5-1.6 m (the default: both), home "
                   "0.36-0.44 m (the robot's own view)")  # fmt: skip
    p.add_argument(
        "--methods", nargs="+", choices=("paper", "default"), default=["paper", "default"]
    )
    p.add_argument("--set", dest="params", action="append", default=[], metavar="KEY=VALUE",
                   help="a parameter of the default method (repeatable)")  # fmt: skip
    p.add_argument("--sunlight", type=float, default=1.5, help="outdoor noise factor")
    p.add_argument("--repeats", type=int, default=1, help="timed runs per frame and method")
    p.add_argument("--progress", action="store_true", help="print each frame's outcome")
    p.add_argument("--images", metavar="DIR",
                   help="write a picture of each scored frame here: "
                   "<range>-<seed>-<method>.png")  # fmt: skip
    p.add_argument("--cores", type=int, default=0,
                   help="pin the run to this many cores, Open3D's threads too "
                   "(0: as started)")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from leafbot.services.perception.leafseg import parse_params

    cores = _pin(args.cores)
    images = Path(args.images) if args.images else None
    if images is not None:
        images.mkdir(parents=True, exist_ok=True)
    seeds = list(args.seeds) if args.seeds else list(TUNE_SEEDS if args.tune else REPORT_SEEDS)
    if args.count:
        seeds = list(range(seeds[0], seeds[0] + args.count)) if not args.seeds else seeds
        seeds = seeds[: args.count]
    results = run_bench(
        seeds,
        args.ranges,
        args.methods,
        default_params=parse_params(args.params),
        sunlight_factor=args.sunlight,
        repeats=args.repeats,
        progress=args.progress,
        images=images,
    )
    print(
        f"seeds {seeds[0]}..{seeds[-1]} ({len(seeds)} scenes per range); wall-clock times "
        f"on {cores}"
    )
    print(format_table(results))
    if images is not None:
        print(f"pictures: {images}/<range>-<seed>-<method>.png")
    return 0


def _pin(n: int) -> str:
    """Pin this process to its first `n` allowed cores (0: leave it) and say where it runs.
    Open3D's OpenMP reads its thread count when it loads: it must not be loaded yet."""
    allowed = sorted(os.sched_getaffinity(0))
    if n <= 0:
        return f"{len(allowed)} cores (as started)"
    if n > len(allowed):
        raise SystemExit(f"leafbot bench perception: --cores {n}, but {len(allowed)} are allowed")
    if "open3d" in sys.modules:
        raise SystemExit("leafbot bench perception: --cores must be set before Open3D loads")
    os.environ["OMP_NUM_THREADS"] = str(n)
    os.sched_setaffinity(0, allowed[:n])
    return f"{n} core{'s' if n > 1 else ''} (cpu {', '.join(map(str, allowed[:n]))})"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="leafbot bench perception", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
