"""Errors of the arm package, all under one root, :class:`ArmError`.

Two families:

* :class:`ArmInputError` (also a :class:`ValueError`): the caller passed something that is
  not a valid request (NaN, a quaternion that is not unit, a joint vector of the wrong
  length, an unknown frame or variant). Fix the input; retrying will not help.
* :class:`PlanningError`: the request was valid but no motion satisfies it (a sample of a
  straight line is unreachable, crosses a joint limit or needs a joint to jump). Choose
  another goal or a joint-space move.

A target that is merely out of reach is *not* an error for inverse kinematics:
``ArmModel.ik`` returns an ``IKResult`` with ``joints=None`` and a reason.

Every error carries a short machine-readable ``reason`` (the same vocabulary as
``IKResult.reason``) besides its human-readable message.
"""

from __future__ import annotations

__all__ = [
    "ArmError",
    "ArmInputError",
    "DiscontinuityError",
    "InvalidJointsError",
    "InvalidLimitsError",
    "InvalidPoseError",
    "JointLimitError",
    "PlanningError",
    "UnknownFrameError",
    "UnknownVariantError",
    "UnreachableSampleError",
]


class ArmError(Exception):
    """Root of every error raised by ``leafbot.services.arm``."""

    reason: str = "arm_error"

    def __init__(self, message: str, *, reason: str | None = None) -> None:
        super().__init__(message)
        if reason is not None:
            self.reason = reason


class ArmInputError(ArmError, ValueError):
    """An argument is malformed; the message says which and what is expected."""

    reason = "invalid_input"


class InvalidPoseError(ArmInputError):
    """A position or quaternion is not finite, has the wrong shape, or is not unit.

    ``reason`` is one of ``"non_finite"``, ``"bad_shape"``, ``"bad_quaternion"``.
    """

    reason = "invalid_pose"


class InvalidJointsError(ArmInputError):
    """A joint vector has the wrong length or holds NaN/inf.

    ``reason`` is ``"bad_length"`` or ``"non_finite"``.
    """

    reason = "invalid_joints"


class InvalidLimitsError(ArmInputError):
    """A speed, acceleration or step limit is not finite and positive."""

    reason = "invalid_limits"


class UnknownFrameError(ArmInputError):
    """The frame name is not one of the model's frames (see ``ArmModel.frame_names``)."""

    reason = "unknown_frame"


class UnknownVariantError(ArmInputError):
    """The arm variant has no URDF here (see ``kinematics.VARIANTS``)."""

    reason = "unknown_variant"


class PlanningError(ArmError):
    """No trajectory satisfies the request.

    ``step`` is the index of the failing sample along the path (``None`` when it does not
    apply).
    """

    reason = "planning_failed"

    def __init__(self, message: str, *, reason: str | None = None, step: int | None = None):
        super().__init__(message, reason=reason)
        self.step = step


class UnreachableSampleError(PlanningError):
    """IK found no solution for sample ``step``; ``ik_reason`` is the IK's reason."""

    reason = "unreachable_sample"

    def __init__(self, message: str, *, step: int, ik_reason: str) -> None:
        super().__init__(message, step=step)
        self.ik_reason = ik_reason


class JointLimitError(PlanningError):
    """Sample ``step`` needs joint ``joint`` (0-based) at ``value_rad``, outside its limits."""

    reason = "joint_limit"

    def __init__(self, message: str, *, step: int, joint: int, value_rad: float) -> None:
        super().__init__(message, step=step)
        self.joint = joint
        self.value_rad = value_rad


class DiscontinuityError(PlanningError):
    """Between samples ``step - 1`` and ``step`` joint ``joint`` jumps by ``jump_rad``.

    Usually the IK switched branch (elbow or wrist flip) or the line passes a singularity.
    """

    reason = "discontinuity"

    def __init__(self, message: str, *, step: int, joint: int, jump_rad: float) -> None:
        super().__init__(message, step=step)
        self.joint = joint
        self.jump_rad = jump_rad
