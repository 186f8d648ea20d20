"""`leafbot world render` and the views behind it: files a user and `leafbot detect` open."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from leafbot.cli import main
from leafbot.services.world.errors import InvalidParameterError
from leafbot.services.world.views import check_distance, render_view


def test_render_writes_a_depth_archive_a_cloud_and_truth_that_agree(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["world", "render", "--seed", "3", "--distance", "0.25", "--out", str(tmp_path),
               "--image"])  # fmt: skip
    assert rc == 0
    stem = tmp_path / "avocado-s3-250mm"
    archive = np.load(f"{stem}.npz")
    depth_mm, intr = archive["depth_mm"], archive["intrinsics"]
    assert depth_mm.dtype == np.uint16 and depth_mm.shape == (480, 848)
    assert list(intr) == [425.0, 425.0, 423.0, 240.0, 848.0, 480.0]
    cloud = np.asarray(o3d.io.read_point_cloud(f"{stem}.ply").points)
    assert len(cloud) == int((depth_mm > 0).sum())
    # the cloud is the archive's valid pixels back-projected (mm quantisation apart)
    assert abs(np.median(cloud[:, 2]) - np.median(depth_mm[depth_mm > 0]) / 1000) < 0.002
    truth = json.loads(Path(f"{stem}.json").read_text())
    leaves = truth["leaves"]
    half = [leaf for leaf in leaves if leaf["visible_fraction"] >= 0.5]
    assert len(half) >= 10  # the density: >= 10 leaves half visible from 0.25 m
    for leaf in leaves:
        assert set(leaf) >= {"centre", "normal", "axis", "length", "width", "petiole_base",
                             "blade_start", "visible_fraction"}  # fmt: skip
        assert abs(np.linalg.norm(leaf["normal"]) - 1) < 1e-3
        assert 0.2 < leaf["centre"][2] < 0.6  # in the camera frame, in front of it
    assert Path(f"{stem}.png").stat().st_size > 0
    assert "with half their blade visible" in capsys.readouterr().out


def test_the_rendered_archive_is_a_leafbot_detect_input(tmp_path: Path) -> None:
    assert main(["world", "render", "--seed", "5", "--distance", "0.3", "--out",
                 str(tmp_path), "--name", "s5"]) == 0  # fmt: skip
    assert main(["detect", str(tmp_path / "s5.npz"), "--out", str(tmp_path / "det")]) == 0
    found = json.loads((tmp_path / "det" / "s5.json").read_text())["candidates"]
    truth = json.loads((tmp_path / "s5.json").read_text())["leaves"]
    centres = np.array([leaf["centre"] for leaf in truth])
    near = [np.min(np.linalg.norm(centres - c["position"], axis=1)) < 0.02 for c in found]
    # the conventions agree (frame, units, intrinsics): most detections sit on a true leaf;
    # how well perception does is `leafbot bench perception`'s business (0.71 here)
    assert len(found) >= 5 and np.mean(near) > 0.6


def test_outdoor_far_and_the_other_crops_and_widths() -> None:
    view = render_view(4, 1.2, outdoor=True, crop="lemon", width_px=640)
    assert view.depth_m.shape == (480, 640)
    z = view.depth_m[view.depth_m > 0]
    assert np.median(z) > 1.0  # canopy and beyond, no lab wall at 1-2 m in between
    assert view.crop == "lemon" and len(view.leaves) > 10


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--seed", "-1", "--distance", "0.3"], "seed must be a non-negative int"),
        (["--seed", "1", "--distance", "0"], "inside the canopy"),
        (["--seed", "1", "--distance", "9"], "0.1..3.0 m"),
        (["--seed", "1", "--distance", "0.3", "--crop", "banana"], "unknown crop 'banana'"),
    ],
)
def test_bad_input_is_a_clear_error(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["world", "render", *args, "--out", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_distance_checks() -> None:
    assert check_distance(0.25) == 0.25
    for bad in (float("nan"), -0.2, 0.05, 3.5):
        with pytest.raises(InvalidParameterError):
            check_distance(bad)
    with pytest.raises(InvalidParameterError, match="width_px"):
        render_view(1, 0.3, width_px=1280)
