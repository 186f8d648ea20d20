"""The cutter's serial protocol: COBS framing, CRC-16, typed frames (pure, no I/O).

Byte for byte the same as ``firmware/cutter/cutter_core.h``. One frame on the wire::

    COBS(payload) 0x00
    payload = version u8 | type u8 | seq u16 LE | body ... | crc u16 LE

``crc`` is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0) over
everything before it. Host commands have empty bodies. Device bodies (little-endian):

- READY:  fw_major u8, fw_minor u8, protocol u8, reset_cause u8, open_us u16,
  closed_us u16, heartbeat_timeout_ms u16
- ACK:    ref_seq u16, flags u8, state u8
- NACK:   ref_seq u16, error u8, flags u8, state u8
- STATUS: state u8, switch_armed u8, estop_pressed u8, fault u8, disarm_reason u8,
  gate_us u16, target_us u16, cut_count u32, fw_version u16, last_seq u16,
  heartbeat_age_ms u16, rx_errors u16, uptime_ms u32

Flag bit 0 of ACK/NACK (``duplicate``): the seq had been seen before, nothing was executed
again and the stored reply is repeated. A NACK for a frame whose seq cannot be trusted
(BAD_COBS, BAD_CRC, BAD_LENGTH of the frame itself) carries ``ref_seq`` = ``NO_SEQ``.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass
from enum import IntEnum

PROTOCOL_VERSION = 1
DELIMITER = b"\x00"
HEADER_LEN = 4
CRC_LEN = 2
MAX_PAYLOAD = 64
MAX_ENCODED = MAX_PAYLOAD + MAX_PAYLOAD // 254 + 1
NO_SEQ = 0xFFFF
SEQ_MODULO = 1 << 16
FLAG_DUPLICATE = 0x01

_HEADER = struct.Struct("<BBH")
_CRC = struct.Struct("<H")
_READY = struct.Struct("<BBBBHHH")
_ACK = struct.Struct("<HBB")
_NACK = struct.Struct("<HBBB")
_STATUS = struct.Struct("<BBBBBHHIHHHHI")


class MsgType(IntEnum):
    """Message type byte. 0x01-0x08 host to device, 0x80-0x83 device to host."""

    HELLO = 0x01
    HEARTBEAT = 0x02
    ARM = 0x03
    DISARM = 0x04
    OPEN = 0x05
    CUT = 0x06
    CLEAR_FAULT = 0x07
    GET_STATUS = 0x08
    READY = 0x80
    ACK = 0x81
    NACK = 0x82
    STATUS = 0x83


HOST_TYPES = frozenset(t for t in MsgType if t < 0x80)
DEVICE_TYPES = frozenset(t for t in MsgType if t >= 0x80)


class ErrorCode(IntEnum):
    """Why the device refused a frame (the NACK ``error`` byte)."""

    NONE = 0
    BAD_COBS = 1
    BAD_CRC = 2
    BAD_LENGTH = 3
    BAD_VERSION = 4
    UNKNOWN_TYPE = 5
    NO_SESSION = 6
    NOT_ARMED = 7
    SWITCH_SAFE = 8
    NO_HEARTBEAT = 9
    FAULTED = 10
    BUSY = 11
    STALE = 12
    ESTOP_ACTIVE = 13
    GATES_NOT_OPEN = 14


class State(IntEnum):
    SAFE = 0
    ARMED = 1
    CUTTING = 2
    FAULT = 3


class FaultCode(IntEnum):
    NONE = 0
    ESTOP = 1


class DisarmReason(IntEnum):
    """Why the device last left ARMED/CUTTING (NONE while armed)."""

    NONE = 0
    POWER_UP = 1
    HOST = 2
    SWITCH = 3
    ESTOP = 4
    HEARTBEAT = 5
    NEW_SESSION = 6
    LINK_LOST = 7
    FAULT_CLEARED = 8


# --- errors ---------------------------------------------------------------------------


class CutterProtocolError(Exception):
    """Root of every error of the cutter package (protocol and link)."""


class FrameDecodeError(CutterProtocolError):
    """A received frame could not be turned into a message; ``frame`` holds its bytes."""

    def __init__(self, message: str, frame: bytes) -> None:
        super().__init__(f"{message} (frame {frame[:16].hex()}{'...' if len(frame) > 16 else ''})")
        self.frame = frame


class CobsError(FrameDecodeError):
    """The bytes between two delimiters are not valid COBS."""


class FrameLengthError(FrameDecodeError):
    """The frame or its body has the wrong length for its type."""


class CrcError(FrameDecodeError):
    """The CRC does not match: the frame was corrupted on the wire."""

    def __init__(self, frame: bytes, expected: int, received: int) -> None:
        super().__init__(
            f"CRC mismatch: computed 0x{expected:04x}, frame has 0x{received:04x}", frame
        )
        self.expected = expected
        self.received = received


class FieldValueError(FrameDecodeError):
    """A field holds a value outside its enumeration."""


class VersionError(FrameDecodeError):
    """The peer speaks another protocol version: update the firmware or the driver."""

    def __init__(self, frame: bytes, version: int) -> None:
        super().__init__(f"protocol version {version}, this side speaks {PROTOCOL_VERSION}", frame)
        self.version = version


class UnknownTypeError(FrameDecodeError):
    """The type byte is not a known message type."""

    def __init__(self, frame: bytes, msg_type: int) -> None:
        super().__init__(f"unknown message type 0x{msg_type:02x}", frame)
        self.msg_type = msg_type


# --- messages -------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Command:
    """A host-to-device frame (all of them have empty bodies)."""

    msg_type: MsgType
    seq: int


@dataclass(frozen=True, slots=True)
class Ready:
    seq: int
    fw_version: tuple[int, int]
    protocol: int
    reset_cause: int
    open_us: int
    closed_us: int
    heartbeat_timeout_ms: int


@dataclass(frozen=True, slots=True)
class Ack:
    seq: int
    ref_seq: int
    duplicate: bool
    state: State


@dataclass(frozen=True, slots=True)
class Nack:
    seq: int
    ref_seq: int
    error: ErrorCode
    duplicate: bool
    state: State


@dataclass(frozen=True, slots=True)
class Status:
    seq: int
    state: State
    switch_armed: bool
    estop_pressed: bool
    fault: FaultCode
    disarm_reason: DisarmReason
    gate_us: int
    target_us: int
    cut_count: int
    fw_version: tuple[int, int]
    last_seq: int
    heartbeat_age_ms: int
    rx_errors: int
    uptime_ms: int


DeviceMessage = Ready | Ack | Nack | Status
Message = Command | DeviceMessage


# --- COBS and CRC ---------------------------------------------------------------------


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (``crc16(b"123456789") == 0x29B1``)."""
    return binascii.crc_hqx(data, 0xFFFF)


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data``; the result holds no 0x00 (the delimiter is not appended).

    Canonical form: input ending on a full 254-byte block gets no trailing empty block.
    """
    out = bytearray()
    block = bytearray()
    full = False
    for byte in data:
        full = False
        if byte == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(byte)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
                full = True
    if not full:
        out.append(len(block) + 1)
        out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Invert :func:`cobs_encode`; raises :class:`CobsError` on anything malformed."""
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise CobsError(f"zero byte at offset {i} inside a COBS frame", bytes(data))
        end = i + code
        if end > n:
            raise CobsError(f"COBS block at offset {i} runs past the frame end", bytes(data))
        block = data[i + 1 : end]
        if 0 in block:
            raise CobsError(f"zero byte inside the COBS block at offset {i}", bytes(data))
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


# --- build and parse ------------------------------------------------------------------


def build_payload(
    msg_type: int, seq: int, body: bytes = b"", version: int = PROTOCOL_VERSION
) -> bytes:
    """Header + body + CRC (not yet COBS-encoded)."""
    if not 0 <= seq < SEQ_MODULO:
        raise ValueError(f"seq {seq} outside 0..65535")
    head = _HEADER.pack(version, msg_type, seq) + body
    if len(head) + CRC_LEN > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(head) + CRC_LEN} bytes exceeds {MAX_PAYLOAD}")
    return head + _CRC.pack(crc16(head))


def frame(payload: bytes) -> bytes:
    """COBS-encode a payload and append the delimiter: the bytes to write."""
    return cobs_encode(payload) + DELIMITER


def encode_command(msg_type: MsgType, seq: int) -> bytes:
    """The wire bytes of a host command."""
    if msg_type not in HOST_TYPES:
        raise ValueError(f"{msg_type!r} is not a host-to-device message")
    return frame(build_payload(msg_type, seq))


def encode_message(message: Message) -> bytes:
    """The wire bytes of any message (device messages too: for tests and emulators)."""
    if isinstance(message, Command):
        return encode_command(message.msg_type, message.seq)
    if isinstance(message, Ready):
        body = _READY.pack(
            *message.fw_version,
            message.protocol,
            message.reset_cause,
            message.open_us,
            message.closed_us,
            message.heartbeat_timeout_ms,
        )
        return frame(build_payload(MsgType.READY, message.seq, body))
    if isinstance(message, Ack):
        body = _ACK.pack(message.ref_seq, FLAG_DUPLICATE if message.duplicate else 0, message.state)
        return frame(build_payload(MsgType.ACK, message.seq, body))
    if isinstance(message, Nack):
        flags = FLAG_DUPLICATE if message.duplicate else 0
        body = _NACK.pack(message.ref_seq, message.error, flags, message.state)
        return frame(build_payload(MsgType.NACK, message.seq, body))
    m = message
    body = _STATUS.pack(
        m.state,
        m.switch_armed,
        m.estop_pressed,
        m.fault,
        m.disarm_reason,
        m.gate_us,
        m.target_us,
        m.cut_count,
        (m.fw_version[0] << 8) | m.fw_version[1],
        m.last_seq,
        m.heartbeat_age_ms,
        m.rx_errors,
        m.uptime_ms,
    )
    return frame(build_payload(MsgType.STATUS, m.seq, body))


def _enum(cls: type[IntEnum], value: int, what: str, raw: bytes) -> IntEnum:
    try:
        return cls(value)
    except ValueError:
        raise FieldValueError(f"{what} value {value} is not a known {cls.__name__}", raw) from None


def _body(struct_: struct.Struct, body: bytes, name: str, raw: bytes) -> tuple[int, ...]:
    if len(body) != struct_.size:
        raise FrameLengthError(f"{name} body is {len(body)} bytes, expected {struct_.size}", raw)
    return struct_.unpack(body)


def parse_payload(payload: bytes) -> Message:
    """Check the CRC, version and length of a decoded payload and build its message."""
    if not HEADER_LEN + CRC_LEN <= len(payload) <= MAX_PAYLOAD:
        raise FrameLengthError(
            f"payload is {len(payload)} bytes, expected {HEADER_LEN + CRC_LEN}..{MAX_PAYLOAD}",
            payload,
        )
    (received,) = _CRC.unpack_from(payload, len(payload) - CRC_LEN)
    expected = crc16(payload[:-CRC_LEN])
    if expected != received:
        raise CrcError(payload, expected, received)
    version, type_byte, seq = _HEADER.unpack_from(payload)
    if version != PROTOCOL_VERSION:
        raise VersionError(payload, version)
    try:
        msg_type = MsgType(type_byte)
    except ValueError:
        raise UnknownTypeError(payload, type_byte) from None
    body = payload[HEADER_LEN:-CRC_LEN]
    if msg_type in HOST_TYPES:
        if body:
            raise FrameLengthError(
                f"{msg_type.name} has a {len(body)}-byte body, expected none", payload
            )
        return Command(msg_type, seq)
    if msg_type is MsgType.READY:
        major, minor, proto, cause, open_us, closed_us, hb_ms = _body(
            _READY, body, "READY", payload
        )
        return Ready(seq, (major, minor), proto, cause, open_us, closed_us, hb_ms)
    if msg_type is MsgType.ACK:
        ref, flags, state = _body(_ACK, body, "ACK", payload)
        return Ack(seq, ref, bool(flags & FLAG_DUPLICATE), _enum(State, state, "state", payload))
    if msg_type is MsgType.NACK:
        ref, error, flags, state = _body(_NACK, body, "NACK", payload)
        return Nack(
            seq,
            ref,
            _enum(ErrorCode, error, "error", payload),
            bool(flags & FLAG_DUPLICATE),
            _enum(State, state, "state", payload),
        )
    f = _body(_STATUS, body, "STATUS", payload)
    return Status(
        seq=seq,
        state=_enum(State, f[0], "state", payload),
        switch_armed=bool(f[1]),
        estop_pressed=bool(f[2]),
        fault=_enum(FaultCode, f[3], "fault", payload),
        disarm_reason=_enum(DisarmReason, f[4], "disarm reason", payload),
        gate_us=f[5],
        target_us=f[6],
        cut_count=f[7],
        fw_version=(f[8] >> 8, f[8] & 0xFF),
        last_seq=f[9],
        heartbeat_age_ms=f[10],
        rx_errors=f[11],
        uptime_ms=f[12],
    )


def decode_frame(encoded: bytes) -> Message:
    """Decode the bytes between two delimiters (without them) into a message."""
    if len(encoded) > MAX_ENCODED:
        raise FrameLengthError(f"frame is {len(encoded)} bytes, longer than {MAX_ENCODED}", encoded)
    return parse_payload(cobs_decode(encoded))


def seq_newer(seq: int, than: int) -> bool:
    """Whether ``seq`` is after ``than`` in the wrapping 16-bit sequence space."""
    return 0 < (seq - than) % SEQ_MODULO < SEQ_MODULO // 2


class FrameSplitter:
    """Cuts a byte stream into frames at 0x00; resynchronises after garbage.

    Runs longer than :data:`MAX_ENCODED` are dropped up to the next delimiter (counted in
    ``dropped_bytes``) and empty frames are skipped; what is between two delimiters is
    returned whole for :func:`decode_frame` to judge. A text banner sent between two 0x00 bytes thus
    comes out as one chunk that fails to decode and is skipped.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._overflow = False
        self.dropped_bytes = 0

    def feed(self, data: bytes) -> list[bytes]:
        frames: list[bytes] = []
        start = 0
        while True:
            end = data.find(0, start)
            if end < 0:
                self._append(data[start:])
                return frames
            self._append(data[start:end])
            if self._overflow:
                self._overflow = False
            elif self._buf:
                frames.append(bytes(self._buf))
            self._buf.clear()
            start = end + 1

    def _append(self, chunk: bytes) -> None:
        if self._overflow:
            self.dropped_bytes += len(chunk)
            return
        self._buf += chunk
        if len(self._buf) > MAX_ENCODED:
            self.dropped_bytes += len(self._buf)
            self._buf.clear()
            self._overflow = True
