"""`leafbot world render`: one simulated scene written as files a person or `leafbot detect`
can open. `leafbot world` without a tool runs the world service."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from leafbot.services.world.views import View

DRAW_VISIBLE_FRACTION = 0.2


def add_tools(world_parser: argparse.ArgumentParser) -> None:
    tools = world_parser.add_subparsers(dest="world_tool", metavar="TOOL")
    p = tools.add_parser(
        "render",
        help="write one scene as a depth archive (.npz), a cloud (.ply) and its truth (.json)",
    )
    p.add_argument("--seed", type=int, required=True, help="the canopy's seed (>= 0)")
    p.add_argument(
        "--distance",
        type=float,
        required=True,
        metavar="D",
        help="metres from the camera to the canopy's front (0.1-3.0)",
    )
    p.add_argument("--outdoor", action="store_true", help="ground and far trees, sunlit noise")
    p.add_argument("--crop", default="avocado", help="avocado, clementine, lemon or grapefruit")
    p.add_argument("--width", type=int, default=848, choices=(848, 640), help="image width, px")
    p.add_argument("--ideal", action="store_true", help="no sensor noise or random artefacts")
    p.add_argument("--out", default=".", metavar="DIR", help="where to write (default .)")
    p.add_argument("--name", help="file stem (default <crop>-s<seed>-<distance>mm[-outdoor])")
    p.add_argument("--image", action="store_true", help="also a PNG with the true leaves outlined")
    p.set_defaults(func=render_command)


def render_command(args: argparse.Namespace) -> int:
    from leafbot.services.world.errors import WorldError
    from leafbot.services.world.views import render_view

    name = args.name or (
        f"{args.crop}-s{args.seed}-{round(args.distance * 1000)}mm"
        + ("-outdoor" if args.outdoor else "")
    )
    out = Path(args.out)
    t0 = time.monotonic()
    print(f"rendering {name} ...", file=sys.stderr, flush=True)
    try:
        view = render_view(
            args.seed,
            args.distance,
            outdoor=args.outdoor,
            crop=args.crop,
            width_px=args.width,
            noise=not args.ideal,
        )
    except WorldError as exc:
        print(f"leafbot world render: {exc}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    written = write_view(view, out, name, image=args.image)
    half = sum(1 for leaf in view.leaves if leaf.visible_fraction >= 0.5)
    print(
        f"{len(view.leaves)} leaves in view, {half} with half their blade visible; "
        f"{int((view.depth_m > 0).sum())} valid pixels ({time.monotonic() - t0:.1f} s)"
    )
    for path in written:
        print(f"  {path}")
    return 0


def write_view(view: View, out: Path, name: str, image: bool = False) -> list[Path]:
    """`<name>.npz` (depth_mm uint16, intrinsics), `<name>.ply`, `<name>.json` (+ `.png`)."""
    k = view.intrinsics
    depth_mm = np.round(view.depth_m * 1000.0).clip(0, 65535).astype(np.uint16)
    paths = [out / f"{name}.npz", out / f"{name}.ply", out / f"{name}.json"]
    np.savez_compressed(
        paths[0],
        depth_mm=depth_mm,
        intrinsics=np.array([k.fx, k.fy, k.cx, k.cy, k.width, k.height], dtype=np.float64),
    )
    write_ply(paths[1], view.points_m())
    paths[2].write_text(json.dumps(view.truth_dict(), indent=1) + "\n")
    if image:
        paths.append(out / f"{name}.png")
        write_truth_png(paths[3], view)
    return paths


def write_ply(path: Path, points_m: np.ndarray) -> None:
    """A binary little-endian PLY of float32 x, y, z (what Open3D and CloudCompare read)."""
    pts = np.ascontiguousarray(points_m, dtype="<f4")
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment leafbot world render, camera frame, m\n"
        f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\n"
        "end_header\n"
    )
    with path.open("wb") as f:
        f.write(header.encode("ascii"))
        f.write(pts.tobytes())


def write_truth_png(path: Path, view: View) -> None:
    """The depth image with each true leaf's visible blade outlined and, for leaves at least
    `DRAW_VISIBLE_FRACTION` visible, the midrib drawn from the blade start (red dot) to the
    tip and the petiole base as a small square."""
    from PIL import Image, ImageDraw

    from leafbot.images import depth_rgb, outline, palette, project_px

    k = view.intrinsics
    rgb = depth_rgb(view.depth_m)
    colours = palette(len(view.leaves))
    for i, leaf in enumerate(view.leaves):
        rgb[outline(view.leaf_id == leaf.leaf_id)] = colours[i]
    img = Image.fromarray(rgb)
    draw = ImageDraw.Draw(img)

    def uv(p: np.ndarray) -> tuple[float, float] | None:
        return project_px(p, k.fx, k.fy, k.cx, k.cy)

    for i, leaf in enumerate(view.leaves):
        if leaf.visible_fraction < DRAW_VISIBLE_FRACTION:
            continue
        colour = tuple(int(c) for c in colours[i])
        a, b = uv(leaf.blade_start_m), uv(leaf.blade_start_m + leaf.length_m * leaf.axis)
        if a and b:
            draw.line([a, b], fill=colour, width=1)
        if a:
            draw.ellipse([a[0] - 2, a[1] - 2, a[0] + 2, a[1] + 2], fill=(255, 0, 0))
        if c := uv(leaf.petiole_base_m):
            draw.rectangle([c[0] - 2, c[1] - 2, c[0] + 2, c[1] + 2], outline=colour)
    img.save(path)
