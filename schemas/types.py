"""Building blocks shared by every message: header, arrays, poses, intrinsics."""

from __future__ import annotations

from typing import Annotated

import msgspec
import numpy as np

from .errors import EncodeError

# dtypes an NDArray may carry; always little-endian on the wire.
ALLOWED_DTYPES = ("uint8", "uint16", "int16", "int32", "uint32", "float32", "float64", "bool")

UnitFloat = Annotated[float, msgspec.Meta(ge=-1.0, le=1.0)]


class Header(msgspec.Struct, frozen=True, forbid_unknown_fields=False):
    """Every message's header. `stamp_ns` is UNIX time in nanoseconds at the source."""

    stamp_ns: int
    seq: int
    frame_id: str
    source: str


class NDArray(msgspec.Struct, frozen=True):
    """A numpy array as raw little-endian bytes plus its dtype and shape."""

    dtype: str
    shape: list[int]
    data: bytes

    @classmethod
    def from_numpy(cls, array: np.ndarray) -> NDArray:
        name = array.dtype.name
        if name not in ALLOWED_DTYPES:
            raise EncodeError(f"array dtype {name!r} is not one of {ALLOWED_DTYPES}")
        le = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
        return cls(dtype=name, shape=list(array.shape), data=le.tobytes())

    def to_numpy(self) -> np.ndarray:
        """The array (read-only view on the message's bytes). Raises ValueError if inconsistent."""
        if self.dtype not in ALLOWED_DTYPES:
            raise ValueError(f"unsupported dtype {self.dtype!r}")
        dt = np.dtype(self.dtype).newbyteorder("<")
        count = int(np.prod(self.shape)) if self.shape else 1
        if any(s < 0 for s in self.shape) or count * dt.itemsize != len(self.data):
            raise ValueError(
                f"{len(self.data)} bytes do not hold a {self.dtype} array of shape {self.shape}"
            )
        return np.frombuffer(self.data, dtype=dt).reshape(self.shape)

    @classmethod
    def from_mask(cls, mask: np.ndarray) -> NDArray:
        """A 2-D boolean mask, eight pixels a byte along its rows (`np.packbits`)."""
        if mask.ndim != 2:
            raise EncodeError(f"a mask is 2-D, got shape {mask.shape}")
        return cls.from_numpy(np.packbits(mask.astype(bool), axis=1))

    def to_mask(self, shape: tuple[int, int]) -> np.ndarray:
        """The `shape` (rows, columns) boolean mask `from_mask` packed. Raises ValueError
        if it was packed from another shape."""
        packed = self.to_numpy()
        rows, cols = shape
        if self.dtype != "uint8" or packed.ndim != 2 or packed.shape != (rows, (cols + 7) // 8):
            raise ValueError(f"a packed mask of shape {packed.shape} is not a {shape} mask")
        return np.unpackbits(packed, axis=1, count=cols).astype(bool)


class Pose(msgspec.Struct, frozen=True):
    """Position [x, y, z] in metres and orientation as a unit quaternion [x, y, z, w]."""

    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    @classmethod
    def from_arrays(cls, position: np.ndarray, quat_xyzw: np.ndarray) -> Pose:
        p = [float(v) for v in np.asarray(position).reshape(3)]
        q = [float(v) for v in np.asarray(quat_xyzw).reshape(4)]
        return cls(position=(p[0], p[1], p[2]), orientation=(q[0], q[1], q[2], q[3]))

    def position_array(self) -> np.ndarray:
        return np.asarray(self.position, dtype=float)

    def quat_array(self) -> np.ndarray:
        return np.asarray(self.orientation, dtype=float)


IDENTITY_POSE = Pose(position=(0.0, 0.0, 0.0))


class Intrinsics(msgspec.Struct, frozen=True):
    """Pinhole intrinsics of a depth image, in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def as_tuple(self) -> tuple[float, float, float, float, int, int]:
        return (self.fx, self.fy, self.cx, self.cy, self.width, self.height)
