"""The simulated arm backend and the arm service's planner."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from leafbot import config
from leafbot.schemas import Pose
from leafbot.services.arm.motion import MAXIMUM, plan_joint_move
from leafbot.services.arm.service import Planner, approach_variants, blade_outline
from leafbot.services.arm.sim import SimArm
from leafbot.services.world.layout import arm_model


@pytest.fixture(scope="module")
def model():
    return arm_model(config.load(environ={}))


def test_sim_plays_a_trajectory_and_stops_within_a_cycle(model) -> None:
    q0 = model.home_q
    goal = q0 + np.array([0.3, -0.2, 0.2, 0.0, 0.1, 0.0])
    traj = plan_joint_move(q0, goal, MAXIMUM.joint_v_max_rad_s, MAXIMUM.joint_a_max_rad_s2)
    arm = SimArm(q0)
    assert arm.start(traj, "c1", now_s=10.0) == (True, "")
    ok, why = arm.start(traj, "c2", now_s=10.1)
    assert not ok and "busy" in why  # never mixed
    mid = arm.step(10.0 + traj.duration_s / 2)
    assert mid.moving and mid.phase == "executing"
    arm.stop(10.0 + traj.duration_s / 2)
    after = arm.step(10.0 + traj.duration_s)
    assert not after.moving and after.phase == "aborted"
    np.testing.assert_allclose(after.joints_rad, mid.joints_rad)  # halted where it was


def test_sim_reaches_the_goal_exactly(model) -> None:
    q0 = model.home_q
    goal = q0 + 0.2
    traj = plan_joint_move(q0, goal, MAXIMUM.joint_v_max_rad_s, MAXIMUM.joint_a_max_rad_s2)
    arm = SimArm(q0)
    arm.start(traj, "c1", 0.0)
    snap = arm.step(traj.duration_s + 0.01)
    assert snap.phase == "succeeded"
    np.testing.assert_allclose(snap.joints_rad, goal)


def test_check_reports_candidate_and_viable_for_a_reachable_retrieval(model) -> None:
    planner = Planner(model, MAXIMUM, 0.2)
    # a cut pose the arm can certainly reach: near home, approach along the home direction
    home = model.fk(model.home_q, "cutter")
    cut = Pose.from_arrays(home.position, home.quat_xyzw)
    z = home.rotation_matrix()[:, 2]
    offset = Pose.from_arrays(home.position - 0.1 * z, home.quat_xyzw)
    res = planner.check(model.home_q, cut, offset)
    assert res.viable and res.candidate and res.offset_pose is not None
    assert res.detail()["approach_s"] > 0
    # the joints it validated put the cutter at the offset pose it chose
    assert res.offset_joints_rad is not None
    at = model.fk(res.offset_joints_rad, "cutter")
    np.testing.assert_allclose(at.position, res.offset_pose.position_array(), atol=1e-3)


def test_check_turns_the_symmetric_chamber_the_short_way_round(model) -> None:
    planner = Planner(model, MAXIMUM, 0.2)
    # a retrieval that, as asked, needs the last joint 170 deg from home; the chamber turned
    # half a turn about its axis is the same retrieval 10 deg from home
    q = model.home_q.copy()
    q[5] += np.radians(170.0)
    at = model.fk(q, "cutter")
    z = at.rotation_matrix()[:, 2]
    cut = Pose.from_arrays(at.position + 0.05 * z, at.quat_xyzw)
    offset = Pose.from_arrays(at.position - 0.05 * z, at.quat_xyzw)
    res = planner.check(model.home_q, cut, offset)
    assert res.viable and res.offset_joints_rad is not None
    turn = np.degrees(abs(res.offset_joints_rad[5] - model.home_q[5]))
    assert turn < 90.0, turn
    # the pose it returns is the asked one turned half a turn about the approach axis
    asked = Rotation.from_quat(cut.quat_array())
    got = Rotation.from_quat(res.cut_pose.quat_array())
    rel = (asked.inv() * got).as_rotvec()
    np.testing.assert_allclose(np.abs(rel), [0.0, 0.0, np.pi], atol=0.05)
    np.testing.assert_allclose(res.cut_pose.position_array(), cut.position_array(), atol=1e-9)
    at_offset = model.fk(res.offset_joints_rad, "cutter")
    np.testing.assert_allclose(at_offset.position, res.offset_pose.position_array(), atol=1e-3)
    # and its orientation: the returned poses are the ones the returned joints reach
    dot = abs(float(np.dot(at_offset.quat_xyzw, res.offset_pose.quat_array())))
    assert dot == pytest.approx(1.0, abs=1e-4)


def _turned_from_home(model) -> tuple[Pose, Pose]:
    """A cut and an offset pose 8 cm in front of the home cutter, the approach the home
    cutter's turned 25 deg about its y axis (the leaf's normal)."""
    home = model.fk(model.home_q, "cutter")
    r = Rotation.from_quat(home.quat_xyzw) * Rotation.from_euler("y", np.radians(25.0))
    z = r.as_matrix()[:, 2]
    centre = home.position + 0.08 * home.rotation_matrix()[:, 2]
    return (
        Pose.from_arrays(centre + 0.05 * z, r.as_quat()),
        Pose.from_arrays(centre - 0.05 * z, r.as_quat()),
    )


def test_check_validates_the_quickest_of_the_approaches_it_solved_first(model) -> None:
    # the asked approach is the home cutter's turned 25 deg about its y axis (the leaf's
    # normal); the variant turned back by 25 deg is the home orientation: no wrist motion
    cut, offset = _turned_from_home(model)
    results = {}
    for prefer in ("nearest", "quickest"):
        planner = Planner(model, MAXIMUM, 0.2)
        planner.prefer = prefer
        planner.max_ik_variants = 50
        res = planner.check(model.home_q, cut, offset)
        assert res.viable and res.offset_joints_rad is not None
        move = planner.joint_move(model.home_q, res.offset_joints_rad)
        results[prefer] = (res.detail()["yaw_rad"], move.duration_s)
    assert results["nearest"][0] == 0.0  # the asked approach, reachable as it is
    assert results["quickest"][0] == pytest.approx(np.radians(-25.0))
    assert results["quickest"][1] < results["nearest"][1] - 0.2, results


def _leaf_along(cut: Pose, length_m: float, width_m: float):
    """A blade whose stem sits 8 mm inside the opening of `cut` and whose midrib runs
    along the chamber's axis (the plan's geometry): outline points in the base frame."""
    r = Rotation.from_quat(cut.quat_array()).as_matrix()
    x_leaf, y_leaf, z_leaf = -r[:, 2], r[:, 0], -r[:, 1]
    stem = cut.position_array() + x_leaf * 0.008
    quat = Rotation.from_matrix(np.column_stack([x_leaf, y_leaf, z_leaf])).as_quat()
    centre = stem + x_leaf * length_m / 2
    return blade_outline(centre, quat, (length_m, width_m, 0.006), stem)


def test_check_keeps_only_approaches_that_keep_the_blade_inside_the_chamber(model) -> None:
    # as above, the quickest approach is turned 25 deg; a 140 x 80 mm leaf turned 25 deg
    # about its stem puts its tip outside the 110 mm width, a 60 x 30 mm leaf does not
    cut, offset = _turned_from_home(model)
    planner = Planner(model, MAXIMUM, 0.2)
    planner.max_ik_variants = 50
    for (length, width), may_turn in (((0.140, 0.080), False), ((0.060, 0.030), True)):
        blade = _leaf_along(cut, length, width)
        res = planner.check(model.home_q, cut, offset, None, blade)
        assert res.viable, res.reason
        yaw = abs(np.degrees(res.detail()["yaw_rad"]))
        assert (yaw == pytest.approx(25.0)) if may_turn else yaw < 25.0, (length, yaw)
        local = (blade - res.cut_pose.position_array()) @ Rotation.from_quat(
            res.cut_pose.quat_array()
        ).as_matrix()
        assert planner.capture_room_m(local) >= planner.capture_margin_m
    # a blade wider than the chamber fits no approach: not viable, and why
    res = planner.check(model.home_q, cut, offset, None, _leaf_along(cut, 0.12, 0.105))
    assert not res.viable and "does not fit the chamber" in res.reason and res.candidate


def test_check_says_why_an_unreachable_leaf_is_not_viable(model) -> None:
    planner = Planner(model, MAXIMUM, 0.2)
    far = Pose(position=(3.0, 0.0, 0.5))
    res = planner.check(model.home_q, far, Pose(position=(2.9, 0.0, 0.5)))
    assert not res.viable and not res.candidate
    assert "unreachable" in res.reason


def test_approach_variants_start_at_the_nominal_approach() -> None:
    v = approach_variants()
    assert v[0] == (0.0, 0.0, 0.0)
    assert len(v) == len(set(v)) == 50


def test_the_clearance_ball_holds_every_corner_of_every_swept_box(model) -> None:
    # the check tests only cloud points within this ball of the cut pose, for every variant
    planner = Planner(model, MAXIMUM, 0.2)
    travel = 0.12
    reach = planner._swept_reach_m(travel)
    b, m = planner.box, planner.margin_m
    far_z = -(b.depth_m + b.body_depth_m + travel + m)
    for sx in (-1, 1):
        for sy in (-1, 1):
            for z in (m, far_z):
                corner = np.array([sx * (b.width_m / 2 + m), sy * (b.height_m / 2 + m), z])
                assert np.linalg.norm(corner) <= reach + 1e-12


def test_the_simulated_arm_implements_the_backend_interface(model) -> None:
    from leafbot.services.arm.backend import ArmBackend

    assert isinstance(SimArm(model.home_q), ArmBackend)
    assert not isinstance(object(), ArmBackend)


def test_a_turn_tolerance_asks_the_blade_to_fit_turned_either_way(model) -> None:
    cut, offset = _turned_from_home(model)
    r = Rotation.from_quat(cut.quat_array()).as_matrix()
    x_leaf, y_leaf, z_leaf = -r[:, 2], r[:, 0], -r[:, 1]
    stem = cut.position_array() + x_leaf * 0.008
    quat = Rotation.from_matrix(np.column_stack([x_leaf, y_leaf, z_leaf])).as_quat()
    size = (0.130, 0.080, 0.006)
    centre = stem + x_leaf * 0.065
    plain = blade_outline(centre, quat, size, stem)
    turned = blade_outline(centre, quat, size, stem, turn_rad=np.radians(15))
    assert len(turned) == 3 * len(plain)
    np.testing.assert_allclose(turned[: len(plain)], plain)
    # turned about the stem point, in the blade's plane
    d = np.linalg.norm(turned - stem, axis=1).reshape(3, -1)
    np.testing.assert_allclose(d[1], d[0], atol=1e-9)
    np.testing.assert_allclose(d[2], d[0], atol=1e-9)
    np.testing.assert_allclose((turned - stem) @ z_leaf, np.tile((plain - stem) @ z_leaf, 3))
    # the tip swings 130 mm x sin 15 deg = 34 mm sideways: an 80 mm wide leaf that fits the
    # 110 mm chamber straight does not fit it turned
    planner = Planner(model, MAXIMUM, 0.2)
    planner.max_ik_variants = 50
    planner.approach_variants = [(0.0, 0.0, 0.0)]
    assert planner.check(model.home_q, cut, offset, None, plain).viable
    res = planner.check(model.home_q, cut, offset, None, turned)
    assert not res.viable and "does not fit the chamber" in res.reason


def test_check_offers_a_short_way_back_only_where_the_move_home_from_it_is_clear(model) -> None:
    """With `retreat_back_m`, a viable check also gives the pose that far back along the
    approach from the cut pose, if the joint move home from there is clear of the cloud."""
    planner = Planner(model, MAXIMUM, 0.2)
    home = model.fk(model.home_q, "cutter")
    z = home.rotation_matrix()[:, 2]
    cut = Pose.from_arrays(home.position + 0.12 * z, home.quat_xyzw)
    offset = Pose.from_arrays(home.position, home.quat_xyzw)
    assert planner.check(model.home_q, cut, offset).retreat_pose is None  # 0: the paper's way
    planner.retreat_back_m = 0.04
    res = planner.check(model.home_q, cut, offset)
    assert res.viable and res.retreat_pose is not None
    chosen = res.cut_pose
    z_cut = Rotation.from_quat(chosen.quat_array()).as_matrix()[:, 2]
    np.testing.assert_allclose(
        res.retreat_pose.position_array(), chosen.position_array() - 0.04 * z_cut, atol=1e-9
    )
    # points where the chamber passes halfway home from there: no short way back
    q_cut = planner.linear_move(model.home_q, chosen, "cutter").goal
    q_back = planner.linear_move(q_cut, res.retreat_pose, "cutter").goal
    move_home = planner.joint_move(q_back, model.home_q)
    mid = model.fk(move_home.sample(move_home.duration_s / 2), "cutter")
    inside = mid.position - 0.05 * mid.rotation_matrix()[:, 2]  # in the chamber there
    cloud = inside + np.random.default_rng(0).uniform(-0.005, 0.005, (50, 3))
    assert planner._short_retreat(q_cut, chosen, None) is not None
    assert planner._short_retreat(q_cut, chosen, cloud) is None


def test_check_searches_the_offset_poses_branches_for_the_quickest_move(model) -> None:
    # demo-like cut poses: 0.25 m in front of the home cutter, the approach turned 55 deg
    # from the home cutter's axis (about its x or y axis, either way) and rolled about
    # itself; the branch the cut pose's IK lands on is often not the quickest to reach
    home = model.fk(model.home_q, "cutter")
    r_home = Rotation.from_quat(home.quat_xyzw)
    ahead = home.position + 0.25 * home.rotation_matrix()[:, 2]
    times: dict[int, list[float]] = {0: [], 8: []}
    for axis in ("x", "y"):
        for sign in (-1.0, 1.0):
            for roll in (0.0, 45.0, 90.0, 135.0):
                r = r_home * Rotation.from_euler(axis + "z", [sign * 55.0, roll], degrees=True)
                z = r.as_matrix()[:, 2]
                cut = Pose.from_arrays(ahead, r.as_quat())
                offset = Pose.from_arrays(ahead - 0.12 * z, r.as_quat())
                found = {}
                for seeds in times:
                    planner = Planner(model, MAXIMUM, 0.2)
                    planner.offset_ik_seeds = seeds
                    res = planner.check(model.home_q, cut, offset)
                    if res.viable:
                        move = planner.joint_move(model.home_q, res.offset_joints_rad)
                        found[seeds] = move.duration_s
                if 0 in found:  # (the search may also reach one the plain check does not)
                    assert 8 in found
                    for seeds, duration in found.items():
                        times[seeds].append(duration)
    assert len(times[0]) >= 4, times
    quick, plain = np.array(times[8]), np.array(times[0])
    assert np.all(quick <= plain + 1e-6), (quick, plain)  # never a slower choice
    assert (plain - quick).max() > 0.3, (quick, plain)  # and a much quicker one somewhere


def test_a_joint_moves_clearance_is_tested_all_along_it(model) -> None:
    """Points the chamber passes through only between two of 12 evenly spaced poses of a
    long joint move: the check finds them (it tests every `move_check_step_s`)."""
    planner = Planner(model, MAXIMUM, 0.2)
    q0 = model.home_q
    goal = q0 + np.array([1.2, -0.3, 0.4, 0.6, 0.5, 0.2])
    move = planner.joint_move(q0, goal)
    assert move.duration_s > 1.5  # as long as a move out to a leaf
    coarse = np.linspace(0.0, move.duration_s, 12)
    at = model.fk(move.sample(float(0.5 * (coarse[5] + coarse[6]))), "cutter")
    # points just inside the chamber's corners at that moment (the chamber: x across its
    # opening, y across its slot, z from its opening back to the body)
    b, m = planner.box, planner.margin_m
    half = np.array([b.width_m / 2 + m - 0.001, b.height_m / 2 + m - 0.001])
    ends = (m - 0.001, -(b.depth_m + b.body_depth_m + m - 0.001))
    corners = np.array([[sx * half[0], sy * half[1], z]
                        for sx in (-1, 1) for sy in (-1, 1) for z in ends])  # fmt: skip
    cloud = at.position + corners @ at.rotation_matrix().T
    step = planner.move_check_step_s
    planner.move_check_step_s = move.duration_s  # 12 poses: they slip between them
    missed = [p for p in cloud if planner._joint_move_hits(move, p[None]) == 0]
    assert len(missed) >= 4
    planner.move_check_step_s = step
    assert all(planner._joint_move_hits(move, p[None]) == 1 for p in missed)


def test_the_checks_berth_and_allowed_hits_come_from_the_arm_config(model) -> None:
    """A point 7.5 mm beside the chamber at the cut pose: outside the default 5 mm berth,
    inside a 10 mm one; with no hit allowed only the wider berth refuses the retrieval
    (some approach passes it at 5 mm, none at 10 mm)."""
    home = model.fk(model.home_q, "cutter")
    r = home.rotation_matrix()
    cut = Pose.from_arrays(home.position, home.quat_xyzw)
    offset = Pose.from_arrays(home.position - 0.1 * r[:, 2], home.quat_xyzw)
    beside = home.position + r @ np.array([0.055 + 0.0075, 0.0, -0.05])
    viable = {}
    for margin in (0.005, 0.01):
        cfg = config.load(
            overrides=[f"arm.clearance_margin_m={margin}", "arm.max_cloud_hits=0"], environ={}
        )
        configured = Planner.from_config(model, cfg.arm)
        assert configured.margin_m == margin and configured.max_hits == 0
        planner = Planner(model, MAXIMUM, 0.2, configured.margin_m, configured.max_hits)
        viable[margin] = planner.check(model.home_q, cut, offset, beside[None]).viable
    assert viable == {0.005: True, 0.01: False}
