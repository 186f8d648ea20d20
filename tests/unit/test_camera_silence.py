"""The RealSense backend when its frames stop (unplugged, a USB reset): said once, the
pipeline restarted every few seconds until frames come again (no device needed)."""

from __future__ import annotations

import logging

import pytest

from leafbot.services.camera.realsense import RealSenseCamera


class Source:
    """Frames while `on`; a clock the test moves."""

    def __init__(self) -> None:
        self.on, self.t = True, 0.0
        self.restarts = 0

    def next_frame(self) -> object | None:
        return object() if self.on else None

    def restart(self) -> None:
        self.restarts += 1
        if self.restarts == 1:
            raise RuntimeError("No device connected")  # not back yet the first time


def test_a_silent_camera_is_said_once_and_restarted_until_frames_come_again(
    caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    src = Source()
    cam = RealSenseCamera(src.next_frame, restart=src.restart, silence_s=1.0,
                          restart_every_s=2.0, clock=lambda: src.t)  # fmt: skip
    monkeypatch.setattr("leafbot.services.camera.realsense.convert_depth", lambda f: ("d", "k"))
    caplog.set_level(logging.INFO, logger="leafbot")
    assert cam.read() == ("d", "k")
    src.on = False
    for step in range(1, 60):  # 5.9 s of silence, a read every 0.1 s
        src.t = 0.1 * step
        assert cam.read() is None
    said = [r.getMessage() for r in caplog.records]
    assert sum("no depth frame from the RealSense" in m for m in said) == 1
    # at 1.0 s, then every 2 s: 1, 3, 5 s; the first failed, the log says so
    assert src.restarts == 3 and cam.restarts == 3
    assert any("restart 1 failed: No device connected" in m for m in said)
    src.on, src.t = True, 6.0
    assert cam.read() == ("d", "k")
    assert any("RealSense frames again after 6.0 s" in m for m in caplog.messages)
    assert cam.frames == 2


def test_an_error_from_the_wait_is_a_missing_frame_not_a_crash() -> None:
    def gone() -> object:
        raise RuntimeError("Frame didn't arrive within 200")

    assert RealSenseCamera(gone, silence_s=1.0, clock=lambda: 0.0).read() is None


def test_a_slow_restart_still_gets_its_time_for_frames() -> None:
    """A pipeline start that takes 2.5 s (a replug's enumeration): the next restart is
    2 s after it returned, not at once on the next read."""
    src = Source()

    def slow_restart() -> None:
        src.t += 2.5

    cam = RealSenseCamera(src.next_frame, restart=slow_restart, silence_s=1.0,
                          restart_every_s=2.0, clock=lambda: src.t)  # fmt: skip
    src.on = False
    while src.t < 10.0:
        src.t += 0.1
        cam.read()
    # at 1.0 (back at 3.5) and 2 s later (back at 8.1); before 10.1 no more, where a
    # timer from the restart's start restarted on every read after 3.5
    assert cam.restarts == 2
