"""The recorder's writer thread: a write that fails (a full disk) ends the recording with a
clear error; what arrives after is counted, not queued without end."""

from __future__ import annotations

import errno
import logging
import time
from pathlib import Path

import pytest

from leafbot.services.recorder.service import Recorder


class FullDisk:
    """A session writer whose disk fills up at its third message."""

    def __init__(self) -> None:
        self.paths = [Path("/media/usb/session.mcap")]
        self.messages = 0
        self.closed = False

    def write(self, key: str, payload: bytes, t_ns: int) -> None:
        if self.messages == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.messages += 1

    def flush(self) -> None: ...

    def add_metadata(self, name: str, entry: dict[str, str]) -> None: ...

    def close(self) -> None:
        self.closed = True


def test_a_full_disk_ends_the_recording_with_a_clear_error(caplog) -> None:
    writer = FullDisk()
    rec = Recorder(writer, [])  # type: ignore[arg-type]
    with caplog.at_level(logging.ERROR, logger="leafbot.recorder"):
        for _ in range(5):
            rec.on_payload("leafbot/r1/arm/state", b"x")
        deadline = time.monotonic() + 5.0
        while rec.failed is None and time.monotonic() < deadline:
            time.sleep(0.01)
        for _ in range(5):  # after the failure: counted, not queued
            rec.on_payload("leafbot/r1/arm/state", b"x")
        rec.close()
    assert isinstance(rec.failed, OSError) and rec.failed.errno == errno.ENOSPC
    assert writer.messages == 2 and writer.closed
    # the failed message, the 2 queued behind it, and the 5 that came after
    assert rec.received == 10 and rec.dropped == 8
    said = [r for r in caplog.records if "failed" in r.getMessage()]
    assert said and "/media/usb/session.mcap" in said[0].getMessage()
    assert "No space left on device" in said[0].getMessage()


class StuckDisk(FullDisk):
    """A writer whose first write never returns (a hung drive) until released."""

    def __init__(self) -> None:
        super().__init__()
        import threading

        self.release = threading.Event()

    def write(self, key: str, payload: bytes, t_ns: int) -> None:
        self.release.wait(10.0)
        self.messages += 1


def test_a_writer_stuck_at_shutdown_is_left_not_waited_for_forever(
    caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    from leafbot.services.recorder import service

    monkeypatch.setattr(service, "STUCK_S", 0.3)
    writer = StuckDisk()
    rec = Recorder(writer, [])  # type: ignore[arg-type]
    try:
        with caplog.at_level(logging.ERROR, logger="leafbot.recorder"):
            for _ in range(3):
                rec.on_payload("leafbot/r1/arm/state", b"x")
            t0 = time.monotonic()
            rec.close()
            waited = time.monotonic() - t0
        assert waited < 5.0  # (a bound of the test, not a timing claim: it was for ever)
        assert not writer.closed  # the file is not finished under the stuck writer
        assert isinstance(rec.failed, RuntimeError)
        assert any("made no progress" in r.getMessage() for r in caplog.records)
    finally:
        writer.release.set()


def test_the_output_path_takes_a_folder_and_never_overwrites(tmp_path: Path) -> None:
    from leafbot.services.recorder.service import output_path

    assert output_path(tmp_path) == tmp_path / "session.mcap"  # a folder: a file in it
    (tmp_path / "session.mcap").write_bytes(b"")
    again = output_path(tmp_path)
    assert again.parent == tmp_path and again.name.startswith("session-")
    assert again.suffix == ".mcap"
    assert output_path(tmp_path / "new" / "x.mcap") == tmp_path / "new" / "x.mcap"


@pytest.mark.parametrize(
    ("sets", "message"),
    [
        (['recorder.keys=["leafbot/#"]'], "not a Zenoh key expression"),
        (['recorder.exclude=["/bad/"]'], "not a Zenoh key expression"),
        (['recorder.out="/proc/leafbot/x.mcap"'], "recorder.out: cannot make the folder"),
    ],
)
def test_bad_keys_or_an_unwritable_output_stop_the_recorder_before_it_starts(
    sets: list[str], message: str
) -> None:
    from leafbot import config
    from leafbot.services.recorder.service import check_config

    with pytest.raises(config.ConfigError, match=message):
        check_config(config.load(overrides=sets, environ={}))
