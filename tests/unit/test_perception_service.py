"""The perception service's message: candidates and the blade pixels they came from."""

from __future__ import annotations

import numpy as np

from leafbot.services.perception.service import blade_mask_bits
from leafbot.services.perception.types import Detection


def detection(pixels: list[int] | None) -> Detection:
    return Detection(
        position_m=np.array([0.0, 0.0, 0.3]),
        quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
        size_m=(0.09, 0.05, 0.003),
        stem_m=None,
        points=10,
        score=1.0,
        pixel_indices=None if pixels is None else np.array(pixels),
    )


def test_the_blade_mask_is_every_detections_pixels() -> None:
    bits = blade_mask_bits([detection([0, 1, 21]), detection([39])], (4, 10))
    assert bits is not None
    mask = bits.to_mask((4, 10))
    assert sorted(np.flatnonzero(mask).tolist()) == [0, 1, 21, 39]


def test_the_blade_mask_holds_the_detectors_other_blade_pixels() -> None:
    """A split region's part that did not pass as a leaf is blade all the same: the arm's
    clearance check must not take it for an obstacle."""
    bits = blade_mask_bits([detection([0, 1])], (4, 10), np.array([5, 6]))
    assert bits is not None
    assert sorted(np.flatnonzero(bits.to_mask((4, 10))).tolist()) == [0, 1, 5, 6]


def test_no_mask_when_a_detector_does_not_trace_pixels() -> None:
    assert blade_mask_bits([detection([0]), detection(None)], (4, 10)) is None
    empty = blade_mask_bits([], (4, 10))
    assert empty is not None and not empty.to_mask((4, 10)).any()


class _Broken:
    """A detector with a defect: it raises what no bad frame should make it raise."""

    name = "broken"

    def detect(self, depth_m, intrinsics):
        raise IndexError("index -1 is out of bounds for axis 0 with size 0")


def test_a_detector_that_raises_costs_one_frame_not_the_service(caplog) -> None:
    from leafbot.schemas import DepthFrame, Header, Intrinsics, NDArray, Pose
    from leafbot.services.perception.service import process

    frame = DepthFrame(
        header=Header(stamp_ns=5, seq=7, frame_id="camera", source="test"),
        depth=NDArray.from_numpy(np.full((48, 64), 300, np.uint16)),
        intrinsics=Intrinsics(fx=40.0, fy=40.0, cx=32.0, cy=24.0, width=64, height=48),
        camera_pose=Pose.from_arrays(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])),
    )
    header = Header(stamp_ns=6, seq=1, frame_id="camera", source="perception")
    with caplog.at_level("ERROR"):
        out = process(_Broken(), frame, header, 0)  # type: ignore[arg-type]
    assert out.candidates == [] and out.frame_seq == 7
    assert out.error.startswith("detector failed: IndexError")
    assert "total" in out.timing_ms
    assert any("frame 7" in r.getMessage() and r.exc_info for r in caplog.records)


def test_frame_watch_warns_once_per_gap_and_says_when_frames_come_back(caplog) -> None:
    import logging

    from leafbot.services.perception.service import FrameWatch

    w = FrameWatch(3.0)
    assert not w.check(100.0)  # nothing has come yet: no gap to speak of
    w.arrived(7, 100.0)
    with caplog.at_level(logging.INFO, logger="leafbot.perception"):
        assert not w.check(102.9)
        assert w.check(103.1)
        assert not w.check(110.0)  # one warning per gap
        w.arrived(9, 111.0)
        w.arrived(10, 111.1)  # no gap: nothing said
        assert not w.check(113.0)
        assert w.check(114.2)  # a second gap warns again
    said = [r.getMessage() for r in caplog.records]
    assert said == [
        "no depth frame for 3.1 s (the last was frame 7)",
        "depth frames back after 11.0 s: frame 9 (the last before the gap was 7)",
        "no depth frame for 3.1 s (the last was frame 10)",
    ]
    off = FrameWatch(0.0)  # 0: never warns
    off.arrived(1, 0.0)
    assert not off.check(1e9)


def test_frame_watch_renews_the_subscription_at_doubling_waits_until_a_frame_comes() -> None:
    from leafbot.services.perception.service import FrameWatch

    w = FrameWatch(3.0, renew_max_s=20.0)
    assert not w.renew_due(1e6)  # no frame yet: nothing to renew
    w.arrived(1, 0.0)
    due = [t for t in (x * 0.5 for x in range(0, 200)) if w.renew_due(t)]
    # 6 s of silence, then 12 s later, then 20 s (the cap) apart
    assert due == [6.0, 18.0, 38.0, 58.0, 78.0, 98.0]
    w.arrived(2, 100.0)  # frames again: the schedule starts over from this frame
    assert not w.renew_due(105.5) and w.renew_due(106.0)
    off = FrameWatch(0.0)
    off.arrived(1, 0.0)
    assert not off.renew_due(1e6)


def test_the_service_takes_the_newest_frame_and_says_how_many_it_dropped(monkeypatch) -> None:
    """Frames come faster than the detector takes them: each result is for the newest
    frame that had come, the ones it replaced are dropped and counted in every result
    after, and the last frame is processed."""
    import threading
    import time
    from types import SimpleNamespace

    from leafbot import config
    from leafbot.schemas import DepthFrame, Header, Intrinsics, NDArray, Pose
    from leafbot.services.perception import service
    from leafbot.services.perception.types import DetectionResult

    started, release = threading.Event(), threading.Event()

    class Slow:  # takes a frame, then waits until the test has sent more
        name = "slow"

        def detect(self, depth_m, intrinsics) -> DetectionResult:
            started.set()
            release.wait(5.0)
            return DetectionResult([], {"total": 1.0})

    monkeypatch.setattr(service, "make_detector", lambda method, params=None: Slow())
    published: list = []
    callbacks: list = []
    stop = threading.Event()
    bus = SimpleNamespace(
        subscribe=lambda key, kind, cb: callbacks.append(cb),
        declare_alive=lambda: None,
        renew=lambda key: 0,
        publisher=lambda key: SimpleNamespace(
            put=published.append,
            header=lambda f="": Header(stamp_ns=0, seq=0, frame_id=f, source="perception"),
        ),
    )
    ctx = SimpleNamespace(config=config.load(environ={}), bus=bus, stop=stop)

    def frame(seq: int) -> DepthFrame:
        return DepthFrame(
            header=Header(stamp_ns=seq, seq=seq, frame_id="camera", source="test"),
            depth=NDArray.from_numpy(np.full((48, 64), 300, np.uint16)),
            intrinsics=Intrinsics(fx=40.0, fy=40.0, cx=32.0, cy=24.0, width=64, height=48),
            camera_pose=Pose.from_arrays(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])),
        )

    worker = threading.Thread(target=service.run, args=(ctx,), daemon=True)
    worker.start()
    try:
        deadline = time.monotonic() + 5.0
        while not callbacks and time.monotonic() < deadline:
            time.sleep(0.01)
        (on_frame,) = callbacks
        on_frame(frame(1))
        assert started.wait(5.0)  # frame 1 is in the detector
        for seq in (2, 3, 4, 5):  # 2-4 are replaced before the detector is free
            on_frame(frame(seq))
        started.clear()
        release.set()
        deadline = time.monotonic() + 5.0
        while len(published) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        stop.set()
        release.set()
        worker.join(5.0)
    assert [(m.frame_seq, m.dropped_frames) for m in published] == [(1, 0), (5, 3)]
