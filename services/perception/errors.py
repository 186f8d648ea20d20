"""Exceptions of the perception service: one root, each error carries its data."""

from __future__ import annotations

from collections.abc import Iterable


class PerceptionError(Exception):
    """Root of every error the perception core raises on purpose."""


class InvalidInputError(PerceptionError, ValueError):
    """An array or argument has the wrong shape, type or value; fix the caller."""


class IntrinsicsMismatchError(InvalidInputError):
    """The depth image does not have the size the intrinsics describe."""

    def __init__(self, depth_shape: tuple[int, ...], width_px: int, height_px: int) -> None:
        self.depth_shape = depth_shape
        self.width_px = width_px
        self.height_px = height_px
        super().__init__(
            f"depth image has shape {depth_shape} but the intrinsics describe "
            f"{height_px} rows x {width_px} columns; pass the intrinsics of the stream "
            "the frame came from"
        )


class CloudTooLargeError(PerceptionError):
    """More input points than `max_points`: downsample upstream or raise the limit."""

    def __init__(self, points: int, max_points: int) -> None:
        self.points = points
        self.max_points = max_points
        super().__init__(
            f"{points} valid input points exceed max_points={max_points}; "
            "downsample the cloud first or raise max_points in the detector parameters"
        )


class ParamsError(PerceptionError, ValueError):
    """Detector parameters are unknown or out of range; fix the configuration."""

    def __init__(self, message: str, *, unknown: Iterable[str] = (), allowed: Iterable[str] = ()):
        self.unknown = tuple(sorted(unknown))
        self.allowed = tuple(sorted(allowed))
        super().__init__(message)
