"""The cutter firmware's real C++ core (host build) behind a pseudo-terminal, driven by the
Python driver: it cuts exactly when asked, never otherwise."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from leafbot.services.cutter import protocol as p
from leafbot.services.cutter.driver import CutterLink, LinkDownError
from leafbot.services.cutter.firmware_host import FirmwareHost, build_host

pytestmark = pytest.mark.integration

OPEN_US = 1000
CLOSED_US = 2000


@pytest.fixture(scope="module")
def host_binary() -> Path:
    if shutil.which("g++") is None:
        pytest.skip("g++ is not installed: cannot build the cutter host firmware")
    return build_host()


@pytest.fixture
def fw(host_binary: Path, tmp_path: Path) -> Iterator[FirmwareHost]:
    with FirmwareHost(tmp_path / "cutter", switch="armed", binary=host_binary) as host:
        yield host


@pytest.fixture
def link(fw: FirmwareHost) -> Iterator[CutterLink]:
    with CutterLink(str(fw.link_path)) as cutter:
        wait_gates_open(cutter)
        yield cutter


def wait_gates_open(link: CutterLink, timeout_s: float = 1.0) -> p.Status:
    return link.wait_status(lambda s: s.gate_us == OPEN_US and s.target_us == OPEN_US, timeout_s)


def armed(link: CutterLink) -> p.Status:
    reply = link.arm()
    assert isinstance(reply, p.Ack), reply
    return link.wait_status(lambda s: s.state is p.State.ARMED, 0.5)


def test_arm_needs_the_switch_and_a_live_heartbeat(fw: FirmwareHost, link: CutterLink) -> None:
    assert link.get_status().state is p.State.SAFE  # every connection starts SAFE
    fw.set_switch("safe")
    reply = link.arm()
    assert isinstance(reply, p.Nack) and reply.error is p.ErrorCode.SWITCH_SAFE
    fw.set_switch("armed")
    link.heartbeat_enabled = False
    # (the firmware's own count of the heartbeat's age, not a sleep: 300 ms is its limit)
    link.wait_status(lambda s: s.heartbeat_age_ms > 300, 2.0)
    reply = link.arm()
    assert isinstance(reply, p.Nack) and reply.error is p.ErrorCode.NO_HEARTBEAT
    link.heartbeat_enabled = True
    link.wait_status(lambda s: s.heartbeat_age_ms < 300, 2.0)
    assert armed(link).disarm_reason is p.DisarmReason.NONE
    assert fw.status().state == "ARMED"


def test_cut_while_safe_is_refused_and_counts_nothing(fw: FirmwareHost, link: CutterLink) -> None:
    before = link.get_status().cut_count
    reply = link.cut()
    assert isinstance(reply, p.Nack) and reply.error is p.ErrorCode.NOT_ARMED
    time.sleep(0.45)  # longer than a whole cut
    status = link.get_status()
    assert status.cut_count == before and status.target_us == OPEN_US
    assert fw.status().cuts == before
    assert not any("CUTTING" in line for line in fw.events())


def test_cut_closes_the_gates_once_then_needs_open(link: CutterLink) -> None:
    armed(link)
    before = link.status.cut_count if link.status else 0
    assert isinstance(link.cut(), p.Ack)
    done = link.wait_status(lambda s: s.cut_count == before + 1, 1.0)
    assert done.gate_us == CLOSED_US and done.state is p.State.ARMED
    reply = link.cut()
    assert isinstance(reply, p.Nack) and reply.error is p.ErrorCode.GATES_NOT_OPEN
    assert isinstance(link.open_gates(), p.Ack)
    wait_gates_open(link)
    assert link.get_status().cut_count == before + 1


def test_heartbeat_loss_disarms_within_500_ms(link: CutterLink) -> None:
    armed(link)
    link.heartbeat_enabled = False
    t0 = time.monotonic()
    status = link.wait_status(lambda s: s.state is p.State.SAFE, 0.5)
    assert time.monotonic() - t0 < 0.5
    assert status.disarm_reason is p.DisarmReason.HEARTBEAT and status.target_us == OPEN_US
    link.heartbeat_enabled = True
    time.sleep(0.15)
    assert link.get_status().state is p.State.SAFE  # latched: heartbeats alone do not re-arm


def test_switch_to_safe_during_a_cut_opens_the_gates(fw: FirmwareHost, link: CutterLink) -> None:
    before = armed(link).cut_count
    assert isinstance(link.cut(), p.Ack)
    link.wait_status(lambda s: s.state is p.State.CUTTING and s.gate_us > OPEN_US + 100, 0.5)
    fw.set_switch("safe")
    status = link.wait_status(lambda s: s.state is p.State.SAFE, 0.2)
    assert status.disarm_reason is p.DisarmReason.SWITCH and status.target_us == OPEN_US
    assert status.gate_us < CLOSED_US
    wait_gates_open(link)
    assert link.get_status().cut_count == before
    fw.set_switch("armed")
    assert link.get_status().state is p.State.SAFE  # switch back does not re-arm


def test_estop_faults_and_latches_until_cleared(fw: FirmwareHost, link: CutterLink) -> None:
    armed(link)
    fw.estop(True)
    status = link.wait_status(lambda s: s.state is p.State.FAULT, 0.2)
    assert status.fault is p.FaultCode.ESTOP and status.target_us == OPEN_US
    for reply, error in [
        (link.arm(), p.ErrorCode.FAULTED),
        (link.cut(), p.ErrorCode.FAULTED),
        (link.clear_fault(), p.ErrorCode.ESTOP_ACTIVE),
    ]:
        assert isinstance(reply, p.Nack) and reply.error is error
    fw.estop(False)
    assert link.get_status().state is p.State.FAULT  # released is not cleared
    assert isinstance(link.clear_fault(), p.Ack)
    assert link.get_status().state is p.State.SAFE
    armed(link)


def test_duplicate_seq_is_not_executed_twice(link: CutterLink) -> None:
    before = armed(link).cut_count
    seq = link.reserve_seq()
    frame = p.encode_command(p.MsgType.CUT, seq)
    link.write_raw(frame)
    link.write_raw(frame)
    first, second = link.wait_reply(seq, 0.5, count=2)[:2]
    assert isinstance(first, p.Ack) and not first.duplicate
    assert isinstance(second, p.Ack) and second.duplicate
    link.wait_status(lambda s: s.cut_count == before + 1, 1.0)
    link.write_raw(frame)  # replayed after the cut finished
    assert link.wait_reply(seq, 0.5, count=3)[2].duplicate
    time.sleep(0.1)
    assert link.get_status().cut_count == before + 1


def test_frame_errors_are_nacked_with_their_code(link: CutterLink) -> None:
    seq = link.reserve_seq()
    link.write_raw(p.frame(p.build_payload(p.MsgType.ARM, seq, version=9)))
    assert link.wait_reply(seq, 0.5)[0].error is p.ErrorCode.BAD_VERSION  # type: ignore[union-attr]
    seq = link.reserve_seq()
    link.write_raw(p.frame(p.build_payload(0x42, seq)))
    assert link.wait_reply(seq, 0.5)[0].error is p.ErrorCode.UNKNOWN_TYPE  # type: ignore[union-attr]
    bad = bytearray(p.build_payload(p.MsgType.ARM, link.reserve_seq()))
    bad[-1] ^= 0xFF
    link.write_raw(p.frame(bytes(bad)))
    nacks = link.wait_reply(p.NO_SEQ, 0.5)
    assert any(isinstance(n, p.Nack) and n.error is p.ErrorCode.BAD_CRC for n in nacks)
    assert link.get_status().state is p.State.SAFE


def _flip_bits(payload: bytes, bits: list[int]) -> bytes:
    out = bytearray(payload)
    for bit in bits:
        out[(bit // 8) % len(out)] ^= 1 << (bit % 8)
    return bytes(out)


def _corrupt_last_byte(wire: bytes) -> bytes:
    """The frame with its last byte before the delimiter changed (never to 0x00)."""
    last = wire[-2]
    return wire[:-2] + bytes([last ^ 0x55 or 0x01]) + wire[-1:]


def test_the_wire_corruption_always_changes_the_frame() -> None:
    for last in range(1, 256):
        wire = bytes([0x03, 0x11, last, 0x00])
        bad = _corrupt_last_byte(wire)
        assert bad != wire and bad[-1] == 0 and 0 not in bad[:-1]


def test_garbage_corrupted_replayed_and_reordered_frames_never_cut(
    fw: FirmwareHost, link: CutterLink
) -> None:
    armed(link)
    # One real cut, so there is a CUT frame to replay; then gates open again, still ARMED.
    assert isinstance(link.cut(), p.Ack)
    count = link.wait_status(lambda s: s.cut_count >= 1 and s.state is p.State.ARMED, 1.0).cut_count
    link.open_gates()
    wait_gates_open(link)
    history_top = link.get_status().last_seq  # the device has accepted this seq and older
    events_before = len(fw.events())
    kinds = [p.MsgType.CUT, p.MsgType.ARM, p.MsgType.HELLO, p.MsgType.OPEN, p.MsgType.HEARTBEAT]

    garbage = st.binary(min_size=1, max_size=120)
    # (The wire corruption changes the frame's last byte, which is a CRC byte: it used to be
    # set to 0x55, which left the frame intact, and a valid CUT, whenever it already was one,
    # about 1 run in 5.)
    corrupted = st.builds(
        lambda t, bits, wire_flip: (
            p.frame(_flip_bits(p.build_payload(t, link.reserve_seq()), bits))
            if not wire_flip
            else _corrupt_last_byte(p.frame(p.build_payload(t, link.reserve_seq())))
        ),
        st.sampled_from([p.MsgType.CUT, p.MsgType.ARM]),
        st.lists(st.integers(0, 8 * 6 - 1), min_size=1, max_size=3, unique=True),
        st.booleans(),
    )
    # Replayed / reordered: valid frames whose seq the device has already passed.
    replayed = st.builds(
        lambda t, back: p.encode_command(t, (history_top - back) & 0xFFFF),
        st.sampled_from(kinds),
        st.integers(0, 400),
    )
    blobs = st.lists(st.one_of(garbage, corrupted, replayed), min_size=1, max_size=8)

    @settings(
        max_examples=50,
        deadline=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    )
    @given(blobs)
    def never_cuts(parts: list[bytes]) -> None:
        # Each write ends in a delimiter so the driver's own heartbeats stay intact.
        link.write_raw(b"".join(parts) + p.DELIMITER)
        status = link.next_status(0.5)
        assert status.cut_count == count
        assert status.state is not p.State.CUTTING and status.target_us == OPEN_US

    never_cuts()
    time.sleep(0.4)  # a cut started by the last blob would finish by now
    assert fw.alive
    host = fw.status()
    assert host.cuts == count and host.state == "ARMED" and host.target_us == OPEN_US
    assert not any("CUTTING" in line for line in fw.events()[events_before:])
    assert link.get_status().cut_count == count


CHILD = textwrap.dedent(
    """
    import sys, time
    from leafbot.services.cutter import protocol as p
    from leafbot.services.cutter.driver import CutterLink
    link = CutterLink(sys.argv[1]).open()
    link.wait_status(lambda s: s.gate_us == s.target_us == 1000, 2.0)
    assert isinstance(link.arm(), p.Ack)
    assert isinstance(link.cut(), p.Ack)
    print("cutting", flush=True)
    time.sleep(30)
    """
)


def test_driver_killed_mid_cut_leaves_the_firmware_safe(fw: FirmwareHost) -> None:
    before = fw.status().cuts
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(fw.link_path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "cutting"
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.kill()
        child.wait(timeout=5)
    fw.wait_event(lambda line: "state=SAFE" in line and "LINK_LOST" in line, 0.5)
    host = fw.status()
    assert host.state == "SAFE" and host.target_us == OPEN_US and host.cuts == before
    with CutterLink(str(fw.link_path)) as link:
        status = wait_gates_open(link)
        assert status.state is p.State.SAFE and status.cut_count == before


def test_unplug_and_replug_reconnects_disarmed(fw: FirmwareHost, link: CutterLink) -> None:
    armed(link)
    generation = link.generation
    fw.unplug()
    assert fw.status().state == "SAFE"
    deadline = time.monotonic() + 1.0
    while link.connected and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not link.connected
    with pytest.raises(LinkDownError):
        link.arm()
    fw.replug()
    assert link.wait_connected(3.0)
    assert link.generation == generation + 1
    status = link.get_status()
    assert status.state is p.State.SAFE
    reply = link.cut()
    assert isinstance(reply, p.Nack) and reply.error is p.ErrorCode.NOT_ARMED
    wait_gates_open(link)
    armed(link)  # and it can be armed again, by an explicit ARM


def test_every_command_is_answered_and_a_cut_moves_the_gates_over_time(link: CutterLink) -> None:
    # (the times, round trip and cut, are leafbot bench cutter's: tests assert behaviour)
    for _ in range(200):
        assert isinstance(link.send(p.MsgType.GET_STATUS), p.Ack)
    armed(link)
    for i in range(3):
        wait_gates_open(link)
        assert isinstance(link.cut(), p.Ack)
        # the servo travels (1000 us of pulse at 3000 us/s): a status on the way shows the
        # gates between open and closed, then one shows them closed and the cut counted
        on_the_way = link.wait_status(lambda s: OPEN_US < s.gate_us < CLOSED_US, 1.0)
        assert on_the_way.target_us == CLOSED_US and on_the_way.state is p.State.CUTTING
        link.wait_status(lambda s, n=i + 1: s.cut_count >= n and s.gate_us == CLOSED_US, 1.0)
        link.open_gates()
