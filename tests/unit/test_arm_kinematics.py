"""Kinematics of the Kinova arm model: URDF vs FACTS.md, FK vs Kinova's DH, IK, limits,
frames, self-collision."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from importlib import resources

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from leafbot.services.arm.errors import (
    InvalidJointsError,
    InvalidPoseError,
    UnknownFrameError,
    UnknownVariantError,
)
from leafbot.services.arm.kinematics import (
    HOME_Q,
    VARIANTS,
    ArmModel,
    IKReason,
    Pose,
    dh_fk,
    wrap_to_seed,
)

PI = math.pi

# FACTS.md, "Kinova Gen2 6-DOF": (xyz m, rpy rad) of joints 1..6 and the tool frame.
J2N6_TABLE = [
    ((0, 0, 0.15675), (0, PI, 0)),
    ((0, 0.0016, -0.11875), (-PI / 2, 0, PI)),
    ((0, -0.410, 0), (0, PI, 0)),
    ((0, 0.2073, -0.0114), (-PI / 2, 0, PI)),
    ((0, -0.03703, -0.06414), (PI / 3, 0, PI)),
    ((0, -0.03703, -0.06414), (PI / 3, 0, PI)),
    ((0, 0, -0.1600), (PI, 0, PI / 2)),
]
J2S6_TABLE = [
    *J2N6_TABLE[:4],
    ((0, 0, -0.10375), (PI / 2, 0, PI)),
    ((0, 0.10375, 0), (-PI / 2, 0, PI)),
    J2N6_TABLE[6],
]
TABLES = {"j2n6s300": J2N6_TABLE, "j2s6s300": J2S6_TABLE}
LIMITED_DEG = {
    "j2n6s300": {1: (47, 313), 2: (19, 341)},
    "j2s6s300": {1: (47, 313), 2: (19, 341), 4: (30, 330)},
}


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel()


@pytest.fixture(scope="module", params=VARIANTS)
def any_arm(request: pytest.FixtureRequest) -> ArmModel:
    return ArmModel(request.param)


def random_free_q(model: ArmModel, rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """``n`` random joint vectors inside the limits and free of self-collision."""
    lower, upper = model.joint_limits
    out: list[np.ndarray] = []
    while len(out) < n:
        q = rng.uniform(np.maximum(lower, -PI), np.minimum(upper, PI))
        if not model.self_collision(q):
            out.append(q)
    return out


# ------------------------------------------------------------------ URDF vs FACTS.md


@pytest.mark.parametrize("variant", VARIANTS)
def test_urdf_matches_the_joint_table(variant: str) -> None:
    urdf = resources.files("leafbot.services.arm").joinpath("urdf", f"{variant}.urdf")
    root = ET.fromstring(urdf.read_text())
    joints = {j.get("name"): j for j in root.iter("joint")}
    names = [f"joint_{i}" for i in range(1, 7)] + ["tool_joint"]
    model = ArmModel(variant)
    pm = model.pin_model
    for k, (name, (xyz, rpy)) in enumerate(zip(names, TABLES[variant], strict=True)):
        origin = joints[name].find("origin")
        assert origin is not None
        np.testing.assert_allclose([float(v) for v in origin.get("xyz", "").split()], xyz)
        np.testing.assert_allclose(
            [float(v) for v in origin.get("rpy", "").split()], rpy, atol=1e-12
        )
        # child = parent * Trans(xyz) * Rz(yaw) Ry(pitch) Rx(roll): URDF's fixed-axis rpy.
        expected = Rotation.from_euler("ZYX", rpy[::-1]).as_matrix()
        if k < 6:
            np.testing.assert_allclose(pm.jointPlacements[k + 1].rotation, expected, atol=1e-12)
            np.testing.assert_allclose(pm.jointPlacements[k + 1].translation, xyz, atol=1e-12)
        else:
            tool = pm.frames[pm.getFrameId("tool")]
            np.testing.assert_allclose(tool.placement.rotation, expected, atol=1e-12)


@pytest.mark.parametrize("variant", VARIANTS)
def test_limits_speeds_and_continuous_joints(variant: str) -> None:
    model = ArmModel(variant)
    lower, upper = model.joint_limits
    for j in range(6):
        if j in LIMITED_DEG[variant]:
            lo, hi = LIMITED_DEG[variant][j]
            assert math.degrees(lower[j]) == pytest.approx(lo)
            assert math.degrees(upper[j]) == pytest.approx(hi)
            assert not model.continuous_joints[j]
        else:
            assert lower[j] == pytest.approx(-4 * PI) and upper[j] == pytest.approx(4 * PI)
            assert model.continuous_joints[j]
    np.testing.assert_allclose(np.degrees(model.max_speed_rad_s), [36, 36, 36, 48, 48, 48])
    np.testing.assert_allclose(model.effort_limit_nm, [40, 80, 40, 20, 20, 20])
    assert model.within_limits(HOME_Q)


# ------------------------------------------------------------------ forward kinematics


def test_fk_matches_kinova_dh_over_200_random_vectors(arm: ArmModel) -> None:
    """The DH base frame is the URDF's base_link exactly (no fixed transform), and the DH
    last frame is the tool frame, orientation included."""
    rng = np.random.default_rng(7)
    worst_m, worst_rad = 0.0, 0.0
    for _ in range(200):
        q = rng.uniform(-2 * PI, 2 * PI, 6)
        pose = arm.fk(q, "tool")
        dh = dh_fk(q)
        worst_m = max(worst_m, float(np.linalg.norm(pose.position - dh[:3, 3])))
        rel = pose.rotation_matrix().T @ dh[:3, :3]
        worst_rad = max(worst_rad, float(Rotation.from_matrix(rel).magnitude()))
    assert worst_m < 1e-3
    assert worst_m < 2e-4  # the joint table's rounding of the wrist offsets: ~0.08 mm
    assert worst_rad < math.radians(0.05)


def test_home_tool_position(arm: ArmModel) -> None:
    pose = arm.fk(HOME_Q, "tool")
    assert np.linalg.norm(pose.position - [0.213, -0.257, 0.507]) < 5e-3


def test_cutter_and_camera_frames_follow_the_tool(arm: ArmModel) -> None:
    rng = np.random.default_rng(3)
    for q in rng.uniform(-PI, PI, (20, 6)):
        tool = arm.fk(q, "tool").as_matrix()
        cutter = arm.fk(q, "cutter").as_matrix()
        camera = arm.fk(q, "camera").as_matrix()
        np.testing.assert_allclose(cutter[:3, 3], tool[:3, 3] + tool[:3, :3] @ [0, 0, 0.205])
        np.testing.assert_allclose(camera[:3, 3], tool[:3, 3] + tool[:3, :3] @ [0, 0.07, 0.03])
        np.testing.assert_allclose(cutter[:3, :3], tool[:3, :3], atol=1e-12)
        np.testing.assert_allclose(camera[:3, :3], tool[:3, :3], atol=1e-12)


def test_offsets_and_base_pose_are_configurable() -> None:
    tilt = Rotation.from_euler("x", 20, degrees=True).as_quat()
    base = Pose(np.array([0.3, -0.1, 0.4]), Rotation.from_euler("z", 90, degrees=True).as_quat())
    plain = ArmModel()
    custom = ArmModel(
        cutter_offset=([0.01, 0.0, 0.25], tilt),
        camera_mount=Pose(np.array([0.0, 0.08, 0.02])),
        base_pose=base,
    )
    q = HOME_Q + 0.2
    tool = plain.fk(q, "tool")
    np.testing.assert_allclose(
        custom.fk(q, "tool").as_matrix(), (base @ tool).as_matrix(), atol=1e-12
    )
    expected_cutter = base @ tool @ Pose(np.array([0.01, 0.0, 0.25]), tilt)
    np.testing.assert_allclose(
        custom.fk(q, "cutter").as_matrix(), expected_cutter.as_matrix(), atol=1e-12
    )
    np.testing.assert_allclose(
        custom.fk(q, "camera").position,
        (base @ tool @ Pose(np.array([0.0, 0.08, 0.02]))).position,
        atol=1e-12,
    )
    # IK in the robot frame with a moved base.
    target = custom.fk(q, "cutter")
    result = custom.ik(target.position, target.quat_xyzw, "cutter", q + 0.05)
    assert result.ok and result.joints is not None
    np.testing.assert_allclose(result.joints, q, atol=1e-4)


def test_jacobian_matches_finite_differences(arm: ArmModel) -> None:
    q = HOME_Q + np.array([0.1, -0.2, 0.3, 0.4, -0.5, 0.6])
    jac = arm.jacobian(q, "cutter")
    base = arm.fk(q, "cutter")
    h = 1e-6
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = h
        moved = arm.fk(q + dq, "cutter")
        np.testing.assert_allclose((moved.position - base.position) / h, jac[:3, j], atol=1e-5)
        rel = Rotation.from_matrix(moved.rotation_matrix() @ base.rotation_matrix().T)
        np.testing.assert_allclose(rel.as_rotvec() / h, jac[3:, j], atol=1e-5)


def test_pose_round_trips_and_validates() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        quat = Rotation.random(random_state=rng).as_quat()
        pose = Pose(rng.normal(size=3), quat)
        back = Pose.from_matrix(pose.as_matrix())
        assert back.quat_xyzw[3] >= 0.0
        dp, dr = back.distance_to(pose)
        assert dp < 1e-12 and dr < 1e-6
        assert (pose @ pose.inverse()).distance_to(Pose.identity())[0] < 1e-12
    with pytest.raises(InvalidPoseError) as bad:
        Pose(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.1]))
    assert bad.value.reason == "bad_quaternion"
    with pytest.raises(InvalidPoseError):
        Pose(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError):  # the input errors are ValueErrors too
        Pose(np.zeros(2))
    nearly = Pose(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0005]))
    assert np.linalg.norm(nearly.quat_xyzw) == pytest.approx(1.0)


# ------------------------------------------------------------------ inverse kinematics


def test_ik_round_trip_from_a_perturbed_seed(any_arm: ArmModel) -> None:
    rng = np.random.default_rng(11)
    tol_m, tol_rad = 1e-3, math.radians(0.5)
    for q in random_free_q(any_arm, rng, 100):
        target = any_arm.fk(q, "cutter")
        seed = q + rng.normal(0.0, 0.1, 6)
        result = any_arm.ik(target.position, target.quat_xyzw, "cutter", seed)
        assert result.ok, result
        assert result.joints is not None
        assert result.reason == IKReason.OK
        assert result.position_error_m <= tol_m and result.orientation_error_rad <= tol_rad
        reached = any_arm.fk(result.joints, "cutter")
        dp, dr = reached.distance_to(target)
        assert dp <= tol_m and dr <= tol_rad
        assert dp == pytest.approx(result.position_error_m, abs=1e-9)
        assert any_arm.within_limits(result.joints)
        assert not any_arm.self_collision(result.joints)
        # Continuous joints stay within pi of the seed.
        mask = any_arm.continuous_joints
        assert np.all(np.abs(result.joints - seed)[mask] <= PI + 1e-9)


def test_ik_from_home_finds_far_targets(arm: ArmModel) -> None:
    rng = np.random.default_rng(12)
    for q in random_free_q(arm, rng, 30):
        target = arm.fk(q, "tool")
        result = arm.ik(target.position, target.quat_xyzw, "tool")  # seed: home
        assert result.ok, result
        assert result.joints is not None
        dp, dr = arm.fk(result.joints, "tool").distance_to(target)
        assert dp <= 1e-3 and dr <= math.radians(0.5)


def test_ik_keeps_continuous_joints_near_the_seed(arm: ArmModel) -> None:
    q = HOME_Q + np.array([0.2, 0.1, -0.1, 0.3, 0.2, -0.4])
    target = arm.fk(q, "cutter")
    turns = np.array([1.0, 0.0, 0.0, -1.0, 1.0, 1.0]) * 2 * PI  # only continuous joints
    seed = q + turns + 0.05
    result = arm.ik(target.position, target.quat_xyzw, "cutter", seed)
    assert result.joints is not None
    np.testing.assert_allclose(result.joints, q + turns, atol=1e-3)


def test_wrap_to_seed() -> None:
    mask = np.array([True, False, False, True, True, True])
    q = np.array([0.1, 0.2, 0.3, 7.0, -7.0, 3.0])
    seed = np.array([6.3, 6.3, 6.3, 0.0, 0.0, -3.0])
    out = wrap_to_seed(q, seed, mask)
    np.testing.assert_allclose(out[1:3], q[1:3])
    assert np.all(np.abs(out - seed)[mask] <= PI)
    turns = (out - q) / (2 * PI)
    np.testing.assert_allclose(turns, np.round(turns), atol=1e-12)


def test_ik_rejects_malformed_targets(arm: ArmModel) -> None:
    p = arm.fk(HOME_Q, "cutter").position
    unit = np.array([0.0, 0.0, 0.0, 1.0])
    with pytest.raises(InvalidPoseError) as nan:
        arm.ik([np.nan, 0.0, 0.5], unit)
    assert nan.value.reason == "non_finite"
    with pytest.raises(InvalidPoseError):
        arm.ik(p, [0.0, np.inf, 0.0, 1.0])
    with pytest.raises(InvalidPoseError) as quat:
        arm.ik(p, [0.0, 0.0, 0.0, 0.9])
    assert quat.value.reason == "bad_quaternion"
    assert "unit quaternion" in str(quat.value)
    with pytest.raises(InvalidPoseError):
        arm.ik(p, [0.0, 0.0, 1.0])
    with pytest.raises(InvalidJointsError) as length:
        arm.ik(p, unit, "cutter", q_seed=np.zeros(5))
    assert length.value.reason == "bad_length"
    with pytest.raises(UnknownFrameError):
        arm.ik(p, unit, frame="gripper")
    with pytest.raises(InvalidJointsError, match="6 joint angles"):
        arm.fk(np.zeros(7))
    with pytest.raises(UnknownVariantError):
        ArmModel("j2n7s300")


def test_ik_normalises_a_nearly_unit_quaternion(arm: ArmModel) -> None:
    target = arm.fk(HOME_Q + 0.1, "cutter")
    result = arm.ik(target.position, target.quat_xyzw * (1 + 5e-4), "cutter", HOME_Q)
    assert result.ok


def test_ik_reports_unreachable_targets_without_raising(arm: ArmModel) -> None:
    unit = np.array([0.0, 0.0, 0.0, 1.0])
    far = arm.ik([2.0, 0.0, 0.3], unit, "cutter")
    assert far.joints is None and far.reason == IKReason.OUT_OF_REACH
    assert far.iterations == 0
    # Inside the quick reach bound but not reachable with this orientation: IK tries all
    # seeds and says it did not converge.
    shoulder = arm.shoulder_position_m
    near_edge = shoulder + np.array([0.0, 0.0, -1.1])  # below the base, cutter pointing up
    result = arm.ik(near_edge, unit, "cutter")
    assert result.joints is None
    assert result.reason in (IKReason.NO_CONVERGENCE, IKReason.SELF_COLLISION)
    assert result.iterations > 0 and result.position_error_m > 1e-3


def test_reach_bound(any_arm: ArmModel) -> None:
    assert any_arm.reach_m("cutter") == pytest.approx(any_arm.reach_m("tool") + 0.205)
    assert any_arm.reach_m("tool") >= 0.95
    rng = np.random.default_rng(2)
    shoulder = any_arm.shoulder_position_m
    for q in rng.uniform(-PI, PI, (300, 6)):
        assert np.linalg.norm(any_arm.fk(q, "cutter").position - shoulder) < any_arm.reach_m(
            "cutter"
        )


# ------------------------------------------------------------------ self-collision


def test_self_collision(arm: ArmModel) -> None:
    assert not arm.self_collision(HOME_Q)
    candle = np.array([0.0, PI, PI, 0.0, 0.0, 0.0])  # straight up
    assert arm.fk(candle, "tool").position[2] > 1.1
    assert not arm.self_collision(candle)
    into_base = np.radians([0.0, 60.0, 340.0, 0.0, 0.0, 0.0])  # hand folded into the base
    assert arm.self_collision(into_base)
    clearances = arm.collision_clearances_m(into_base)
    assert clearances[("base", "hand")] < 0.0
    assert min(arm.collision_clearances_m(HOME_Q).values()) > 0.0
    # Neither a trap nor a blanket: a few percent of random in-limit vectors collide.
    rng = np.random.default_rng(4)
    lower, upper = arm.joint_limits
    qs = rng.uniform(np.maximum(lower, -PI), np.minimum(upper, PI), (300, 6))
    fraction = np.mean([arm.self_collision(q) for q in qs])
    assert 0.005 < fraction < 0.2


def test_ik_solutions_finds_the_arms_other_branches(arm: ArmModel) -> None:
    home = arm.fk(HOME_Q, "cutter")
    sols = arm.ik_solutions(home.position, home.quat_xyzw, "cutter", [], n_random_seeds=40)
    # home itself (its own branch), and others: another elbow or wrist for the same pose
    assert any(np.abs(q - HOME_Q).max() < 1e-3 for q in sols)
    assert len(sols) >= 3, len(sols)
    cont = arm.continuous_joints
    for i, q in enumerate(sols):
        dp, dr = arm.fk(q, "cutter").distance_to(home)
        assert dp <= 1e-3 and dr <= math.radians(0.5)
        assert arm.within_limits(q) and not arm.self_collision(q)
        assert np.all(np.abs(q - HOME_Q)[cont] <= PI + 1e-9)  # wrapped to the reference
        assert all(np.abs(q - other).max() >= 1e-3 for other in sols[:i])  # distinct
        assert not q.flags.writeable


def test_ik_solutions_starts_from_the_given_seeds_and_is_empty_out_of_reach(
    arm: ArmModel,
) -> None:
    q = HOME_Q + np.array([0.4, -0.3, 0.3, 0.5, -0.4, 0.6])
    target = arm.fk(q, "cutter")
    sols = arm.ik_solutions(
        target.position, target.quat_xyzw, "cutter", [q + 0.01], q, n_random_seeds=0
    )
    assert np.abs(sols[0] - q).max() < 1e-3  # the seed's own branch comes first
    far = target.position + np.array([2.0, 0.0, 0.0])
    assert arm.ik_solutions(far, target.quat_xyzw, "cutter", [q], n_random_seeds=4) == []
