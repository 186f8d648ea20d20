"""The cutter protocol: COBS, CRC, frames (golden vectors and properties), and the link's
frame handling on ``loop://``."""

from __future__ import annotations

import contextlib
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from leafbot.services.cutter import protocol as p
from leafbot.services.cutter.driver import (
    CutterLink,
    CutterLinkError,
    PortNotFoundError,
    UnsafeBaudrateError,
    find_port,
)

# --- golden vectors -------------------------------------------------------------------

COBS_VECTORS = [  # from the COBS paper / Wikipedia's table
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x00\x11\x00", b"\x01\x02\x11\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
    (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
    (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
    (bytes(range(2, 256)) + b"\x00", b"\xff" + bytes(range(2, 256)) + b"\x01\x01"),
    (bytes(range(3, 256)) + b"\x00\x01", b"\xfe" + bytes(range(3, 256)) + b"\x02\x01"),
]


@pytest.mark.parametrize(("raw", "encoded"), COBS_VECTORS)
def test_cobs_golden_vectors(raw: bytes, encoded: bytes) -> None:
    assert p.cobs_encode(raw) == encoded
    assert p.cobs_decode(encoded) == raw


def test_crc16_ccitt_false_check_value() -> None:
    assert p.crc16(b"123456789") == 0x29B1
    assert p.crc16(b"") == 0xFFFF


def test_hello_frame_golden_bytes() -> None:
    # version 1, HELLO, seq 0x0102 (LE 02 01), CRC-16/CCITT-FALSE 0xb307 (LE 07 b3).
    assert p.build_payload(p.MsgType.HELLO, 0x0102) == bytes.fromhex("0101020107b3")
    wire = p.encode_command(p.MsgType.HELLO, 0x0102)
    assert wire == bytes.fromhex("070101020107b300")
    assert p.decode_frame(wire[:-1]) == p.Command(p.MsgType.HELLO, 0x0102)


def test_status_layout_is_25_bytes_little_endian() -> None:
    status = _status(cut_count=0x01020304, gate_us=1500)
    payload = p.cobs_decode(p.encode_message(status)[:-1])
    body = payload[p.HEADER_LEN : -p.CRC_LEN]
    assert len(body) == 25
    assert body[5:7] == (1500).to_bytes(2, "little")
    assert body[9:13] == bytes([4, 3, 2, 1])


# --- round trips ----------------------------------------------------------------------

seqs = st.integers(0, 0xFFFF)
u16 = st.integers(0, 0xFFFF)


def _status(**overrides: object) -> p.Status:
    fields: dict[str, object] = {
        "seq": 7,
        "state": p.State.ARMED,
        "switch_armed": True,
        "estop_pressed": False,
        "fault": p.FaultCode.NONE,
        "disarm_reason": p.DisarmReason.NONE,
        "gate_us": 1000,
        "target_us": 1000,
        "cut_count": 3,
        "fw_version": (1, 0),
        "last_seq": 99,
        "heartbeat_age_ms": 12,
        "rx_errors": 0,
        "uptime_ms": 123456,
    }
    fields.update(overrides)
    return p.Status(**fields)  # type: ignore[arg-type]


messages = st.one_of(
    st.builds(p.Command, st.sampled_from(sorted(p.HOST_TYPES)), seqs),
    st.builds(
        p.Ready,
        seqs,
        st.tuples(st.integers(0, 255), st.integers(0, 255)),
        st.integers(0, 255),
        st.integers(0, 255),
        u16,
        u16,
        u16,
    ),
    st.builds(p.Ack, seqs, seqs, st.booleans(), st.sampled_from(p.State)),
    st.builds(
        p.Nack, seqs, seqs, st.sampled_from(p.ErrorCode), st.booleans(), st.sampled_from(p.State)
    ),
    st.builds(
        p.Status,
        seq=seqs,
        state=st.sampled_from(p.State),
        switch_armed=st.booleans(),
        estop_pressed=st.booleans(),
        fault=st.sampled_from(p.FaultCode),
        disarm_reason=st.sampled_from(p.DisarmReason),
        gate_us=u16,
        target_us=u16,
        cut_count=st.integers(0, 2**32 - 1),
        fw_version=st.tuples(st.integers(0, 255), st.integers(0, 255)),
        last_seq=seqs,
        heartbeat_age_ms=u16,
        rx_errors=u16,
        uptime_ms=st.integers(0, 2**32 - 1),
    ),
)


@given(st.binary(max_size=1000))
def test_cobs_round_trip_and_no_zero(data: bytes) -> None:
    encoded = p.cobs_encode(data)
    assert 0 not in encoded
    assert len(encoded) <= len(data) + len(data) // 254 + 1
    assert p.cobs_decode(encoded) == data


@given(messages)
def test_message_round_trip(message: p.Message) -> None:
    wire = p.encode_message(message)
    assert wire.endswith(p.DELIMITER) and 0 not in wire[:-1]
    assert p.decode_frame(wire[:-1]) == message


# --- rejection ------------------------------------------------------------------------


@given(st.binary(max_size=200))
def test_random_bytes_raise_only_frame_decode_errors(data: bytes) -> None:
    try:
        message = p.decode_frame(data)
    except p.FrameDecodeError as exc:
        assert isinstance(exc, p.CutterProtocolError)
        assert str(exc)  # names the problem
    else:
        assert isinstance(message, p.Command | p.Ready | p.Ack | p.Nack | p.Status)


@given(st.binary(max_size=200))
def test_random_payloads_raise_only_frame_decode_errors(data: bytes) -> None:
    with contextlib.suppress(p.FrameDecodeError):
        p.parse_payload(data)


@given(messages, st.data())
def test_bit_flips_in_a_payload_are_always_rejected(
    message: p.Message, data: st.DataObject
) -> None:
    payload = bytearray(p.cobs_decode(p.encode_message(message)[:-1]))
    bits = data.draw(st.sets(st.integers(0, len(payload) * 8 - 1), min_size=1, max_size=3))
    for bit in bits:
        payload[bit // 8] ^= 1 << (bit % 8)
    # CRC-16/CCITT has Hamming distance 4 at these lengths: 1-3 flipped bits never pass.
    with pytest.raises(p.CrcError):
        p.parse_payload(bytes(payload))


@given(messages, st.data())
def test_corrupted_wire_bytes_never_decode_to_the_same_frame_silently(
    message: p.Message, data: st.DataObject
) -> None:
    wire = bytearray(p.encode_message(message)[:-1])
    i = data.draw(st.integers(0, len(wire) - 1))
    wire[i] = data.draw(st.integers(0, 255).filter(lambda b, old=wire[i]: b != old))
    splitter = p.FrameSplitter()
    for chunk in splitter.feed(bytes(wire) + p.DELIMITER):
        try:
            decoded = p.decode_frame(chunk)
        except p.FrameDecodeError:
            continue
        pytest.fail(f"a corrupted frame decoded as {decoded}")


def test_wrong_version_type_and_length_are_named() -> None:
    with pytest.raises(p.VersionError, match="version 2"):
        p.parse_payload(p.build_payload(p.MsgType.ARM, 1, version=2))
    with pytest.raises(p.UnknownTypeError, match="0x42"):
        p.parse_payload(p.build_payload(0x42, 1))
    with pytest.raises(p.FrameLengthError, match="ARM has a 1-byte body"):
        p.parse_payload(p.build_payload(p.MsgType.ARM, 1, b"\x01"))
    with pytest.raises(p.FrameLengthError, match="STATUS body"):
        p.parse_payload(p.build_payload(p.MsgType.STATUS, 1, b"\x00" * 3))
    with pytest.raises(p.FieldValueError, match="state value 9"):
        p.parse_payload(p.build_payload(p.MsgType.ACK, 1, b"\x01\x00\x00\x09"))
    with pytest.raises(p.CobsError):
        p.cobs_decode(b"\x05\x11")
    with pytest.raises(ValueError, match="not a host-to-device"):
        p.encode_command(p.MsgType.ACK, 1)


# --- splitter -------------------------------------------------------------------------


@given(st.lists(messages, min_size=1, max_size=6), st.binary(max_size=100), st.data())
def test_splitter_resynchronises_after_garbage_at_any_chunking(
    msgs: list[p.Message], garbage: bytes, data: st.DataObject
) -> None:
    stream = garbage + p.DELIMITER + b"".join(p.encode_message(m) for m in msgs)
    cuts = sorted(data.draw(st.sets(st.integers(0, len(stream)), max_size=10)))
    splitter = p.FrameSplitter()
    decoded: list[p.Message] = []
    start = 0
    for end in [*cuts, len(stream)]:
        for chunk in splitter.feed(stream[start:end]):
            with contextlib.suppress(p.FrameDecodeError):
                decoded.append(p.decode_frame(chunk))
        start = end
    assert decoded[-len(msgs) :] == msgs


def test_splitter_drops_overlong_runs_and_skips_a_text_banner() -> None:
    hello = p.encode_command(p.MsgType.HELLO, 5)
    stream = b"\x01" * 500 + p.DELIMITER + b"\x00leafbot-cutter ready\r\n\x00" + hello
    splitter = p.FrameSplitter()
    chunks = splitter.feed(stream)
    assert splitter.dropped_bytes >= 500
    assert chunks[-1] == hello[:-1]
    assert b"leafbot-cutter ready\r\n" in chunks


@pytest.mark.parametrize(
    ("seq", "than", "newer"),
    [(1, 0, True), (0, 1, False), (0, 0xFFFF, True), (0x8000, 0, False), (0x7FFF, 0, True)],
)
def test_seq_newer_wraps(seq: int, than: int, newer: bool) -> None:
    assert p.seq_newer(seq, than) is newer


# --- the link on loop:// --------------------------------------------------------------


def test_link_refuses_1200_baud_and_unknown_usb_ids() -> None:
    with pytest.raises(UnsafeBaudrateError, match="1200"):
        CutterLink("/dev/ttyACM0", baudrate=1200)
    with pytest.raises(PortNotFoundError):
        find_port("dead:beef")
    with pytest.raises(CutterLinkError, match="VVVV:PPPP"):
        CutterLink(usb_id="2341")
    with pytest.raises(CutterLinkError, match="exactly one"):
        CutterLink()


def test_link_parses_frames_after_garbage_on_loop_url() -> None:
    with CutterLink("loop://", handshake=False) as link:
        status = _status(cut_count=41)
        link.write_raw(b"\x13\x37garbage\x00\x00leafbot-cutter ready\r\n\x00")
        link.write_raw(p.encode_message(status)[:5])  # split across writes
        time.sleep(0.05)
        link.write_raw(p.encode_message(status)[5:])
        assert link.wait_status(lambda s: s.cut_count == 41, 1.0) == status
        assert link.stats.frames_bad >= 2


@settings(max_examples=25, deadline=None)
@given(st.binary(min_size=1, max_size=300))
def test_link_reader_survives_random_bytes(garbage: bytes) -> None:
    with CutterLink("loop://", handshake=False, heartbeat_period_s=1.0) as link:
        link.write_raw(garbage + p.DELIMITER + p.encode_message(_status(seq=1)))
        assert link.wait_status(lambda s: s.seq == 1, 1.0).cut_count == 3


def test_a_session_whose_status_stops_is_dropped_not_taken_for_the_board() -> None:
    """Garbage on the line after good STATUS messages (a board gone wrong): the last STATUS
    does not stand for it; the session is dropped (and started again), with the reason."""
    with CutterLink("loop://", handshake=False, status_stale_s=0.3) as link:
        link.write_raw(p.encode_message(_status(seq=1)))
        assert link.wait_status(lambda s: s.seq == 1, 1.0).cut_count == 3
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and link.stats.disconnects == 0:
            link.write_raw(b"\x13\x37 garbage \x00")
            time.sleep(0.05)
        assert link.stats.disconnects == 1
        assert link.stats.last_error.startswith("no valid STATUS for 0.")
        assert "bad frames so far" in link.stats.last_error and link.status is None


def test_a_cut_without_an_answer_is_not_called_refused() -> None:
    """The board may have got the CUT and cut: the reason says the outcome is unknown."""
    from types import SimpleNamespace

    from leafbot.services.cutter.driver import CommandTimeoutError
    from leafbot.services.cutter.driver_backend import SerialBackend

    def no_answer() -> None:
        raise CommandTimeoutError(p.MsgType.CUT, 7, 0.75)

    link = SimpleNamespace(arm=no_answer, disarm=no_answer, open_gates=no_answer, cut=no_answer,
                           clear_fault=no_answer)  # fmt: skip
    backend = SerialBackend(link)  # type: ignore[arg-type]
    ok, why = backend.command("cut")
    assert not ok and why.startswith("link: no answer to the cut, outcome unknown")
    ok, why = backend.command("arm")
    assert not ok and why == "link: CUT (seq 7) got no reply in 0.750 s"
    # ... nor a cut whose link went down after it went out (a stale session dropped)
    from leafbot.services.cutter.driver import LinkLostAfterSendError

    def lost() -> None:
        raise LinkLostAfterSendError("CUT: link lost while waiting")

    link.cut = lost
    ok, why = backend.command("cut")
    assert not ok and "outcome unknown (CUT: link lost while waiting)" in why
