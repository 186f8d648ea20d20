"""Trajectory planning: trapezoidal joint moves and straight Cartesian lines."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from leafbot.services.arm.errors import (
    DiscontinuityError,
    InvalidJointsError,
    InvalidLimitsError,
    JointLimitError,
    PlanningError,
    UnreachableSampleError,
)
from leafbot.services.arm.kinematics import HOME_Q, ArmModel, Pose
from leafbot.services.arm.motion import (
    DRIVER_DEFAULT,
    MAXIMUM,
    JointTrajectory,
    SpeedLimits,
    SProfile,
    plan_joint_move,
    plan_linear_move,
)


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel()


def finite_difference_velocities(traj: JointTrajectory, dt_s: float) -> np.ndarray:
    times = np.arange(0.0, traj.duration_s + dt_s, dt_s)
    qs = np.array([traj.sample(float(t)) for t in times])
    return np.diff(qs, axis=0) / dt_s


# ------------------------------------------------------------------ presets, profile


def test_presets() -> None:
    np.testing.assert_allclose(np.degrees(DRIVER_DEFAULT.joint_v_max_rad_s), [10] * 3 + [20] * 3)
    np.testing.assert_allclose(np.degrees(MAXIMUM.joint_v_max_rad_s), [36] * 3 + [48] * 3)
    for preset in (DRIVER_DEFAULT, MAXIMUM):
        np.testing.assert_allclose(np.degrees(preset.joint_a_max_rad_s2), [200] * 6)
        assert preset.cartesian_v_max_m_s == pytest.approx(0.2)
        assert preset.cartesian_a_max_m_s2 == pytest.approx(0.64)
    np.testing.assert_allclose(MAXIMUM.joint_v_max_rad_s, ArmModel().max_speed_rad_s)
    with pytest.raises(InvalidLimitsError):
        SpeedLimits((1.0,) * 5, (1.0,) * 6, 0.2, 0.6, 0.6, 1.0)
    with pytest.raises(InvalidLimitsError):
        SpeedLimits((1.0,) * 6, (1.0,) * 6, -0.2, 0.6, 0.6, 1.0)


def test_profile_inverse_and_shape() -> None:
    for profile in (SProfile(0.5, 1.0), SProfile(2.0, 1.0)):  # trapezoid, triangle
        total = profile.duration_s
        for t in np.linspace(0.0, total, 37):
            assert profile.time_at(profile.position(float(t))) == pytest.approx(t, abs=1e-9)
        assert profile.position(0.0) == 0.0 and profile.position(total) == 1.0
        assert max(profile.velocity(float(t)) for t in np.linspace(0, total, 101)) <= (
            profile.v_max + 1e-12
        )
    assert SProfile(math.inf, math.inf).duration_s == 0.0


# ------------------------------------------------------------------ joint moves


def test_joint_move_known_durations() -> None:
    start = np.zeros(6)
    # Trapezoid: 1 rad at 0.5 rad/s, 1 rad/s^2 -> 0.5 s up, 1.5 s cruise, 0.5 s down.
    traj = plan_joint_move(start, [1.0, 0, 0, 0, 0, 0], 0.5, 1.0)
    assert traj.duration_s == pytest.approx(2.5)
    assert not traj.profile.triangular
    # Triangle: 0.1 rad cannot reach 0.5 rad/s -> 2 sqrt(0.1 / 1).
    traj = plan_joint_move(start, [0.1, 0, 0, 0, 0, 0], 0.5, 1.0)
    assert traj.duration_s == pytest.approx(2 * math.sqrt(0.1))
    assert traj.profile.triangular
    # Driver defaults: joint 1 by 90 deg at 10 deg/s, 200 deg/s^2 -> 9 s + 0.05 s.
    traj = plan_joint_move(start, [math.pi / 2, 0, 0, 0, 0, 0])
    assert traj.duration_s == pytest.approx(9.05)
    # The slowest joint decides: a small joint at 20 deg/s moving 180 deg -> 9.1 s.
    traj = plan_joint_move(start, [math.pi / 2, 0, 0, math.pi, 0, 0])
    assert traj.duration_s == pytest.approx(9.1)


def test_joint_move_is_synchronised_and_exact_at_the_ends() -> None:
    start = HOME_Q.copy()
    goal = HOME_Q + np.array([0.5, -0.3, 0.2, 1.0, 0.0, -1.0])
    traj = plan_joint_move(start, goal, MAXIMUM.joint_v_max_rad_s, MAXIMUM.joint_a_max_rad_s2)
    assert np.array_equal(traj.sample(0.0), start)
    assert np.array_equal(traj.sample(traj.duration_s), goal)
    assert np.array_equal(traj.sample(traj.duration_s + 5.0), goal)
    assert np.array_equal(traj.sample(-1.0), start)
    for t in np.linspace(0.0, traj.duration_s, 11):
        fraction = (traj.sample(float(t)) - start)[[0, 1, 2, 3, 5]] / (goal - start)[
            [0, 1, 2, 3, 5]
        ]
        np.testing.assert_allclose(fraction, fraction[0], atol=1e-12)
    np.testing.assert_allclose(traj.velocity(0.0), 0.0)
    np.testing.assert_allclose(traj.velocity(traj.duration_s), 0.0)


@settings(max_examples=40, deadline=None)
@given(
    delta=st.lists(st.floats(-4.0, 4.0), min_size=6, max_size=6),
    v_max=st.lists(st.floats(0.05, 1.0), min_size=6, max_size=6),
    a_max=st.floats(0.2, 5.0),
)
def test_joint_move_respects_limits(delta: list[float], v_max: list[float], a_max: float) -> None:
    start = np.zeros(6)
    goal = np.array(delta)
    traj = plan_joint_move(start, goal, v_max, a_max)
    assert np.array_equal(traj.sample(traj.duration_s), goal)
    if traj.duration_s == 0.0:
        assert np.all(np.abs(goal) <= 1e-9)
        return
    dt = traj.duration_s / 200
    vel = finite_difference_velocities(traj, dt)
    assert np.all(np.abs(vel) <= np.array(v_max) * 1.01 + 1e-12)
    analytic = np.array([traj.velocity(float(t)) for t in np.linspace(0, traj.duration_s, 201)])
    assert np.all(np.abs(analytic) <= np.array(v_max) * (1 + 1e-9))
    acc = np.diff(analytic, axis=0) / (traj.duration_s / 200)
    assert np.all(np.abs(acc) <= a_max * 1.01 + 1e-9)
    # No joint could have made it faster on its own.
    own = [
        SProfile(v / abs(d), a_max / abs(d)).duration_s
        for d, v in zip(delta, v_max, strict=True)
        if abs(d) > 1e-9
    ]
    assert traj.duration_s >= max(own) - 1e-9


def test_joint_move_validation(arm: ArmModel) -> None:
    with pytest.raises(InvalidJointsError):
        plan_joint_move(np.zeros(5), np.zeros(6))
    with pytest.raises(InvalidJointsError):
        plan_joint_move(np.zeros(6), [0, 0, np.nan, 0, 0, 0])
    with pytest.raises(InvalidLimitsError):
        plan_joint_move(np.zeros(6), np.ones(6), v_max_rad_s=0.0)
    with pytest.raises(InvalidLimitsError):
        plan_joint_move(np.zeros(6), np.ones(6), a_max_rad_s2=[1.0] * 5)
    goal = HOME_Q.copy()
    goal[1] = math.radians(320.0)  # joint 2 stops at 313 deg
    with pytest.raises(JointLimitError) as err:
        plan_joint_move(HOME_Q, goal, model=arm)
    assert err.value.step == 1 and err.value.joint == 1
    still = plan_joint_move(HOME_Q, HOME_Q)
    assert still.duration_s == 0.0 and np.array_equal(still.sample(1.0), HOME_Q)


# ------------------------------------------------------------------ linear moves


def _line_deviation_m(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    u = (b - a) / np.linalg.norm(b - a)
    r = p - a
    along = float(np.clip(r @ u, 0.0, np.linalg.norm(b - a)))
    return float(np.linalg.norm(r - along * u))


def test_linear_move_stays_on_the_line(arm: ArmModel) -> None:
    start = arm.fk(HOME_Q, "cutter")
    turn = Rotation.from_euler("y", 15, degrees=True)
    goal = Pose(
        start.position + np.array([0.12, 0.05, -0.08]),
        (Rotation.from_quat(start.quat_xyzw) * turn).as_quat(),
    )
    traj = plan_linear_move(arm, HOME_Q, goal)
    assert np.array_equal(traj.sample(0.0), HOME_Q)
    dp, dr = arm.fk(traj.sample(traj.duration_s), "cutter").distance_to(goal)
    assert dp < 1e-3 and dr < math.radians(0.5)

    # Waypoints every <= 5 mm along the line.
    positions = np.array([arm.fk(q, "cutter").position for q in traj.waypoints])
    assert np.max(np.linalg.norm(np.diff(positions, axis=0), axis=1)) <= 0.005 + 1e-4

    # Dense samples, between waypoints too: on the line, orientation on the slerp.
    slerp = Slerp([0.0, 1.0], Rotation.from_quat([start.quat_xyzw, goal.quat_xyzw]))
    times = np.linspace(0.0, traj.duration_s, 400)
    worst_m = 0.0
    for t in times:
        pose = arm.fk(traj.sample(float(t)), "cutter")
        worst_m = max(worst_m, _line_deviation_m(pose.position, start.position, goal.position))
        s = traj.profile.position(float(t))
        expected = slerp([s])[0]
        err = (Rotation.from_quat(pose.quat_xyzw) * expected.inv()).magnitude()
        assert err < math.radians(0.5)
    assert worst_m < 1e-3

    # Speeds: joints within the driver's limits, the cutter within 0.2 m/s.
    dt = 0.005
    vel = finite_difference_velocities(traj, dt)
    assert np.all(np.abs(vel) <= np.array(DRIVER_DEFAULT.joint_v_max_rad_s) * 1.01)
    ts = np.arange(0.0, traj.duration_s + dt, dt)
    cart = np.array([arm.fk(traj.sample(float(t)), "cutter").position for t in ts])
    assert np.max(np.linalg.norm(np.diff(cart, axis=0), axis=1) / dt) <= 0.2 * 1.01
    times_s = traj.waypoint_times_s
    assert times_s[0] == 0.0 and times_s[-1] == pytest.approx(traj.duration_s)
    assert np.all(np.diff(times_s) > 0.0)


def test_linear_move_cartesian_limit_binds_when_joints_are_fast(arm: ArmModel) -> None:
    start = arm.fk(HOME_Q, "cutter")
    goal = Pose(start.position + np.array([0.0, 0.0, 0.1]), start.quat_xyzw)
    traj = plan_linear_move(arm, HOME_Q, goal, v_max_m_s=0.05, a_max_m_s2=0.5, limits=MAXIMUM)
    # 0.1 m at 0.05 m/s, 0.5 m/s^2: 0.1 s up, 1.9 s cruise, 0.1 s down (if joints allow).
    assert traj.duration_s == pytest.approx(2.1, abs=1e-6)
    slow = plan_linear_move(arm, HOME_Q, goal, v_max_m_s=0.05, a_max_m_s2=0.5)
    assert slow.duration_s >= traj.duration_s - 1e-9


def test_linear_move_pure_rotation(arm: ArmModel) -> None:
    start = arm.fk(HOME_Q, "cutter")
    turned = Rotation.from_quat(start.quat_xyzw) * Rotation.from_euler("z", 40, degrees=True)
    traj = plan_linear_move(arm, HOME_Q, Pose(start.position, turned.as_quat()))
    assert len(traj.waypoints) >= 41  # every <= 1 deg
    for t in np.linspace(0.0, traj.duration_s, 50):
        assert np.linalg.norm(arm.fk(traj.sample(float(t)), "cutter").position - start.position) < (
            1e-3
        )


def test_linear_move_failures_say_where(arm: ArmModel) -> None:
    start = arm.fk(HOME_Q, "cutter")
    unit = start.quat_xyzw
    with pytest.raises(UnreachableSampleError) as far:  # beyond the workspace
        plan_linear_move(arm, HOME_Q, Pose(np.array([0.9, -0.9, 0.5]), unit))
    assert far.value.step is not None and far.value.step > 1
    assert far.value.ik_reason in ("out_of_reach", "no_convergence")
    with pytest.raises(UnreachableSampleError) as base:  # through the arm's own base
        plan_linear_move(arm, HOME_Q, Pose(np.array([0.0, 0.0, 0.1]), unit))
    assert base.value.ik_reason == "self_collision"
    with pytest.raises(JointLimitError) as limit:
        plan_linear_move(arm, HOME_Q, Pose(start.position + np.array([0.0, 0.0, -0.9]), unit))
    assert limit.value.joint == 1 and limit.value.step is not None
    with pytest.raises(DiscontinuityError) as jump:
        plan_linear_move(arm, HOME_Q, Pose(start.position + np.array([1.0, 0.0, 0.0]), unit))
    assert jump.value.jump_rad > 0.2
    with pytest.raises(PlanningError):  # the family root
        plan_linear_move(arm, HOME_Q, Pose(start.position + np.array([-0.4, 0.35, 0.0]), unit))
    with pytest.raises(InvalidLimitsError):
        plan_linear_move(arm, HOME_Q, start, step_m=0.0)
    bad_start = HOME_Q.copy()
    bad_start[2] = 0.0
    with pytest.raises(JointLimitError) as at_start:
        plan_linear_move(arm, bad_start, start)
    assert at_start.value.step == 0


def test_the_heartbeat_watches_only_the_orchestrators_motions_made_while_it_beats():
    from leafbot.services.arm.heartbeat import SILENT, Heartbeat

    hb = Heartbeat(timeout_s=1.0)
    hb.motion_started("orchestrator", 10.0)  # no state seen yet: a tool's move
    assert not hb.watched and hb.overdue(True, 20.0) == ""
    hb.beat(10.0)
    hb.motion_started("arm-cli", 10.5)  # beating, but not the orchestrator's command
    assert not hb.watched
    hb.motion_started("orchestrator", 10.5)
    assert hb.watched
    assert hb.overdue(True, 11.0) == ""  # 1.0 s since the last beat: not yet
    hb.beat(11.0)
    assert hb.overdue(True, 11.9) == ""
    why = hb.overdue(True, 12.3)
    assert why.startswith(SILENT) and "1.3 s" in why
    assert hb.overdue(False, 12.3) == ""  # nothing moving: nothing to stop
    hb.motion_started("orchestrator", 20.0)  # stale beats: not watched
    assert not hb.watched
    off = Heartbeat(timeout_s=0.0)
    off.beat(1.0)
    off.motion_started("orchestrator", 1.0)
    assert not off.watched and off.overdue(True, 9.0) == ""
