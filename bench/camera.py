"""`leafbot bench camera`: how fast the synthetic D435i renders the simulated canopy.

The canopy the demo uses (`world.distance_m` in front of the home camera) is rendered from
camera poses along a slow joint sweep around home, so every frame needs fresh geometry
("moving": the whole tree is in view), along the home camera's axis from the home pose
to 0.15 m closer ("approaching": the canopy's centre from 0.40 to 0.25 m away, a patch of
it in view, as during an approach), and from one pose over and over ("at rest": the
geometry is cached and only the sensor model runs), by the renderer the camera service uses
(`backend="auto"`: OpenGL rasterisation where it works). Baseline in the same run: the
same moving frames ray cast by Open3D, one ray per pixel (`adaptive=False`), and the
adaptive ray casting that was the default before rasterisation. Each figure is the median
of `--runs` runs of `--frames` frames; the goal is 30 frames per second (the camera's rate).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from typing import NamedTuple

import numpy as np

GOAL_FPS = 30.0


class _Camera(NamedTuple):
    position: np.ndarray
    quat_xyzw: np.ndarray


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=1, help="scene seed (default 1)")
    p.add_argument("--frames", type=int, default=20, help="frames per run (default 20)")
    p.add_argument("--runs", type=int, default=5, help="runs per figure (default 5)")
    p.add_argument("--width", type=int, default=848, choices=(848, 640))


def run(args: argparse.Namespace) -> int:
    from scipy.spatial.transform import Rotation

    from leafbot import config
    from leafbot.services.world.layout import arm_model, make_canopy
    from leafbot.services.world.render import DepthRenderer, intrinsics_d435

    cfg = config.load()
    model = arm_model(cfg)
    canopy = make_canopy(cfg, args.seed, model)
    k = intrinsics_d435(args.width)
    # an approach-like sweep: every frame a little further along (0.5 mrad per joint)
    steps = np.linspace(0.0, 1.0, args.frames)[:, None] * np.array([0.05, 0.04, -0.04, 0, 0.03, 0])
    poses = [model.fk(model.home_q + s, "camera") for s in steps]
    home = model.fk(model.home_q, "camera")
    forward = Rotation.from_quat(home.quat_xyzw).as_matrix()[:, 2]
    closer = [
        _Camera(home.position + d * forward, home.quat_xyzw)
        for d in np.linspace(0.0, 0.15, args.frames)
    ]

    def fps(renderer: DepthRenderer, path: list, moving: bool, rng: np.random.Generator) -> float:
        t0 = time.perf_counter()
        for i in range(args.frames):
            cam = path[i if moving else 0]
            renderer.render(cam.position, cam.quat_xyzw, k, rng)
        return args.frames / (time.perf_counter() - t0)

    default = DepthRenderer(canopy)
    per_pixel = DepthRenderer(canopy, backend="raycast", adaptive=False)
    adaptive = DepthRenderer(canopy, backend="raycast")
    results: dict[str, list[float]] = {
        f"moving ({default.backend})": [],
        "moving, a ray per pixel": [],
        "moving, adaptive rays": [],
        f"approaching ({default.backend})": [],
        "approaching, adaptive rays": [],
        f"at rest ({default.backend})": [],
    }
    valid = []
    for r in range(args.runs):
        print(f"run {r + 1}/{args.runs}", file=sys.stderr, flush=True)
        rng = np.random.default_rng(r)
        moving, base_name, adaptive_name, closing, closing_rays, rest = results
        results[moving].append(fps(default, poses, True, rng))
        results[base_name].append(fps(per_pixel, poses, True, rng))
        results[adaptive_name].append(fps(adaptive, poses, True, rng))
        results[closing].append(fps(default, closer, True, rng))
        results[closing_rays].append(fps(adaptive, closer, True, rng))
        results[rest].append(fps(default, poses, False, rng))
        frame = default.render(poses[0].position, poses[0].quat_xyzw, k, rng)
        valid.append(float((frame.depth_m > 0).mean()))
    base = statistics.median(results["moving, a ray per pixel"])
    print(
        f"synthetic D435i, {k.width}x{k.height}, scene {args.seed} ({len(canopy.leaves)} leaves, "
        f"{statistics.median(valid) * 100:.0f} % valid pixels), renderer {default.backend}, "
        f"medians of {args.runs} runs x {args.frames} frames"
    )
    print(f"{'':28} {'fps':>7} {'ms/frame':>9} {'vs per-pixel':>13} {'vs 30 Hz':>9}")
    for name, values in results.items():
        f = statistics.median(values)
        print(f"{name:28} {f:7.1f} {1000 / f:9.1f} {f / base:12.2f}x {f / GOAL_FPS:8.2f}x")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="leafbot bench camera", description=__doc__)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
