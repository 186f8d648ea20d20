"""`leafbot bench capture` runs the orchestrator's checks and the world's judgement on a
first view, the same way for every configuration it compares."""

import subprocess
import sys

from leafbot import config
from leafbot.bench.capture import BOUNDS, FAILURES, MOVES, judge_view, scene_frames, setup


def test_every_viable_leaf_is_captured_or_has_a_reason() -> None:
    defaults = setup(config.load())
    total = {}
    for _, canopy, frame in scene_frames(defaults, range(41, 43)):
        for k, v in judge_view(defaults, canopy, frame).items():
            total[k] = total.get(k, 0) + v
    assert total.get("viable", 0) > 0
    assert total["viable"] == total.get("captured", 0) + sum(total.get(f, 0) for f in FAILURES)
    assert total.get("clean", 0) <= total.get("captured", 0)
    # a check that lets no blade turn off the chamber's sides calls fewer leaves viable
    strict = setup(config.load(overrides=["arm.capture_margin_m=0.02"]))
    viable = sum(
        judge_view(strict, canopy, frame)["viable"]
        for _, canopy, frame in scene_frames(strict, range(41, 43))
    )
    assert viable < total["viable"], (viable, total["viable"])


def test_the_moves_robot_seconds_follow_the_speeds_and_the_way_back() -> None:
    def moves(overrides: list[str]) -> dict[str, float]:
        s = setup(config.load(overrides=overrides))
        total: dict[str, float] = {}
        for _, canopy, frame in scene_frames(s, range(41, 43)):
            for k, v in judge_view(s, canopy, frame).items():
                total[k] = total.get(k, 0) + v
        assert total.get("viable", 0) > 0
        return {k: total[k] / total["viable"] for k in MOVES}

    base = moves([])
    # a joint move out of at least a few degrees, a line of at least the leaf's length at
    # 0.2 m/s, and a way back home that is longer than the line
    assert 0.5 < base["out_s"] < 10.0
    assert 0.3 < base["in_s"] < 3.0
    assert base["back_s"] > base["in_s"]
    # back along the whole approach line (the paper's way) takes longer than 3 cm of it
    assert moves(["arm.retreat_back_m=0.0"])["back_s"] > base["back_s"]
    slow = moves(["arm.speed=driver_default"])
    assert slow["out_s"] > 2.0 * base["out_s"]


def test_the_command_compares_a_setting_with_the_defaults(tmp_path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "leafbot", "bench", "capture", "--count", "1",
         "--set", "orchestrator.max_hidden_outline=1.0",
         "--set", "orchestrator.max_hidden_outline=1.0 arm.speed=driver_default",
         "--images", str(tmp_path)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("first views of seeds 41-41")
    names = lines[1].replace("base out", "base_out").split()
    table, after = lines[2:-1], lines[-1]
    assert after == f"pictures: {tmp_path}/capture-<seed>.png"
    rows = {line.split()[0]: dict(zip(names, line.split()[1:], strict=False)) for line in table}
    both = "orchestrator.max_hidden_outline=1.0,arm.speed=driver_default"
    assert set(rows) == {"defaults", "orchestrator.max_hidden_outline=1.0", both}
    # without the hidden-outline filter nothing is left out as partly hidden or tried as
    # the fallback
    one = rows["orchestrator.max_hidden_outline=1.0"]
    assert one["hidden"] == one["fallback"] == "0"
    # one scene: it is counted as a scene with a leaf exactly when a leaf was captured
    assert one["scenes"] == ("1" if int(one["captured"]) else "0")
    assert int(one["captured"]) <= int(one["viable"])
    # both keys of one --set took effect: nothing partly hidden, and slower moves out
    assert rows[both]["hidden"] == "0" and int(one["viable"]) > 0
    assert float(rows[both]["out_s"]) > 1.5 * float(one["out_s"])
    assert "scene 1/1" in proc.stderr
    # the defaults' picture of the scene: the frame and its caption band
    from PIL import Image

    with Image.open(tmp_path / "capture-41.png") as image:
        assert image.size[0] == 848 and image.size[1] > 480


def test_the_bound_is_no_slower_than_the_moves_the_check_chose() -> None:
    s = setup(config.load(), bound=True)
    total: dict[str, float] = {}
    for _, canopy, frame in scene_frames(s, range(41, 43)):
        for k, v in judge_view(s, canopy, frame).items():
            total[k] = total.get(k, 0) + v
    n = total.get("viable", 0)
    assert n > 0 and set(BOUNDS) <= set(total)
    # the check's own move out is among those the bound compares
    assert total["out_min_s"] <= total["out_s"] + 1e-9
    # a floor above the line in and the cut, below all the moves the check chose
    close_s = s.cfg.cutter.close_time_s
    assert total["floor_s"] > total["in_s"] + n * close_s
    assert total["floor_s"] < total["out_s"] + total["in_s"] + total["back_s"] + n * close_s


def test_each_collision_is_explained_branch_by_branch() -> None:
    """--collisions: every collision of a viable leaf gets an account of each branch hit
    (seeds 20-21 have two: one with the branch unseen, one with it seen only in a blade's
    margin, so left out of the cloud the check tested), with the stem-confidence filter
    off: it leaves out one of their leaves (viable 7 -> 4, collisions 2 -> 1)."""
    defaults = setup(config.load(overrides=["orchestrator.min_stem_confidence=0"]))
    accounts: list[dict] = []
    total = {}
    for _, canopy, frame in scene_frames(defaults, range(20, 22)):
        for k, v in judge_view(defaults, canopy, frame, accounts).items():
            total[k] = total.get(k, 0) + v
    assert total.get("collision", 0) > 0, "these seeds were chosen for their collisions"
    # one or more accounts per collision (a move may hit several branches)
    assert len({(a["seed"], a["leaf"]) for a in accounts}) == total["collision"]
    for a in accounts:
        assert a["move"] in ("out", "in", "out+in", "final"), a
        assert a["hit_points"] > 0 and 0 <= a["seen"] <= a["hit_points"], a
        assert a["seen_in_blade_mask"] + a["seen_in_margin"] <= a["seen"], a
    # seed 21's branch: seen, and every seen pixel of it in a blade's margin (left out)
    seen = [a for a in accounts if a["seen"] > 0]
    assert any(a["seen_in_margin"] + a["seen_in_blade_mask"] == a["seen"] for a in seen)
    # each account's cause follows from its counts (the tested cloud is the blade-free one
    # less the target's points)
    from leafbot.bench.capture import CAUSES

    for a in accounts:
        assert a["blade_free_cloud_near"] >= a["tested_cloud_near"], a
        cause = a["cause"].removesuffix(" (its own twig)")
        assert cause in CAUSES, a
        assert (cause == "unseen") == (a["frame_cloud_near"] == 0), a
        assert (cause == "in the tested cloud") == (a["tested_cloud_near"] > 0), a
    assert any(a["cause"].startswith("left out with the blades") for a in seen)
    # the same judgement without accounts
    again = {}
    for _, canopy, frame in scene_frames(defaults, range(20, 22)):
        for k, v in judge_view(defaults, canopy, frame).items():
            again[k] = again.get(k, 0) + v
    assert again == total


def test_the_picture_marks_every_viable_leaf_by_how_it_was_judged() -> None:
    """Seeds 20-21 (as above): each viable leaf gets an entry, as the counts have it; a
    collision's entry holds the branch points the chamber hit, drawn in its colour."""
    import numpy as np

    from leafbot.bench.capture import JUDGED_COLOURS, Judged, capture_picture

    defaults = setup(config.load(overrides=["orchestrator.min_stem_confidence=0"]))
    seen_collision = False
    for seed, canopy, frame in scene_frames(defaults, range(20, 22)):
        judged = Judged()
        counts = judge_view(defaults, canopy, frame, None, judged)
        assert judged.leaves is not None
        entries = judged.viable
        assert len(entries) == counts["viable"]
        for why in ("captured", *FAILURES):
            assert sum(e["why"] == why for e in entries) == counts[why]
        for e in entries:
            assert (e["hit_m"] is not None and len(e["hit_m"]) > 0) == (e["why"] == "collision")
        rgb = np.asarray(capture_picture(frame, judged, f"seed {seed}").convert("RGB"))
        assert rgb.shape[1] == 848 and rgb.shape[0] > 480
        for why in {e["why"] for e in entries}:
            assert np.all(rgb == JUDGED_COLOURS[why], axis=2).any(), why
        seen_collision |= counts["collision"] > 0
    assert seen_collision, "these seeds were chosen for their collisions"


def test_a_way_back_that_cannot_be_planned_goes_home_from_the_cut_pose(monkeypatch) -> None:
    """Where the line back from the cut pose has no IK all along it, the bench counts the
    move home from the cut pose (as the orchestrator goes) instead of stopping."""
    import numpy as np

    from leafbot.services.arm.errors import PlanningError

    s = setup(config.load())
    plan_line = s.planner.linear_move
    ends: list = []

    def linear_move(q0, goal, frame):  # any line that starts where the last one ended
        if any(np.array_equal(q0, e) for e in ends):
            raise PlanningError("no IK along the line back (test)")
        traj = plan_line(q0, goal, frame)
        ends.append(traj.goal)
        return traj

    monkeypatch.setattr(s.planner, "linear_move", linear_move)
    total: dict[str, float] = {}
    for _, canopy, frame in scene_frames(s, range(41, 43)):
        for k, v in judge_view(s, canopy, frame).items():
            total[k] = total.get(k, 0) + v
    assert total.get("viable", 0) > 0 and total["home direct"] == total["viable"]
    assert total["viable"] == total.get("captured", 0) + sum(total.get(f, 0) for f in FAILURES)
    assert total["back_s"] > 0  # the joint move home from the cut pose
