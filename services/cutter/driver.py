"""`CutterLink`: the host end of the cutter's serial link (pyserial).

One object owns one port. It

- opens the port by path or URL (``serial.serial_for_url``: ``/dev/ttyACM0``, a pty, or
  ``loop://``) or by USB id (``2341:003d`` the Due's programming port, ``2341:003e`` its
  native port), exclusively for real ports, and never at 1200 baud (that erases the Due);
- waits for the READY banner (the programming port resets the board on open), then starts a
  session with HELLO: every session starts SAFE on the device;
- runs a reader thread (frames -> latest STATUS, replies to waiting commands; garbage is
  skipped up to the next 0x00) and a heartbeat thread (HEARTBEAT every ~100 ms);
- on unplug (``SerialException`` / EIO) fails the waiting commands, then reopens the port
  and starts a new session; it never re-arms by itself, so after a reconnect the device is
  SAFE until the caller sends ARM again.
"""

from __future__ import annotations

import contextlib
import random
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType

import serial
import serial.tools.list_ports

from .protocol import (
    Ack,
    Command,
    CutterProtocolError,
    FrameDecodeError,
    FrameSplitter,
    MsgType,
    Nack,
    Ready,
    Status,
    decode_frame,
    encode_command,
)

USB_PROGRAMMING_PORT = "2341:003d"  # ATmega16U2; opening it resets the Due
USB_NATIVE_PORT = "2341:003e"  # SerialUSB; no reset, baud ignored
FORBIDDEN_BAUDRATE = 1200  # the Due's "erase and enter bootloader" touch
DEFAULT_BAUDRATE = 115200

Reply = Ack | Nack


class CutterLinkError(CutterProtocolError):
    """The link to the cutter failed (port, handshake or a command)."""


class PortNotFoundError(CutterLinkError):
    """No serial port matches the given USB id: is the Due plugged in?"""


class UnsafeBaudrateError(CutterLinkError):
    """Opening a Due at 1200 baud erases its flash; pick another rate (115200)."""


class HandshakeError(CutterLinkError):
    """No READY banner / no ACK to HELLO: wrong port, wrong firmware, or board not running."""


class LinkDownError(CutterLinkError):
    """The link is not up (unplugged, reconnecting or closed); retry after it is back."""


class CommandTimeoutError(CutterLinkError):
    """A command got no ACK/NACK in time, retries included."""

    def __init__(self, msg_type: MsgType, seq: int, waited_s: float) -> None:
        super().__init__(f"{msg_type.name} (seq {seq}) got no reply in {waited_s:.3f} s")
        self.msg_type = msg_type
        self.seq = seq


class LinkLostAfterSendError(LinkDownError):
    """The link went down after the command went out, before its reply came: the board may
    have done it."""


class StatusTimeoutError(CutterLinkError):
    """No STATUS satisfying the condition arrived in time."""


def parse_usb_id(usb_id: str) -> tuple[int, int]:
    """``"2341:003d"`` -> ``(0x2341, 0x003d)``."""
    try:
        vid, pid = usb_id.split(":")
        return int(vid, 16), int(pid, 16)
    except ValueError:
        raise CutterLinkError(f"USB id {usb_id!r} is not of the form VVVV:PPPP (hex)") from None


def find_port(usb_id: str) -> str:
    """The device path of the first serial port with this USB vendor:product id."""
    vid, pid = parse_usb_id(usb_id)
    for info in serial.tools.list_ports.comports():
        if info.vid == vid and info.pid == pid:
            return info.device
    raise PortNotFoundError(f"no serial port with USB id {usb_id}")


@dataclass
class LinkStats:
    frames_ok: int = 0
    frames_bad: int = 0
    connects: int = 0
    disconnects: int = 0
    heartbeats: int = 0
    last_error: str = ""


@dataclass
class _Pending:
    event: threading.Event = field(default_factory=threading.Event)
    reply: Reply | None = None


class CutterLink:
    """Serial link to the cutter firmware. Use as a context manager."""

    def __init__(
        self,
        port: str | None = None,
        *,
        usb_id: str | None = None,
        baudrate: int = DEFAULT_BAUDRATE,
        ready_timeout_s: float = 2.5,
        wait_ready: bool = True,
        handshake: bool = True,
        command_timeout_s: float = 0.25,
        retries: int = 2,
        heartbeat_period_s: float = 0.1,
        reconnect: bool = True,
        reconnect_period_s: float = 0.1,
        read_timeout_s: float = 0.02,
        write_timeout_s: float = 0.5,
        status_stale_s: float = 1.0,
    ) -> None:
        if baudrate == FORBIDDEN_BAUDRATE:
            raise UnsafeBaudrateError(
                "refusing to open at 1200 baud: on an Arduino Due that erases the firmware"
            )
        if (port is None) == (usb_id is None):
            raise CutterLinkError("give exactly one of port (path or URL) and usb_id")
        if usb_id is not None:
            parse_usb_id(usb_id)
        self._port = port
        self._usb_id = usb_id
        self._baudrate = baudrate
        self._ready_timeout_s = ready_timeout_s
        self._wait_ready = wait_ready
        self._handshake = handshake
        self._command_timeout_s = command_timeout_s
        self._retries = retries
        self._heartbeat_period_s = heartbeat_period_s
        self._reconnect = reconnect
        self._reconnect_period_s = reconnect_period_s
        self._read_timeout_s = read_timeout_s
        self._write_timeout_s = write_timeout_s
        # A session that had STATUS messages and has had none for this long (the board
        # sends 20 Hz: garbage on the line, a hung board) is dropped and started again,
        # instead of its last STATUS standing for the board (0: never)
        self._status_stale_s = status_stale_s
        self._status_t: float | None = None  # when this session's latest STATUS came

        self._lock = threading.RLock()
        self._write_lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._ser: serial.SerialBase | None = None
        self._splitter = FrameSplitter()
        self._seq = random.randrange(1 << 16)
        self._pending: dict[int, _Pending] = {}
        self._status: Status | None = None
        self._status_count = 0
        self._ready: Ready | None = None
        self._session_up = False
        self._need_hello = False
        self._hello_after = 0.0  # monotonic time after which HELLO goes out without READY
        self._generation = 0
        self._heartbeat_enabled = True
        self._threads: list[threading.Thread] = []
        self.stats = LinkStats()
        self.recent_replies: deque[Reply] = deque(maxlen=64)  # every ACK/NACK, newest last

    # --- lifecycle ----------------------------------------------------------------------

    def open(self, wait_for_device: bool = False) -> CutterLink:
        """Open the port and start a session; raises :class:`HandshakeError` on failure.

        `wait_for_device`: a port that is not there yet (unplugged, not enumerated) or a
        board that does not answer is no error: the link starts down (`connected` False,
        the reason in `stats.last_error`) and the reader keeps reopening the port every
        `reconnect_period_s`, as after an unplug."""
        if self._threads:
            raise CutterLinkError("link is already open")
        self._stop.clear()
        try:
            self._open_port()
        except (serial.SerialException, OSError, CutterLinkError) as exc:
            if not (wait_for_device and self._reconnect):
                raise
            self.stats.last_error = f"open failed: {exc}"
        self._threads = [
            threading.Thread(target=self._reader_loop, name="cutter-reader", daemon=True),
            threading.Thread(target=self._heartbeat_loop, name="cutter-heartbeat", daemon=True),
        ]
        for t in self._threads:
            t.start()
        if self._handshake and not wait_for_device:
            deadline = self._ready_timeout_s + (self._retries + 1) * self._command_timeout_s + 0.5
            if not self.wait_connected(deadline):
                self.close()
                raise HandshakeError(
                    f"no session with the cutter on {self._describe()} within {deadline:.1f} s: "
                    f"{self.stats.last_error or 'no READY/ACK'}"
                )
        return self

    def close(self) -> None:
        """Disarm (best effort), stop the threads and close the port."""
        if self._session_up:
            with contextlib.suppress(CutterLinkError):
                self.send(MsgType.DISARM, timeout_s=0.1, retries=0)
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        self._drop("closed")

    def __enter__(self) -> CutterLink:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- state --------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """True while a session is up (HELLO acknowledged, port open)."""
        return self._session_up

    @property
    def generation(self) -> int:
        """Number of sessions started so far; it grows by one on every reconnect."""
        return self._generation

    @property
    def ready(self) -> Ready | None:
        return self._ready

    @property
    def status(self) -> Status | None:
        """The latest STATUS of the current session (None right after a reconnect)."""
        return self._status

    @property
    def heartbeat_enabled(self) -> bool:
        return self._heartbeat_enabled

    @heartbeat_enabled.setter
    def heartbeat_enabled(self, enabled: bool) -> None:
        """Stop/resume heartbeats (the device disarms after a 300 ms gap)."""
        self._heartbeat_enabled = enabled

    def wait_connected(self, timeout_s: float) -> bool:
        with self._changed:
            return self._changed.wait_for(lambda: self._session_up, timeout_s)

    def wait_status(self, predicate: Callable[[Status], bool], timeout_s: float) -> Status:
        """Block until a STATUS satisfies ``predicate`` (the latest one is tried first)."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                st = self._status
                if st is not None and predicate(st):
                    return st
                left = deadline - time.monotonic()
                if left <= 0:
                    raise StatusTimeoutError(f"no matching STATUS in {timeout_s:.3f} s; last {st}")
                self._changed.wait(left)

    def wait_reply(self, ref_seq: int, timeout_s: float, count: int = 1) -> list[Reply]:
        """Wait until ``count`` replies to ``ref_seq`` are in :attr:`recent_replies`."""
        with self._changed:
            self._changed.wait_for(
                lambda: sum(r.ref_seq == ref_seq for r in self.recent_replies) >= count, timeout_s
            )
            return [r for r in self.recent_replies if r.ref_seq == ref_seq]

    def next_status(self, timeout_s: float = 0.5) -> Status:
        """Block until a STATUS newer than the current one arrives."""
        with self._changed:
            count = self._status_count
            if not self._changed.wait_for(lambda: self._status_count > count, timeout_s):
                raise StatusTimeoutError(f"no STATUS in {timeout_s:.3f} s")
            assert self._status is not None
            return self._status

    # --- commands -----------------------------------------------------------------------

    def send(
        self, msg_type: MsgType, *, timeout_s: float | None = None, retries: int | None = None
    ) -> Reply:
        """Send one command and return its ACK or NACK.

        A retry repeats the same seq, so the device runs the command at most once (a
        repeated reply comes back flagged ``duplicate``). Raises :class:`LinkDownError` if
        the link is down and :class:`CommandTimeoutError` if no reply came.
        """
        if msg_type in (MsgType.HELLO, MsgType.HEARTBEAT):
            raise CutterLinkError(f"{msg_type.name} is sent by the link itself")
        if not self._session_up:
            raise LinkDownError(f"{msg_type.name}: link to {self._describe()} is down")
        return self._request(msg_type, timeout_s, retries)

    def arm(self) -> Reply:
        return self.send(MsgType.ARM)

    def disarm(self) -> Reply:
        return self.send(MsgType.DISARM)

    def open_gates(self) -> Reply:
        return self.send(MsgType.OPEN)

    def cut(self) -> Reply:
        """Start one cut (needs ARMED and gates open); the count rises when it completes."""
        return self.send(MsgType.CUT)

    def clear_fault(self) -> Reply:
        return self.send(MsgType.CLEAR_FAULT)

    def get_status(self, timeout_s: float = 0.5) -> Status:
        """Ask for a STATUS now and return it."""
        with self._changed:
            count = self._status_count
        reply = self.send(MsgType.GET_STATUS)
        if isinstance(reply, Nack):
            raise CutterLinkError(f"GET_STATUS refused: {reply.error.name}")
        with self._changed:
            if not self._changed.wait_for(lambda: self._status_count > count, timeout_s):
                raise StatusTimeoutError(f"no STATUS in {timeout_s:.3f} s after GET_STATUS")
            assert self._status is not None
            return self._status

    def reserve_seq(self) -> int:
        """Take the next sequence number without sending anything (for raw frames)."""
        return self._next_seq()

    def write_raw(self, data: bytes) -> None:
        """Write bytes as they are (tests: garbage, replayed or corrupted frames)."""
        self._write(data)

    # --- internals ----------------------------------------------------------------------

    def _describe(self) -> str:
        return self._port if self._port is not None else f"USB {self._usb_id}"

    def _open_port(self) -> None:
        url = self._port if self._port is not None else find_port(str(self._usb_id))
        kwargs: dict[str, object] = {
            "baudrate": self._baudrate,
            "timeout": self._read_timeout_s,
            "write_timeout": self._write_timeout_s,
        }
        if "://" not in url:
            kwargs["exclusive"] = True
        ser = serial.serial_for_url(url, **kwargs)
        with self._changed:
            self._ser = ser
            self._splitter = FrameSplitter()
            self._ready = None
            self._status = None
            self._status_t = None
            self._session_up = not self._handshake
            self._need_hello = self._handshake
            wait = self._ready_timeout_s if self._wait_ready else 0.0
            self._hello_after = time.monotonic() + wait
            self.stats.connects += 1
            self._changed.notify_all()

    def _drop(self, why: str) -> None:
        with self._changed:
            ser, self._ser = self._ser, None
            was_up = ser is not None
            self._session_up = False
            self._need_hello = False
            self._status = None
            self._status_t = None
            pending, self._pending = self._pending, {}
            if was_up and why != "closed":
                self.stats.disconnects += 1
                self.stats.last_error = why
            self._changed.notify_all()
        for p in pending.values():
            p.event.set()  # reply stays None: the waiter raises LinkDownError
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()

    def _next_seq(self) -> int:
        with self._lock:
            self._seq = (self._seq + 1) & 0xFFFF
            return self._seq

    def _write(self, data: bytes) -> None:
        ser = self._ser
        if ser is None:
            raise LinkDownError(f"link to {self._describe()} is down")
        try:
            with self._write_lock:
                ser.write(data)
        except (serial.SerialException, OSError) as exc:
            self._drop(f"write failed: {exc}")
            raise LinkDownError(f"write to {self._describe()} failed: {exc}") from exc

    def _request(self, msg_type: MsgType, timeout_s: float | None, retries: int | None) -> Reply:
        timeout = self._command_timeout_s if timeout_s is None else timeout_s
        tries = 1 + (self._retries if retries is None else retries)
        seq = self._next_seq()
        pending = _Pending()
        with self._lock:
            self._pending[seq] = pending
        data = encode_command(msg_type, seq)
        sent = False
        try:
            for _ in range(tries):
                try:
                    self._write(data)
                except LinkDownError as exc:
                    if sent:  # (a retry's write: the first one went out)
                        raise LinkLostAfterSendError(f"{msg_type.name}: {exc}") from exc
                    raise
                sent = True
                if pending.event.wait(timeout):
                    if pending.reply is None:
                        raise LinkLostAfterSendError(f"{msg_type.name}: link lost while waiting")
                    return pending.reply
        finally:
            with self._lock:
                self._pending.pop(seq, None)
        raise CommandTimeoutError(msg_type, seq, timeout * tries)

    def _hello(self) -> None:
        """Start a session: HELLO, then a first heartbeat so ARM can follow at once."""
        try:
            reply = self._request(MsgType.HELLO, None, None)
        except CutterLinkError as exc:
            self.stats.last_error = f"HELLO failed: {exc}"
            self._drop(self.stats.last_error)
            return
        if isinstance(reply, Nack):
            self.stats.last_error = f"HELLO refused: {reply.error.name}"
            self._drop(self.stats.last_error)
            return
        with contextlib.suppress(LinkDownError):
            self._write(encode_command(MsgType.HEARTBEAT, self._next_seq()))
        with self._changed:
            self._need_hello = False
            self._session_up = True
            self._generation += 1
            self._changed.notify_all()

    def _reader_loop(self) -> None:
        while not self._stop.is_set():
            ser = self._ser
            if ser is None:
                if self._stop.wait(self._reconnect_period_s) or not self._reconnect:
                    continue
                try:
                    self._open_port()
                except (serial.SerialException, OSError, CutterLinkError) as exc:
                    self.stats.last_error = f"reopen failed: {exc}"
                continue
            try:
                data = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                # TypeError/AttributeError: pyserial racing a close() from another thread.
                if not self._stop.is_set():
                    self._drop(f"read failed: {exc}")
                continue
            if data:
                self._feed(data)

    def _feed(self, data: bytes) -> None:
        for chunk in self._splitter.feed(data):
            try:
                msg = decode_frame(chunk)
            except FrameDecodeError:
                self.stats.frames_bad += 1  # garbage or the text banner: skip to the next 0x00
                continue
            self.stats.frames_ok += 1
            self._dispatch(msg)

    def _dispatch(self, msg: Command | Ready | Ack | Nack | Status) -> None:
        if isinstance(msg, Ack | Nack):
            with self._changed:
                self.recent_replies.append(msg)
                self._changed.notify_all()
            with self._lock:
                pending = self._pending.get(msg.ref_seq)
            if pending is not None and pending.reply is None:
                pending.reply = msg
                pending.event.set()
        elif isinstance(msg, Status):
            with self._changed:
                if self._session_up or not self._handshake:
                    self._status = msg
                    self._status_count += 1
                    self._status_t = time.monotonic()
                    self._changed.notify_all()
        elif isinstance(msg, Ready):
            with self._changed:
                # READY mid-session: the board rebooted and lost the session. Start again.
                self._ready = msg
                self._status = None
                self._status_t = None
                self._session_up = not self._handshake
                self._need_hello = self._handshake
                self._hello_after = 0.0
                self._changed.notify_all()
        # Command frames are our own bytes echoed back (loop://): nothing to do.

    def _status_went_stale(self) -> bool:
        """Drop a session whose STATUS messages stopped (see `status_stale_s`): the test and
        the drop under the lock, so a session that has just started is not the one dropped."""
        with self._changed:
            t = self._status_t
            if not self._status_stale_s or t is None or not self._session_up:
                return False
            quiet_s = time.monotonic() - t
            if quiet_s <= self._status_stale_s:
                return False
            self._drop(
                f"no valid STATUS for {quiet_s:.1f} s ({self.stats.frames_bad} bad frames so far)"
            )
        return True

    def _heartbeat_loop(self) -> None:
        next_beat = time.monotonic()
        while not self._stop.is_set():
            self._status_went_stale()
            if self._need_hello and self._ser is not None:
                if self._ready is not None or time.monotonic() >= self._hello_after:
                    self._hello()
                    next_beat = time.monotonic() + self._heartbeat_period_s
                    continue
            elif self._session_up and self._heartbeat_enabled and self._handshake:
                try:
                    self._write(encode_command(MsgType.HEARTBEAT, self._next_seq()))
                    self.stats.heartbeats += 1
                except LinkDownError:
                    pass
            next_beat += self._heartbeat_period_s
            delay = next_beat - time.monotonic()
            if delay < 0:
                next_beat = time.monotonic()
                delay = 0.0
            self._stop.wait(min(delay, 0.02) if self._need_hello else delay)
