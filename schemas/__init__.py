"""Message types, key expressions, the MessagePack codec and the generated JSON Schemas."""

from . import keys
from .codec import ENCODING, decode, decode_any, encode
from .errors import DecodeError, EncodeError, SchemaError
from .messages import *  # noqa: F403
from .messages import ALL_MESSAGES, AttemptRecord, LeafCandidate, LeafTruth, Message
from .types import IDENTITY_POSE, Header, Intrinsics, NDArray, Pose

__all__ = [
    *(t.__name__ for t in ALL_MESSAGES),
    "ALL_MESSAGES",
    "AttemptRecord",
    "LeafCandidate",
    "LeafTruth",
    "Message",
    "keys",
    "ENCODING",
    "IDENTITY_POSE",
    "DecodeError",
    "EncodeError",
    "Header",
    "Intrinsics",
    "NDArray",
    "Pose",
    "SchemaError",
    "decode",
    "decode_any",
    "encode",
]
