"""The synthetic camera: frames of the world's canopy, none between a cut and the world's
judgement of it (a frame then would still show the severed leaves)."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import pytest

from leafbot import config
from leafbot.schemas import CutOutcome, CutterStatus, Header, Pose, WorldTruth
from leafbot.services.camera import service as camera


def _h(stamp_ns: int) -> Header:
    return Header(stamp_ns=stamp_ns, seq=1, frame_id="base", source="t")


def _status(count: int, stamp_ns: int) -> CutterStatus:
    return CutterStatus(
        header=_h(stamp_ns),
        state="SAFE",
        armed=False,
        switch_armed=True,
        gate_pulse_us=1000,
        gates_closed=False,
        cut_count=count,
    )


def _outcome(severed: list[int], stamp_ns: int) -> CutOutcome:
    return CutOutcome(
        header=_h(stamp_ns),
        scene_seed=11,
        cut_index=1,
        target_id=severed[0] if severed else None,
        category="clean" if severed else "miss",
        captured_ids=severed,
        severed_ids=severed,
        collateral_ids=[],
        collision=False,
        cutter_pose=Pose(position=(0.4, 0.0, 0.3)),
    )


def _truth(removed: list[int]) -> WorldTruth:
    return WorldTruth(header=_h(0), scene_seed=11, crop="avocado", leaves=[], removed_ids=removed)


def _at(cam: camera.SyntheticCamera, joints) -> None:
    from leafbot.schemas import ArmState

    cam.on_arm(
        ArmState(
            header=_h(0),
            joints_rad=[float(v) for v in joints],
            tool_pose=Pose(position=(0.0, 0.0, 0.0)),
            moving=False,
        )
    )


@pytest.fixture(scope="module")
def cam_factory():
    ctx = SimpleNamespace(config=config.load(environ={}), stop=threading.Event())

    def make() -> camera.SyntheticCamera:
        cam = camera.SyntheticCamera(ctx)
        cam.on_truth(_truth([]))
        cam._apply_truth()  # the scene's renderer
        return cam

    return make


def test_no_frame_between_a_cut_and_its_judgement(cam_factory) -> None:
    cam = cam_factory()
    cam.on_cutter(_status(3, 100))  # the first status: a count, not a cut
    assert not cam.waiting_for_cut()
    cam.on_cutter(_status(4, 200))  # a cut
    assert cam.waiting_for_cut()
    cam.on_outcome(_outcome([7], 300))  # judged: leaf 7 severed ...
    assert cam.waiting_for_cut()  # ... but the truth without it has not come
    cam.on_truth(_truth([7]))
    cam._apply_truth()
    assert not cam.waiting_for_cut()
    assert cam.removed == {7}
    # a cut that severed nothing: frames again as soon as it is judged
    cam.on_cutter(_status(5, 400))
    assert cam.waiting_for_cut()
    cam.on_outcome(_outcome([], 500))
    assert not cam.waiting_for_cut()


def test_a_judgement_that_came_before_the_cutters_report_counts(cam_factory) -> None:
    cam = cam_factory()
    cam.on_cutter(_status(0, 100))
    cam.on_outcome(_outcome([], 300))  # the world's outcome overtook the cutter's status
    cam.on_cutter(_status(1, 200))
    assert not cam.waiting_for_cut()


def test_frames_go_on_when_the_world_never_judges_or_the_scene_changes(
    cam_factory, monkeypatch
) -> None:
    from leafbot.services.world.layout import arm_model

    cam = cam_factory()
    _at(cam, arm_model(config.load(environ={})).home_q)
    assert cam.grab() is not None
    cam.on_cutter(_status(0, 100))
    cam.on_cutter(_status(1, 200))
    assert cam.grab() is None  # a cut not judged: no frame
    monkeypatch.setattr(camera, "CUT_JUDGED_MAX_S", -1.0)  # (the limit past at once)
    assert cam.grab() is not None  # the world never judged it: frames go on
    monkeypatch.undo()
    cam.on_cutter(_status(2, 300))
    assert cam.waiting_for_cut()
    cam.on_truth(WorldTruth(header=_h(0), scene_seed=12, crop="avocado", leaves=[], removed_ids=[]))
    cam._apply_truth()  # a new scene: nothing of the last one to wait for
    assert not cam.waiting_for_cut()


@pytest.mark.parametrize("noise_seed", ["frame", "view"])
def test_a_view_gives_one_frame_with_the_view_seeded_noise(noise_seed: str) -> None:
    import numpy as np

    from leafbot.services.world.layout import arm_model

    cfg = config.load(overrides=[f"camera.noise_seed={noise_seed}"], environ={})
    cam = camera.SyntheticCamera(SimpleNamespace(config=cfg, stop=threading.Event()))
    cam.on_truth(_truth([]))
    cam._apply_truth()
    home = np.asarray(arm_model(cfg).home_q, float)
    _at(cam, home)
    first, second = cam.grab()[0], cam.grab()[0]
    assert (first > 0).sum() > 10_000  # the canopy is in view
    if noise_seed == "frame":  # a real camera's: every frame its own noise
        assert not np.array_equal(first, second)
        return
    np.testing.assert_array_equal(first, second)
    _at(cam, home + 1e-5)  # the arm 10 urad away: another view, other noise
    moved = cam.grab()[0]
    assert not np.array_equal(moved, first)
    _at(cam, home)
    cam.on_truth(_truth([0]))  # a leaf cut: the world changed, and the noise with it
    cam._apply_truth()
    assert not np.array_equal(cam.grab()[0], first)
