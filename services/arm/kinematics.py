"""Kinematics of the Kinova Gen2 6-DOF arm with the leaf cutter and the wrist camera.

Pure code: forward kinematics, frame Jacobians, damped-least-squares inverse kinematics
and a cheap self-collision check, all on a Pinocchio model loaded from the URDFs beside
this module (``urdf/<variant>.urdf``, written from shared/FACTS.md's joint table).

Conventions
-----------
* Joint vectors are 6 floats in rad, in Kinova's joint order and sign (the driver's
  ``out/joint_state``, converted from degrees).
* Every pose (``fk`` output, ``ik`` target) is the pose of a frame in the *robot* frame:
  ``base_pose`` places the arm's base there (identity by default, then robot = arm base).
* Quaternions are ``[x, y, z, w]``; poses returned here have ``w >= 0``.
* Frames: the URDF's links (``base_link``, ``link_1`` .. ``link_6``, ``tool`` = Kinova's
  tool frame) plus ``cutter`` (centre of the cutter's chamber opening, +z = approach
  direction) and ``camera`` (x right, y down, z forward), added at run time from the
  offsets given to :class:`ArmModel`, both relative to ``tool``.

An :class:`ArmModel` holds one ``pinocchio.Data`` scratch buffer: use one model per thread.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from importlib import resources
from typing import TypeAlias

import numpy as np
import numpy.typing as npt
import pinocchio as pin
from scipy.linalg.lapack import dposv as _dposv

from .errors import (
    InvalidJointsError,
    InvalidPoseError,
    UnknownFrameError,
    UnknownVariantError,
)

__all__ = [
    "DEFAULT_CAMERA_MOUNT",
    "DEFAULT_CUTTER_OFFSET",
    "DEFAULT_VARIANT",
    "HOME_Q",
    "N_JOINTS",
    "REACH_M",
    "VARIANTS",
    "ArmModel",
    "Capsule",
    "IKReason",
    "IKResult",
    "Pose",
    "PoseLike",
    "as_pose",
    "dh_fk",
    "wrap_to_seed",
]

FloatArray: TypeAlias = npt.NDArray[np.float64]
ArrayLike: TypeAlias = npt.ArrayLike

N_JOINTS = 6
VARIANTS: tuple[str, ...] = ("j2n6s300", "j2s6s300")
DEFAULT_VARIANT = "j2n6s300"

# Joints (0-based) that turn without end on the real arm; the URDF gives them +-4 pi.
_CONTINUOUS_JOINTS: dict[str, tuple[int, ...]] = {
    "j2n6s300": (0, 3, 4, 5),
    "j2s6s300": (0, 3, 5),
}

#: Home joint vector from the public MoveIt config (FACTS.md), rad. Given there for j2n6s300;
#: it is used for j2s6s300 too (in its limits; the tool pose then differs, *unverified*).
HOME_Q: FloatArray = np.array([4.8047, 2.9248, 1.0020, 4.2032, 1.4458, 1.3233])
HOME_Q.setflags(write=False)

#: Reach of the tool frame from the shoulder (joint 2), with a margin over FACTS' "about 0.9 m".
REACH_M = 0.95
#: Height of the shoulder (joint 2 axis) above the base: Kinova's D1.
_SHOULDER_HEIGHT_M = 0.2755

_QUAT_NORM_TOL = 1e-3
#: Largest joint change of one IK step, rad.
_MAX_STEP_RAD = 0.5
#: An IK descent that has not cut its error by 10 % in this many steps gives up.
_STALL_ITERATIONS = 12
#: Weight of 1 rad against 1 m when ranking IK attempts.
_RAD_TO_M = 0.1
_TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------------------
# Poses


def _validated_position(position: ArrayLike, what: str = "position") -> FloatArray:
    p = np.array(position, dtype=np.float64).reshape(-1) if np.ndim(position) else None
    if p is None or p.shape != (3,):
        raise InvalidPoseError(
            f"{what} must be 3 floats [x, y, z] in m, got {position!r}", reason="bad_shape"
        )
    if not np.all(np.isfinite(p)):
        raise InvalidPoseError(f"{what} must be finite, got {p.tolist()}", reason="non_finite")
    return p


def _validated_quat(quat_xyzw: ArrayLike, what: str = "quat_xyzw") -> FloatArray:
    """A unit quaternion: tiny norm errors (<= 1e-3) are normalised, larger ones rejected."""
    qt = np.array(quat_xyzw, dtype=np.float64).reshape(-1) if np.ndim(quat_xyzw) else None
    if qt is None or qt.shape != (4,):
        raise InvalidPoseError(
            f"{what} must be 4 floats [x, y, z, w], got {quat_xyzw!r}", reason="bad_shape"
        )
    if not np.all(np.isfinite(qt)):
        raise InvalidPoseError(f"{what} must be finite, got {qt.tolist()}", reason="non_finite")
    norm = float(np.linalg.norm(qt))
    if abs(norm - 1.0) > _QUAT_NORM_TOL:
        raise InvalidPoseError(
            f"{what} must be a unit quaternion [x, y, z, w]; its norm is {norm:.6g} "
            f"(allowed 1 +- {_QUAT_NORM_TOL:g})",
            reason="bad_quaternion",
        )
    return qt / norm


def _quat_from_matrix(rotation: FloatArray) -> FloatArray:
    qt = np.array(pin.Quaternion(np.asarray(rotation, dtype=np.float64)).coeffs())
    return -qt if qt[3] < 0.0 else qt


def _matrix_from_quat(quat_xyzw: FloatArray) -> FloatArray:
    x, y, z, w = quat_xyzw
    return np.array(pin.Quaternion(w, x, y, z).toRotationMatrix())


@dataclass(frozen=True, eq=False)
class Pose:
    """A rigid pose: ``position`` (m, shape (3,)) and unit ``quat_xyzw`` (shape (4,)).

    The arrays are read-only copies. The constructor validates: finite values, unit
    quaternion (norm within 1e-3, then normalised), else :class:`InvalidPoseError`.
    """

    position: FloatArray
    quat_xyzw: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))

    def __post_init__(self) -> None:
        p = _validated_position(self.position)
        qt = _validated_quat(self.quat_xyzw)
        p.setflags(write=False)
        qt.setflags(write=False)
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "quat_xyzw", qt)

    @classmethod
    def identity(cls) -> Pose:
        return cls(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))

    @classmethod
    def from_matrix(cls, matrix: ArrayLike) -> Pose:
        """From a 4x4 homogeneous transform (its rotation block must be orthonormal)."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise InvalidPoseError("expected a finite 4x4 matrix", reason="bad_shape")
        return cls(m[:3, 3], _quat_from_matrix(m[:3, :3]))

    @classmethod
    def from_se3(cls, placement: pin.SE3) -> Pose:
        return cls(np.array(placement.translation), _quat_from_matrix(placement.rotation))

    def rotation_matrix(self) -> FloatArray:
        return _matrix_from_quat(self.quat_xyzw)

    def as_matrix(self) -> FloatArray:
        """The 4x4 homogeneous transform."""
        m = np.eye(4)
        m[:3, :3] = self.rotation_matrix()
        m[:3, 3] = self.position
        return m

    def as_se3(self) -> pin.SE3:
        return pin.SE3(self.rotation_matrix(), np.array(self.position))

    def inverse(self) -> Pose:
        return Pose.from_se3(self.as_se3().inverse())

    def __matmul__(self, other: Pose) -> Pose:
        """Composition: ``a @ b`` is the pose of ``b``'s frame seen from ``a``'s parent."""
        return Pose.from_se3(self.as_se3() * other.as_se3())

    def distance_to(self, other: Pose) -> tuple[float, float]:
        """(position distance in m, rotation angle in rad) between two poses."""
        dp = float(np.linalg.norm(self.position - other.position))
        dot = abs(float(np.dot(self.quat_xyzw, other.quat_xyzw)))
        return dp, 2.0 * math.acos(min(1.0, dot))

    def __repr__(self) -> str:
        p = np.array2string(self.position, precision=4)
        qt = np.array2string(self.quat_xyzw, precision=4)
        return f"Pose(position={p}, quat_xyzw={qt})"


#: A pose given as a :class:`Pose` or as ``(position [x, y, z], quat [x, y, z, w])``.
PoseLike: TypeAlias = Pose | tuple[ArrayLike, ArrayLike]


def as_pose(value: PoseLike, what: str = "pose") -> Pose:
    """``value`` as a validated :class:`Pose` (see :data:`PoseLike`)."""
    if isinstance(value, Pose):
        return value
    try:
        position, quat_xyzw = value
    except (TypeError, ValueError) as exc:
        raise InvalidPoseError(
            f"{what} must be a Pose or (position [x, y, z], quat [x, y, z, w])",
            reason="bad_shape",
        ) from exc
    return Pose(_validated_position(position, what), _validated_quat(quat_xyzw, what))


#: Cutter chamber opening relative to Kinova's tool frame (default; configurable).
DEFAULT_CUTTER_OFFSET = Pose(np.array([0.0, 0.0, 0.205]))
#: Camera optical frame relative to Kinova's tool frame (default; configurable).
DEFAULT_CAMERA_MOUNT = Pose(np.array([0.0, 0.07, 0.03]))


# --------------------------------------------------------------------------------------
# IK result


class IKReason(StrEnum):
    """Why an IK call returned what it did (``IKResult.reason``)."""

    OK = "ok"
    OUT_OF_REACH = "out_of_reach"
    NO_CONVERGENCE = "no_convergence"
    SELF_COLLISION = "self_collision"


@dataclass(frozen=True, eq=False)
class IKResult:
    """Outcome of :meth:`ArmModel.ik`.

    ``joints`` is ``None`` unless ``reason == "ok"``. The errors are those of the returned
    solution, or of the best attempt when there is none (``inf`` when no attempt ran, as
    for a target out of reach). ``iterations`` counts Jacobian evaluations over all seeds.
    """

    joints: FloatArray | None
    reason: str
    position_error_m: float
    orientation_error_rad: float
    iterations: int

    @property
    def ok(self) -> bool:
        return self.joints is not None


# --------------------------------------------------------------------------------------
# Helpers on joint vectors


def _validated_joints(q: ArrayLike, what: str = "q") -> FloatArray:
    arr = np.array(q, dtype=np.float64).reshape(-1) if np.ndim(q) else np.array([q], float)
    if arr.shape != (N_JOINTS,):
        raise InvalidJointsError(
            f"{what} must hold {N_JOINTS} joint angles in rad, got {arr.size}",
            reason="bad_length",
        )
    if not np.all(np.isfinite(arr)):
        raise InvalidJointsError(f"{what} must be finite, got {arr.tolist()}", reason="non_finite")
    return arr


def wrap_to_seed(q: ArrayLike, seed: ArrayLike, continuous: ArrayLike) -> FloatArray:
    """``q`` with each joint where ``continuous`` is true moved by a multiple of 2 pi to
    within pi of ``seed``; other joints unchanged."""
    qa = np.array(q, dtype=np.float64)
    sa = np.asarray(seed, dtype=np.float64)
    mask = np.asarray(continuous, dtype=bool)
    turns = np.round((qa - sa) / _TWO_PI)
    qa[mask] -= _TWO_PI * turns[mask]
    return qa


# --------------------------------------------------------------------------------------
# Kinova's classic DH (the cross-check)


def dh_fk(q: ArrayLike) -> FloatArray:
    """Tool frame of j2n6s300 from Kinova's classic DH parameters (FACTS.md), 4x4, m.

    Independent of the URDF; used only to cross-check it. Its base frame is the URDF's
    ``base_link`` exactly (no fixed transform is needed) and its last frame is Kinova's
    tool frame, orientation included; the two agree to about 0.08 mm, the rounding of the
    joint table's wrist offsets (0.03703, 0.06414 vs 0.0741 sin/cos 30 deg).
    """
    qa = _validated_joints(q)
    d1, d2, d3, d4, d5, d6, e2 = 0.2755, 0.41, 0.2073, 0.0741, 0.0741, 0.160, 0.0098
    aa = math.pi / 6.0  # half the 60 deg wrist angle
    k = math.sin(aa) / math.sin(2.0 * aa)
    alpha = (math.pi / 2, math.pi, math.pi / 2, 2 * aa, 2 * aa, math.pi)
    a = (0.0, d2, 0.0, 0.0, 0.0, 0.0)
    d = (d1, 0.0, -e2, -(d3 + k * d4), -(k * d4 + k * d5), -(k * d5 + d6))
    theta = (
        -qa[0],
        qa[1] - math.pi / 2,
        qa[2] + math.pi / 2,
        qa[3],
        qa[4] - math.pi,
        qa[5] + math.pi / 2,
    )
    t = np.eye(4)
    for th, al, ai, di in zip(theta, alpha, a, d, strict=True):
        ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(al), math.sin(al)
        t = t @ np.array(
            [
                [ct, -st * ca, st * sa, ai * ct],
                [st, ct * ca, -ct * sa, ai * st],
                [0.0, sa, ca, di],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
    return t


# --------------------------------------------------------------------------------------
# Self-collision geometry


@dataclass(frozen=True)
class Capsule:
    """A segment between two named points of the arm, swept by a sphere of ``radius_m``.

    Points: ``base`` (base frame origin), ``j1`` .. ``j6`` (joint origins), ``tool``,
    ``cutter``.
    """

    name: str
    start: str
    end: str
    radius_m: float


#: Rough envelope of the links (Kinova actuators are about 0.07-0.1 m across) and the
#: cutter (chamber opening 110 x 45 mm). Deliberately slim: it catches folding the arm
#: into itself, not grazing contact.
DEFAULT_CAPSULES: tuple[Capsule, ...] = (
    Capsule("base", "base", "j2", 0.05),
    Capsule("upper_arm", "j2", "j3", 0.045),
    Capsule("forearm", "j3", "j4", 0.04),
    Capsule("wrist_1", "j4", "j5", 0.035),
    Capsule("wrist_2", "j5", "j6", 0.035),
    Capsule("hand", "j6", "tool", 0.04),
    Capsule("cutter", "tool", "cutter", 0.05),
)

_COLLISION_POINTS = ("base", "j1", "j2", "j3", "j4", "j5", "j6", "tool", "cutter")

#: Pairs tested against each other: links at least two apart in the chain (neighbours
#: always touch at their shared joint).
DEFAULT_COLLISION_PAIRS: tuple[tuple[str, str], ...] = (
    ("base", "forearm"),
    ("base", "wrist_1"),
    ("base", "wrist_2"),
    ("base", "hand"),
    ("base", "cutter"),
    ("upper_arm", "wrist_2"),
    ("upper_arm", "hand"),
    ("upper_arm", "cutter"),
    ("forearm", "hand"),
    ("forearm", "cutter"),
    ("wrist_1", "cutter"),
)


# --------------------------------------------------------------------------------------
# The model


class ArmModel:
    """Kinematic model of one arm variant with its cutter and camera frames.

    Args:
        variant: ``"j2n6s300"`` (non-spherical wrist, default) or ``"j2s6s300"``.
        cutter_offset: pose of the ``cutter`` frame in the ``tool`` frame.
        camera_mount: pose of the ``camera`` frame in the ``tool`` frame.
        base_pose: pose of the arm's base in the robot frame; every pose in and out of
            this model is in the robot frame.
        capsules, collision_pairs: the self-collision envelope (see ``DEFAULT_CAPSULES``).
        rng_seed: seed of the IK's random restarts (fixed so results are repeatable).
    """

    def __init__(
        self,
        variant: str = DEFAULT_VARIANT,
        *,
        cutter_offset: PoseLike = DEFAULT_CUTTER_OFFSET,
        camera_mount: PoseLike = DEFAULT_CAMERA_MOUNT,
        base_pose: PoseLike | None = None,
        capsules: Sequence[Capsule] = DEFAULT_CAPSULES,
        collision_pairs: Sequence[tuple[str, str]] = DEFAULT_COLLISION_PAIRS,
        rng_seed: int = 20240607,
    ) -> None:
        if variant not in VARIANTS:
            raise UnknownVariantError(
                f"unknown arm variant {variant!r}; known: {', '.join(VARIANTS)}"
            )
        self.variant = variant
        self.cutter_offset = as_pose(cutter_offset, "cutter_offset")
        self.camera_mount = as_pose(camera_mount, "camera_mount")
        self.base_pose = Pose.identity() if base_pose is None else as_pose(base_pose, "base_pose")
        self._rng_seed = rng_seed

        urdf = resources.files(__package__).joinpath("urdf", f"{variant}.urdf")
        with resources.as_file(urdf) as path:
            model = pin.buildModelFromUrdf(str(path))
        if model.nq != N_JOINTS or model.nv != N_JOINTS:
            raise RuntimeError(f"{urdf} should have {N_JOINTS} revolute joints, has nq={model.nq}")

        # Bake the base pose in, so every placement and Jacobian is in the robot frame.
        base_se3 = self.base_pose.as_se3()
        model.jointPlacements[1] = base_se3 * model.jointPlacements[1]
        base_fid = model.getFrameId("base_link")
        model.frames[base_fid].placement = base_se3 * model.frames[base_fid].placement

        tool = model.frames[model.getFrameId("tool")]
        for name, offset in (("cutter", self.cutter_offset), ("camera", self.camera_mount)):
            model.addFrame(
                pin.Frame(
                    name,
                    tool.parentJoint,
                    model.getFrameId("tool"),
                    tool.placement * offset.as_se3(),
                    pin.FrameType.OP_FRAME,
                ),
                False,
            )
        self._model = model
        self._data = model.createData()

        self._lower = np.array(model.lowerPositionLimit, dtype=np.float64)
        self._upper = np.array(model.upperPositionLimit, dtype=np.float64)
        self._max_speed = np.array(model.velocityLimit, dtype=np.float64)
        self._effort = np.array(model.effortLimit, dtype=np.float64)
        self._continuous = np.zeros(N_JOINTS, dtype=bool)
        self._continuous[list(_CONTINUOUS_JOINTS[variant])] = True
        for arr in (self._lower, self._upper, self._max_speed, self._effort, self._continuous):
            arr.setflags(write=False)

        self._frame_ids = {f.name: i for i, f in enumerate(model.frames) if f.name != "universe"}
        self._shoulder_m = np.array(base_se3.act(np.array([0.0, 0.0, _SHOULDER_HEIGHT_M])))

        self._tool_fid = self._frame_id("tool")
        # Triangle-inequality reach of the tool from the shoulder point: joint 2's offset
        # from the base axis, then every link after it.
        joint2 = model.jointPlacements[2]  # in joint 1's frame, whose z is the base axis
        self._tool_chain_m = float(
            np.linalg.norm(joint2.translation[:2])
            + sum(
                np.linalg.norm(model.jointPlacements[j].translation) for j in range(3, N_JOINTS + 1)
            )
            + np.linalg.norm(model.frames[self._tool_fid].placement.translation)
        )
        self._cutter_fid = self._frame_id("cutter")
        self._reach_cache: dict[str, float] = {}
        self._setup_collision(tuple(capsules), tuple(collision_pairs))

    # ---------------------------------------------------------------- properties

    @property
    def pin_model(self) -> pin.Model:
        """The underlying Pinocchio model (robot frame; with cutter and camera frames)."""
        return self._model

    @property
    def frame_names(self) -> tuple[str, ...]:
        return tuple(self._frame_ids)

    @property
    def joint_limits(self) -> tuple[FloatArray, FloatArray]:
        """(lower, upper) joint limits in rad; continuous joints get +-4 pi."""
        return self._lower, self._upper

    @property
    def max_speed_rad_s(self) -> FloatArray:
        """The arm's maximum joint speeds (36 deg/s large, 48 deg/s small), rad/s."""
        return self._max_speed

    @property
    def effort_limit_nm(self) -> FloatArray:
        return self._effort

    @property
    def continuous_joints(self) -> FloatArray:
        """Boolean mask of the joints that turn without end."""
        return self._continuous

    @property
    def home_q(self) -> FloatArray:
        return HOME_Q

    @property
    def shoulder_position_m(self) -> FloatArray:
        """Shoulder (joint 2 axis on the base axis) in the robot frame."""
        return self._shoulder_m.copy()

    def reach_m(self, frame: str = "tool") -> float:
        """Upper bound of the distance from the shoulder that ``frame`` can reach:
        ``max(REACH_M, chain bound of the tool)`` plus the frame's offset from the tool.

        The chain bound (sum of the link lengths from the shoulder, triangle inequality)
        is 0.927 m for j2n6s300 and 0.987 m for j2s6s300 (longer spherical wrist).
        """
        cached = self._reach_cache.get(frame)
        if cached is not None:
            return cached
        frame_obj = self._model.frames[self._frame_id(frame)]
        reach = max(REACH_M, self._tool_chain_m)
        if frame_obj.parentJoint == N_JOINTS:
            tool = self._model.frames[self._tool_fid]
            reach += float(np.linalg.norm(tool.placement.actInv(frame_obj.placement).translation))
        self._reach_cache[frame] = reach
        return reach

    # ---------------------------------------------------------------- basics

    def _frame_id(self, frame: str) -> int:
        try:
            return self._frame_ids[frame]
        except KeyError:
            raise UnknownFrameError(
                f"unknown frame {frame!r}; known: {', '.join(self._frame_ids)}"
            ) from None

    def within_limits(self, q: ArrayLike, tol_rad: float = 1e-9) -> bool:
        qa = _validated_joints(q)
        return bool(np.all(qa >= self._lower - tol_rad) and np.all(qa <= self._upper + tol_rad))

    def wrap_to_seed(self, q: ArrayLike, seed: ArrayLike) -> FloatArray:
        """``q`` with its continuous joints moved by whole turns to within pi of ``seed``
        (then by one more turn if that leaves the +-4 pi software limits)."""
        return self._wrap_to_seed(_validated_joints(q), _validated_joints(seed, "seed"))

    def _wrap_to_seed(self, q: FloatArray, seed: FloatArray) -> FloatArray:
        qa = wrap_to_seed(q, seed, self._continuous)
        qa = np.where(self._continuous & (qa > self._upper), qa - _TWO_PI, qa)
        return np.where(self._continuous & (qa < self._lower), qa + _TWO_PI, qa)

    def fk(self, q: ArrayLike, frame: str = "tool") -> Pose:
        """Pose of ``frame`` in the robot frame at joint vector ``q``."""
        fid = self._frame_id(frame)
        qa = _validated_joints(q)
        pin.forwardKinematics(self._model, self._data, qa)
        return Pose.from_se3(pin.updateFramePlacement(self._model, self._data, fid))

    def jacobian(self, q: ArrayLike, frame: str = "tool") -> FloatArray:
        """6x6 Jacobian of ``frame``: rows [linear velocity of its origin (m/s); angular
        velocity (rad/s)], both in the robot frame (Pinocchio's LOCAL_WORLD_ALIGNED)."""
        fid = self._frame_id(frame)
        qa = _validated_joints(q)
        return np.array(
            pin.computeFrameJacobian(self._model, self._data, qa, fid, pin.LOCAL_WORLD_ALIGNED)
        )

    # ---------------------------------------------------------------- self-collision

    def _setup_collision(
        self, capsules: tuple[Capsule, ...], pairs: tuple[tuple[str, str], ...]
    ) -> None:
        """Each capsule becomes a chain of spheres of its radius, spaced at most one radius
        apart (the chain's outline is within 0.14 radius of the capsule's); the test is
        then one sphere-sphere distance matrix, masked to the tested capsule pairs."""
        by_name = {c.name: c for c in capsules}
        unknown = {n for pair in pairs for n in pair} - set(by_name)
        unknown |= {p for c in capsules for p in (c.start, c.end)} - set(_COLLISION_POINTS)
        if unknown:
            raise ValueError(f"collision envelope names unknown capsules or points: {unknown}")
        point_index = {p: i for i, p in enumerate(_COLLISION_POINTS)}
        home_pts = self._collision_points(HOME_Q)  # capsule lengths are rigid
        start_idx: list[int] = []
        end_idx: list[int] = []
        fraction: list[float] = []
        radius: list[float] = []
        owner: list[int] = []
        for k, cap in enumerate(capsules):
            i, j = point_index[cap.start], point_index[cap.end]
            length = float(np.linalg.norm(home_pts[j] - home_pts[i]))
            n = max(2, math.ceil(length / cap.radius_m) + 1)
            for f in np.linspace(0.0, 1.0, n):
                start_idx.append(i)
                end_idx.append(j)
                fraction.append(float(f))
                radius.append(cap.radius_m)
                owner.append(k)
        index = {c.name: k for k, c in enumerate(capsules)}
        tested = np.zeros((len(capsules), len(capsules)), dtype=bool)
        for a, b in pairs:
            tested[index[a], index[b]] = tested[index[b], index[a]] = True
        own = np.array(owner)
        rad = np.array(radius)
        self._sphere_start = np.array(start_idx, dtype=np.intp)
        self._sphere_end = np.array(end_idx, dtype=np.intp)
        self._sphere_fraction = np.array(fraction)[:, None]
        self._sphere_owner = own
        self._sphere_radius_m = rad
        self._sphere_mask = tested[own[:, None], own[None, :]]
        self._sphere_contact_m2 = (rad[:, None] + rad[None, :]) ** 2
        self._capsules = capsules
        self._collision_pairs = tuple((index[a], index[b]) for a, b in pairs)

    def _collision_points(self, q: FloatArray) -> FloatArray:
        """Robot-frame points named in ``_COLLISION_POINTS`` at ``q``."""
        model, data = self._model, self._data
        pin.forwardKinematics(model, data, q)
        pts = np.empty((len(_COLLISION_POINTS), 3))
        pts[0] = self.base_pose.position
        for j in range(1, N_JOINTS + 1):
            pts[j] = data.oMi[j].translation
        pts[7] = pin.updateFramePlacement(model, data, self._tool_fid).translation
        pts[8] = pin.updateFramePlacement(model, data, self._cutter_fid).translation
        return pts

    def self_collision(self, q: ArrayLike) -> bool:
        """True when two tested (non-neighbouring) parts of the arm + cutter envelope
        overlap; see ``DEFAULT_CAPSULES`` and ``DEFAULT_COLLISION_PAIRS``."""
        return self._self_collision(_validated_joints(q))

    def _self_collision(self, q: FloatArray) -> bool:
        pts = self._collision_points(q)
        start = pts[self._sphere_start]
        centres = start + self._sphere_fraction * (pts[self._sphere_end] - start)
        # |a - b|^2 = |a|^2 + |b|^2 - 2 a.b from one Gram matrix (cheaper than broadcasting).
        gram = centres @ centres.T
        sq = np.diag(gram)
        dist2 = sq[:, None] + sq[None, :] - 2.0 * gram
        return bool(np.any((dist2 < self._sphere_contact_m2) & self._sphere_mask))

    def collision_clearances_m(self, q: ArrayLike) -> dict[tuple[str, str], float]:
        """Clearance between the sphere chains of every tested capsule pair, m (negative
        = overlap; the depth of the deepest sphere overlap)."""
        pts = self._collision_points(_validated_joints(q))
        start = pts[self._sphere_start]
        centres = start + self._sphere_fraction * (pts[self._sphere_end] - start)
        dist = np.linalg.norm(centres[:, None, :] - centres[None, :, :], axis=2)
        gap = dist - (self._sphere_radius_m[:, None] + self._sphere_radius_m[None, :])
        out: dict[tuple[str, str], float] = {}
        for a, b in self._collision_pairs:
            rows = self._sphere_owner == a
            cols = self._sphere_owner == b
            out[(self._capsules[a].name, self._capsules[b].name)] = float(
                gap[np.ix_(rows, cols)].min()
            )
        return out

    # ---------------------------------------------------------------- inverse kinematics

    def ik(
        self,
        position: ArrayLike,
        quat_xyzw: ArrayLike,
        frame: str = "cutter",
        q_seed: ArrayLike | None = None,
        *,
        position_tol_m: float = 1e-3,
        orientation_tol_rad: float = math.radians(0.5),
        max_iterations: int = 100,
        n_random_seeds: int = 16,
        try_home: bool = True,
        reject_self_collision: bool = True,
        respect_limits: bool = True,
    ) -> IKResult:
        """Joint vector placing ``frame`` at ``position`` / ``quat_xyzw`` (robot frame).

        Damped least squares on Pinocchio's frame Jacobian, joints clamped to their limits
        after every step. Starts from ``q_seed`` (else home); if that fails, from home and
        from ``n_random_seeds`` random vectors (fixed RNG), and returns the valid solution
        nearest to the seed. Continuous joints are wrapped to within pi of the seed.
        Solutions in self-collision are skipped unless ``reject_self_collision`` is false.
        With ``respect_limits=False`` the joints are not clamped (the caller checks
        ``within_limits``; the motion planner uses it to name the joint at fault).

        Raises :class:`InvalidPoseError` / :class:`InvalidJointsError` for malformed input
        (NaN, non-unit quaternion, wrong length). An unreachable target is not an error:
        the result then has ``joints=None`` and ``reason`` says why.
        """
        fid = self._frame_id(frame)
        target_p = _validated_position(position)
        target_r = _matrix_from_quat(_validated_quat(quat_xyzw))
        reference = HOME_Q.copy() if q_seed is None else _validated_joints(q_seed, "q_seed")

        distance_m = float(np.linalg.norm(target_p - self._shoulder_m))
        if distance_m > self.reach_m(frame):
            return IKResult(None, IKReason.OUT_OF_REACH, math.inf, math.inf, 0)

        total_iterations = 0
        best_err = (math.inf, math.inf)
        found: list[tuple[float, FloatArray, float, float]] = []
        any_collision = False
        for k, seed in enumerate(
            self._seeds(reference, q_seed is not None and try_home, n_random_seeds)
        ):
            q, err_p, err_o, iters = self._dls(
                fid,
                target_p,
                target_r,
                seed,
                position_tol_m,
                orientation_tol_rad,
                max_iterations,
                respect_limits,
            )
            total_iterations += iters
            if err_p + _RAD_TO_M * err_o < best_err[0] + _RAD_TO_M * best_err[1]:
                best_err = (err_p, err_o)
            if err_p > position_tol_m or err_o > orientation_tol_rad:
                continue
            q = self._wrap_to_seed(q, reference)
            if reject_self_collision and self._self_collision(q):
                any_collision = True
                continue
            found.append((float(np.linalg.norm(q - reference)), q, err_p, err_o))
            if k == 0:
                break  # the seed's own basin: nearest by continuity, stop here
        if not found:
            reason = IKReason.SELF_COLLISION if any_collision else IKReason.NO_CONVERGENCE
            return IKResult(None, reason, best_err[0], best_err[1], total_iterations)
        _, q, err_p, err_o = min(found, key=lambda item: item[0])
        q.setflags(write=False)
        return IKResult(q, IKReason.OK, err_p, err_o, total_iterations)

    def ik_solutions(
        self,
        position: ArrayLike,
        quat_xyzw: ArrayLike,
        frame: str = "cutter",
        q_seeds: Sequence[ArrayLike] = (),
        reference: ArrayLike | None = None,
        *,
        n_random_seeds: int = 8,
        position_tol_m: float = 1e-3,
        orientation_tol_rad: float = math.radians(0.5),
        max_iterations: int = 100,
    ) -> list[FloatArray]:
        """Every distinct joint vector found that places ``frame`` at the pose: one descent
        from each of ``q_seeds``, from home and from ``n_random_seeds`` random vectors (the
        fixed RNG of :meth:`ik`). Each is within the limits, free of self-collision and has
        its continuous joints wrapped to within pi of ``reference`` (default home). Unlike
        :meth:`ik`, which keeps to the seed's branch, this finds the arm's other branches
        (elbow, wrist) for a caller that chooses among them, such as the quickest move.
        Empty when the pose is out of reach or no descent converged."""
        fid = self._frame_id(frame)
        target_p = _validated_position(position)
        target_r = _matrix_from_quat(_validated_quat(quat_xyzw))
        ref = HOME_Q.copy() if reference is None else _validated_joints(reference, "reference")
        if float(np.linalg.norm(target_p - self._shoulder_m)) > self.reach_m(frame):
            return []
        seeds = [_validated_joints(q, "q_seeds") for q in q_seeds]
        found: list[FloatArray] = []
        for seed in itertools.chain(seeds, self._seeds(ref, True, n_random_seeds)):
            q, err_p, err_o, _ = self._dls(
                fid,
                target_p,
                target_r,
                np.minimum(np.maximum(seed, self._lower), self._upper),
                position_tol_m,
                orientation_tol_rad,
                max_iterations,
            )
            if err_p > position_tol_m or err_o > orientation_tol_rad:
                continue
            q = self._wrap_to_seed(q, ref)
            if any(np.abs(q - other).max() < 1e-3 for other in found):
                continue
            if self._self_collision(q):
                continue
            q.setflags(write=False)
            found.append(q)
        return found

    def _seeds(self, reference: FloatArray, with_home: bool, n_random: int) -> Iterator[FloatArray]:
        """The reference (clamped into the limits), home, then seeded-random vectors:
        limited joints uniform in their range, continuous ones within pi of the reference.
        Lazy: later seeds cost nothing when an earlier one succeeds."""
        first = np.minimum(np.maximum(reference, self._lower), self._upper)
        yield first
        if with_home and not np.array_equal(first, HOME_Q):
            yield HOME_Q.copy()
        if n_random > 0:
            rng = np.random.default_rng(self._rng_seed)
            lo = np.where(self._continuous, reference - math.pi, self._lower)
            hi = np.where(self._continuous, reference + math.pi, self._upper)
            for _ in range(n_random):
                yield np.minimum(np.maximum(rng.uniform(lo, hi), self._lower), self._upper)

    def _dls(
        self,
        fid: int,
        target_p: FloatArray,
        target_r: FloatArray,
        q0: FloatArray,
        tol_p: float,
        tol_o: float,
        max_iterations: int,
        respect_limits: bool = True,
    ) -> tuple[FloatArray, float, float, int]:
        """One damped-least-squares descent. Returns (q, position error, orientation error,
        Jacobian evaluations). Once inside the tolerance it refines a few more steps
        (quadratic convergence: usually to micrometres) and returns the best point seen.
        It gives up early when the error stalls (clamped at a limit, local minimum)."""
        model, data = self._model, self._data
        if respect_limits:
            lower, upper = self._lower, self._upper
        else:
            lower, upper = np.full(N_JOINTS, -np.inf), np.full(N_JOINTS, np.inf)
        err = np.empty(6)
        q = q0.copy()
        best: tuple[FloatArray, float, float] | None = None
        refine_left = 3
        err_p = err_o = math.inf
        progress_merit, progress_iteration = math.inf, 0
        iterations = 0
        for iterations in range(1, max_iterations + 1):
            jac = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
            placement = data.oMf[fid]
            err[:3] = target_p - placement.translation
            err[3:] = pin.log3(target_r @ placement.rotation.T)
            err_p, err_o = math.sqrt(err[:3] @ err[:3]), math.sqrt(err[3:] @ err[3:])
            if err_p <= tol_p and err_o <= tol_o:
                if best is None or err_p + _RAD_TO_M * err_o < best[1] + _RAD_TO_M * best[2]:
                    best = (q.copy(), err_p, err_o)
                refine_left -= 1
                if refine_left < 0 or (err_p < 1e-3 * tol_p and err_o < 1e-3 * tol_o):
                    break
            merit = err_p + _RAD_TO_M * err_o
            if merit < 0.9 * progress_merit:
                progress_merit, progress_iteration = merit, iterations
            elif iterations - progress_iteration >= _STALL_ITERATIONS:
                break  # stuck (a joint limit or a local minimum): let another seed try
            # Damping grows with the error (Levenberg-Marquardt style): long steps far
            # from the goal or near singularities stay bounded, near the goal it vanishes.
            damping = 1e-6 + 1e-2 * float(err @ err)
            normal = jac @ jac.T
            normal.flat[::7] += damping
            _, x, info = _dposv(normal, err)
            if info != 0:  # not positive definite: cannot happen with damping > 0
                x = np.linalg.lstsq(normal, err, rcond=None)[0]
            dq = jac.T @ x
            step = float(np.abs(dq).max())
            if step > _MAX_STEP_RAD:
                dq *= _MAX_STEP_RAD / step
            q = np.minimum(np.maximum(q + dq, lower), upper)
        if best is not None:
            return best[0], best[1], best[2], iterations
        return q, err_p, err_o, iterations
