"""Errors of the simulated world: one root, `WorldError`."""

from __future__ import annotations


class WorldError(Exception):
    """Root of every error raised by `leafbot.services.world`."""


class UnknownCropError(WorldError, ValueError):
    def __init__(self, crop: object, known: tuple[str, ...]) -> None:
        self.crop = crop
        self.known = known
        super().__init__(f"unknown crop {crop!r}; choose one of {', '.join(known)}")


class InvalidSeedError(WorldError, ValueError):
    def __init__(self, seed: object) -> None:
        self.seed = seed
        super().__init__(f"seed must be a non-negative int, got {seed!r} ({type(seed).__name__})")


class InvalidParameterError(WorldError, ValueError):
    """A number, vector, pose or array given to the world is out of range or malformed."""

    def __init__(self, name: str, value: object, expected: str) -> None:
        self.name = name
        self.value = value
        self.expected = expected
        super().__init__(f"{name} = {value!r}: expected {expected}")


class InvalidIntrinsicsError(InvalidParameterError):
    pass


class UnknownLeafError(WorldError, KeyError):
    def __init__(self, leaf_ids: tuple[int, ...], n_leaves: int) -> None:
        self.leaf_ids = leaf_ids
        self.n_leaves = n_leaves
        super().__init__(
            f"unknown leaf id(s) {list(leaf_ids)}; this canopy has leaf ids 0..{n_leaves - 1}"
        )

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])
