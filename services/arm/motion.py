"""Timed joint trajectories: synchronised joint moves and straight Cartesian lines.

Pure code. Both planners return a :class:`JointTrajectory`: joint waypoints along a path
parameter ``s`` in [0, 1] (joints linear in ``s`` between waypoints) and one trapezoidal
(or, when short, triangular) velocity profile ``s(t)``. Every joint therefore starts and
stops together, and a joint's speed is ``|dq/ds| * ds/dt``, bounded by construction.

* :func:`plan_joint_move`: a straight line in joint space, as fast as the slowest joint
  allows.
* :func:`plan_linear_move`: the ``cutter`` (or another frame) along a straight line in the
  robot frame, orientation by slerp, IK at every sample seeded from the previous one.

Continuous joints are taken literally: to turn the short way round, wrap the goal first
(``ArmModel.wrap_to_seed``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeAlias

import numpy as np
import numpy.typing as npt

from .errors import (
    DiscontinuityError,
    InvalidJointsError,
    InvalidLimitsError,
    JointLimitError,
    UnreachableSampleError,
)
from .kinematics import N_JOINTS, ArmModel, PoseLike, as_pose

__all__ = [
    "DRIVER_DEFAULT",
    "MAXIMUM",
    "JointTrajectory",
    "SProfile",
    "SpeedLimits",
    "plan_joint_move",
    "plan_linear_move",
]

FloatArray: TypeAlias = npt.NDArray[np.float64]


# --------------------------------------------------------------------------------------
# Speed presets


@dataclass(frozen=True)
class SpeedLimits:
    """Joint and Cartesian speed and acceleration limits (SI units, rad and m)."""

    joint_v_max_rad_s: tuple[float, ...]
    joint_a_max_rad_s2: tuple[float, ...]
    cartesian_v_max_m_s: float
    cartesian_a_max_m_s2: float
    angular_v_max_rad_s: float
    angular_a_max_rad_s2: float

    def __post_init__(self) -> None:
        for name in ("joint_v_max_rad_s", "joint_a_max_rad_s2"):
            values = tuple(float(v) for v in getattr(self, name))
            if len(values) != N_JOINTS:
                raise InvalidLimitsError(f"{name} needs {N_JOINTS} values, got {len(values)}")
            object.__setattr__(self, name, values)
        for name, value in self.__dict__.items():
            arr = np.atleast_1d(np.asarray(value, dtype=np.float64))
            if not (np.all(np.isfinite(arr)) and np.all(arr > 0.0)):
                raise InvalidLimitsError(f"{name} must be finite and > 0, got {value!r}")


_DEG = math.pi / 180.0
#: A joint moving less than this over a whole path counts as still (keeps limits finite).
_STILL_RAD = 1e-9

#: The Kinova driver's default limits (FACTS.md): 10 deg/s on joints 1-3, 20 deg/s on 4-6,
#: 200 deg/s^2; Cartesian 0.2 m/s (*unverified*), 0.64 m/s^2. The angular limits
#: (0.6 rad/s, 200 deg/s^2) are *unverified* choices; the joint limits bind first anyway.
DRIVER_DEFAULT = SpeedLimits(
    joint_v_max_rad_s=(10 * _DEG,) * 3 + (20 * _DEG,) * 3,
    joint_a_max_rad_s2=(200 * _DEG,) * N_JOINTS,
    cartesian_v_max_m_s=0.2,
    cartesian_a_max_m_s2=0.64,
    angular_v_max_rad_s=0.6,
    angular_a_max_rad_s2=200 * _DEG,
)

#: The arm's maximum joint speeds (36 deg/s large, 48 deg/s small), same accelerations
#: and Cartesian limits as ``DRIVER_DEFAULT``.
MAXIMUM = SpeedLimits(
    joint_v_max_rad_s=(36 * _DEG,) * 3 + (48 * _DEG,) * 3,
    joint_a_max_rad_s2=(200 * _DEG,) * N_JOINTS,
    cartesian_v_max_m_s=0.2,
    cartesian_a_max_m_s2=0.64,
    angular_v_max_rad_s=0.6,
    angular_a_max_rad_s2=200 * _DEG,
)


# --------------------------------------------------------------------------------------
# Profile and trajectory


@dataclass(frozen=True)
class SProfile:
    """Time-optimal rest-to-rest profile of a path parameter from 0 to 1.

    ``v_max`` (1/s) and ``a_max`` (1/s^2) bound ds/dt and d2s/dt2. When the cruise speed
    cannot be reached (``v_max**2 >= a_max``) the profile is triangular. Infinite limits
    (nothing to move) give a zero-duration profile.
    """

    v_max: float
    a_max: float

    def __post_init__(self) -> None:
        if not (self.v_max > 0.0 and self.a_max > 0.0):
            raise InvalidLimitsError(f"profile limits must be > 0, got {self.v_max}, {self.a_max}")

    @property
    def is_zero(self) -> bool:
        return math.isinf(self.v_max) or math.isinf(self.a_max)

    @property
    def triangular(self) -> bool:
        return not self.is_zero and self.v_max >= self.a_max / self.v_max  # v^2 >= a

    @property
    def peak_velocity(self) -> float:
        if self.is_zero:
            return 0.0
        return math.sqrt(self.a_max) if self.triangular else self.v_max

    @property
    def accel_time_s(self) -> float:
        return 0.0 if self.is_zero else self.peak_velocity / self.a_max

    @property
    def duration_s(self) -> float:
        if self.is_zero:
            return 0.0
        t_a = self.accel_time_s
        if self.triangular:
            return 2.0 * t_a
        return 2.0 * t_a + (1.0 - self.v_max * t_a) / self.v_max

    def position(self, t_s: float) -> float:
        """s(t), clamped to [0, 1] outside [0, duration]."""
        total = self.duration_s
        if t_s >= total:
            return 1.0
        if t_s <= 0.0:
            return 0.0
        t_a, v, a = self.accel_time_s, self.peak_velocity, self.a_max
        if t_s < t_a:
            return 0.5 * a * t_s * t_s
        if t_s <= total - t_a:
            return 0.5 * a * t_a * t_a + v * (t_s - t_a)
        rest = total - t_s
        return 1.0 - 0.5 * a * rest * rest

    def velocity(self, t_s: float) -> float:
        """ds/dt at ``t_s`` (0 outside the motion)."""
        total = self.duration_s
        if t_s <= 0.0 or t_s >= total:
            return 0.0
        t_a = self.accel_time_s
        if t_s < t_a:
            return self.a_max * t_s
        if t_s <= total - t_a:
            return self.peak_velocity
        return self.a_max * (total - t_s)

    def time_at(self, s: float) -> float:
        """The time at which the profile reaches ``s`` (inverse of :meth:`position`)."""
        if self.is_zero or s <= 0.0:
            return 0.0
        if s >= 1.0:
            return self.duration_s
        t_a, v, a = self.accel_time_s, self.peak_velocity, self.a_max
        s_a = 0.5 * a * t_a * t_a
        if s < s_a:
            return math.sqrt(2.0 * s / a)
        if s <= 1.0 - s_a:
            return t_a + (s - s_a) / v
        return self.duration_s - math.sqrt(2.0 * (1.0 - s) / a)


@dataclass(frozen=True, eq=False)
class JointTrajectory:
    """Joint waypoints ``(K, 6)`` at path parameters ``path_s`` (0 = first, 1 = last),
    linear in ``s`` between them, timed by ``profile``."""

    waypoints: FloatArray
    path_s: FloatArray
    profile: SProfile

    def __post_init__(self) -> None:
        w = np.array(self.waypoints, dtype=np.float64)
        s = np.array(self.path_s, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != N_JOINTS or w.shape[0] < 2 or s.shape != (w.shape[0],):
            raise InvalidJointsError(
                f"waypoints must be (K >= 2, {N_JOINTS}) with K path parameters, "
                f"got {w.shape} and {s.shape}",
                reason="bad_length",
            )
        if s[0] != 0.0 or s[-1] != 1.0 or np.any(np.diff(s) <= 0.0):
            raise ValueError("path_s must rise strictly from 0 to 1")
        w.setflags(write=False)
        s.setflags(write=False)
        object.__setattr__(self, "waypoints", w)
        object.__setattr__(self, "path_s", s)

    @property
    def duration_s(self) -> float:
        return self.profile.duration_s

    @property
    def start(self) -> FloatArray:
        return self.waypoints[0]

    @property
    def goal(self) -> FloatArray:
        return self.waypoints[-1]

    @property
    def waypoint_times_s(self) -> FloatArray:
        """The time at which each waypoint is passed."""
        return np.array([self.profile.time_at(float(s)) for s in self.path_s])

    def _segment(self, s: float) -> int:
        i = int(np.searchsorted(self.path_s, s, side="right")) - 1
        return min(max(i, 0), len(self.path_s) - 2)

    def sample(self, t_s: float) -> FloatArray:
        """Joint vector at time ``t_s`` (the start before 0, the goal after the end)."""
        s = self.profile.position(t_s)
        if s >= 1.0:
            return self.waypoints[-1].copy()
        i = self._segment(s)
        s0, s1 = self.path_s[i], self.path_s[i + 1]
        w0, w1 = self.waypoints[i], self.waypoints[i + 1]
        return w0 + ((s - s0) / (s1 - s0)) * (w1 - w0)

    def velocity(self, t_s: float) -> FloatArray:
        """Joint velocities at time ``t_s``, rad/s."""
        s = self.profile.position(t_s)
        i = self._segment(s)
        slope = (self.waypoints[i + 1] - self.waypoints[i]) / (self.path_s[i + 1] - self.path_s[i])
        return slope * self.profile.velocity(t_s)

    def sampled(self, dt_s: float) -> tuple[FloatArray, FloatArray]:
        """(times, joint vectors) every ``dt_s`` from 0, the last sample at the end."""
        if not dt_s > 0.0:
            raise InvalidLimitsError(f"dt_s must be > 0, got {dt_s}")
        n = max(1, math.ceil(self.duration_s / dt_s))
        times = np.minimum(np.arange(n + 1) * dt_s, self.duration_s)
        return times, np.array([self.sample(float(t)) for t in times])


# --------------------------------------------------------------------------------------
# Planners


def _as_joints(q: npt.ArrayLike, what: str) -> FloatArray:
    arr = np.array(q, dtype=np.float64).reshape(-1)
    if arr.shape != (N_JOINTS,):
        raise InvalidJointsError(
            f"{what} must hold {N_JOINTS} joint angles in rad, got {arr.size}",
            reason="bad_length",
        )
    if not np.all(np.isfinite(arr)):
        raise InvalidJointsError(f"{what} must be finite, got {arr.tolist()}", reason="non_finite")
    return arr


def _as_limits(value: npt.ArrayLike, what: str) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape not in ((), (1,), (N_JOINTS,)):
        raise InvalidLimitsError(f"{what} must be a scalar or {N_JOINTS} values, got {value!r}")
    arr = np.broadcast_to(arr, (N_JOINTS,)).copy()
    if not (np.all(np.isfinite(arr)) and np.all(arr > 0.0)):
        raise InvalidLimitsError(f"{what} must be {N_JOINTS} finite values > 0, got {value!r}")
    return arr


def _positive(value: float, what: str) -> float:
    if not (math.isfinite(value) and value > 0.0):
        raise InvalidLimitsError(f"{what} must be finite and > 0, got {value!r}")
    return float(value)


def _joint_bounded_profile(
    slopes: FloatArray, v_max: FloatArray, a_max: FloatArray, v_s: float, a_s: float
) -> SProfile:
    """Tighten path-parameter limits so that every joint with ``|dq/ds| <= slopes`` stays
    within its speed and acceleration limits."""
    moving = slopes > _STILL_RAD
    if np.any(moving):
        v_s = min(v_s, float(np.min(v_max[moving] / slopes[moving])))
        a_s = min(a_s, float(np.min(a_max[moving] / slopes[moving])))
    return SProfile(v_s, a_s)


def _check_limits(model: ArmModel, q: FloatArray, step: int) -> None:
    lower, upper = model.joint_limits
    bad = np.flatnonzero((q < lower - 1e-9) | (q > upper + 1e-9))
    if bad.size:
        j = int(bad[0])
        raise JointLimitError(
            f"step {step}: joint {j + 1} would be at {math.degrees(q[j]):.2f} deg, outside "
            f"[{math.degrees(lower[j]):.1f}, {math.degrees(upper[j]):.1f}] deg",
            step=step,
            joint=j,
            value_rad=float(q[j]),
        )


def plan_joint_move(
    q_start: npt.ArrayLike,
    q_goal: npt.ArrayLike,
    v_max_rad_s: npt.ArrayLike = DRIVER_DEFAULT.joint_v_max_rad_s,
    a_max_rad_s2: npt.ArrayLike = DRIVER_DEFAULT.joint_a_max_rad_s2,
    *,
    model: ArmModel | None = None,
) -> JointTrajectory:
    """Straight joint-space move, all joints starting and finishing together.

    The common profile is the fastest for which no joint exceeds its ``v_max_rad_s`` /
    ``a_max_rad_s2`` (arrays of 6, or scalars). With ``model``, both ends must lie inside
    its joint limits (then the whole line does), else :class:`JointLimitError`
    (step 0 = start, 1 = goal).
    """
    start = _as_joints(q_start, "q_start")
    goal = _as_joints(q_goal, "q_goal")
    v_max = _as_limits(v_max_rad_s, "v_max_rad_s")
    a_max = _as_limits(a_max_rad_s2, "a_max_rad_s2")
    if model is not None:
        _check_limits(model, start, 0)
        _check_limits(model, goal, 1)
    profile = _joint_bounded_profile(np.abs(goal - start), v_max, a_max, math.inf, math.inf)
    return JointTrajectory(np.stack((start, goal)), np.array([0.0, 1.0]), profile)


def _slerp(q0: FloatArray, q1: FloatArray, s: float) -> FloatArray:
    dot = float(q0 @ q1)
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        out = q0 + s * (q1 - q0)
        return out / np.linalg.norm(out)
    theta = math.acos(dot)
    return (math.sin((1.0 - s) * theta) * q0 + math.sin(s * theta) * q1) / math.sin(theta)


def plan_linear_move(
    model: ArmModel,
    q_start: npt.ArrayLike,
    goal_pose: PoseLike,
    v_max_m_s: float | None = None,
    a_max_m_s2: float | None = None,
    step_m: float = 0.005,
    *,
    frame: str = "cutter",
    limits: SpeedLimits = DRIVER_DEFAULT,
    step_rad: float = math.radians(1.0),
    max_joint_step_rad: float = 0.2,
    position_tol_m: float = 1e-3,
    orientation_tol_rad: float = math.radians(0.5),
) -> JointTrajectory:
    """Move ``frame`` in a straight line from its pose at ``q_start`` to ``goal_pose``.

    The line is sampled every ``step_m`` or less (and every ``step_rad`` of rotation);
    each sample's IK is seeded from the previous sample only (no restarts, so no branch
    switch). Timing: a Cartesian trapezoid with ``v_max_m_s`` / ``a_max_m_s2`` (default
    ``limits``' Cartesian values), slowed so no joint exceeds ``limits``' joint speeds and
    accelerations along the path.

    Raises :class:`UnreachableSampleError` (IK failed at step k), :class:`JointLimitError`
    (step k needs a joint outside its limits) or :class:`DiscontinuityError` (a joint
    moves more than ``max_joint_step_rad`` between samples).
    """
    start = _as_joints(q_start, "q_start")
    goal = as_pose(goal_pose, "goal_pose")
    v_lin = _positive(limits.cartesian_v_max_m_s if v_max_m_s is None else v_max_m_s, "v_max_m_s")
    a_lin = _positive(
        limits.cartesian_a_max_m_s2 if a_max_m_s2 is None else a_max_m_s2, "a_max_m_s2"
    )
    step_m = _positive(step_m, "step_m")
    step_rad = _positive(step_rad, "step_rad")
    max_joint_step_rad = _positive(max_joint_step_rad, "max_joint_step_rad")
    _check_limits(model, start, 0)

    begin = model.fk(start, frame)
    p0, p1 = begin.position, goal.position
    q0, q1 = begin.quat_xyzw, goal.quat_xyzw
    length_m = float(np.linalg.norm(p1 - p0))
    angle_rad = begin.distance_to(goal)[1]
    n = max(1, math.ceil(length_m / step_m), math.ceil(angle_rad / step_rad))

    waypoints = np.empty((n + 1, N_JOINTS))
    waypoints[0] = start
    previous = start
    for k in range(1, n + 1):
        s = k / n
        position = p0 + s * (p1 - p0) if k < n else p1
        quat = _slerp(q0, q1, s) if k < n else q1
        result = model.ik(
            position,
            quat,
            frame,
            previous,
            position_tol_m=position_tol_m,
            orientation_tol_rad=orientation_tol_rad,
            n_random_seeds=0,
            try_home=False,
            respect_limits=False,
        )
        if result.joints is None:
            raise UnreachableSampleError(
                f"step {k}/{n} (s = {s:.3f}, {s * length_m * 1e3:.0f} mm along the line): "
                f"IK failed ({result.reason}, residual {result.position_error_m * 1e3:.2f} mm,"
                f" {math.degrees(result.orientation_error_rad):.2f} deg)",
                step=k,
                ik_reason=str(result.reason),
            )
        q = result.joints
        _check_limits(model, q, k)
        jump = np.abs(q - previous)
        j = int(np.argmax(jump))
        if jump[j] > max_joint_step_rad:
            raise DiscontinuityError(
                f"step {k}/{n}: joint {j + 1} jumps {math.degrees(jump[j]):.1f} deg "
                f"(allowed {math.degrees(max_joint_step_rad):.1f}); the line passes a "
                "singularity or needs another IK branch: try a joint move first",
                step=k,
                joint=j,
                jump_rad=float(jump[j]),
            )
        waypoints[k] = q
        previous = q

    path_s = np.linspace(0.0, 1.0, n + 1)
    slopes = np.max(np.abs(np.diff(waypoints, axis=0)), axis=0) * n  # max |dq/ds| per joint
    v_s, a_s = math.inf, math.inf
    if length_m > 0.0:
        v_s, a_s = v_lin / length_m, a_lin / length_m
    if angle_rad > 0.0:
        v_s = min(v_s, limits.angular_v_max_rad_s / angle_rad)
        a_s = min(a_s, limits.angular_a_max_rad_s2 / angle_rad)
    profile = _joint_bounded_profile(
        slopes,
        np.asarray(limits.joint_v_max_rad_s),
        np.asarray(limits.joint_a_max_rad_s2),
        v_s,
        a_s,
    )
    return JointTrajectory(waypoints, path_s, profile)
