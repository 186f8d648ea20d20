"""The RealSense backend without a device: librealsense's software device makes real
`rs.depth_frame`s, which go through the backend's conversion and filters."""

from __future__ import annotations

import time

import numpy as np
import pytest

from leafbot.config import load
from leafbot.services.camera.realsense import (
    CameraNotFoundError,
    RealSenseCamera,
    convert_depth,
    stream_fps,
)

rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 has wheels for x86_64 only")


class SoftwareDepth:
    """A software depth sensor (848 x 480 z16 by default) feeding a frame queue."""

    def __init__(self, units_m: float, width: int = 848, fx: float = 425.0) -> None:
        self.device = rs.software_device()
        self.sensor = self.device.add_sensor("Depth")
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy = width, 480, fx, fx
        intr.ppx, intr.ppy = width / 2 - 1, 240.0
        intr.model, intr.coeffs = rs.distortion.brown_conrady, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = rs.stream.depth, 0, 0
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = width, 480, 30, 2, rs.format.z16
        vs.intrinsics = intr
        self.profile = self.sensor.add_video_stream(vs)
        self.sensor.add_read_only_option(rs.option.depth_units, units_m)
        self.units_m, self.width = units_m, width
        self.queue = rs.frame_queue(4)
        self.sensor.open(self.profile)
        self.sensor.start(self.queue)
        self.n = 0

    def push(self, raw: np.ndarray) -> None:
        self.n += 1
        f = rs.software_video_frame()
        f.pixels, f.bpp, f.stride = np.ascontiguousarray(raw), 2, self.width * 2
        f.timestamp, f.domain = time.time() * 1000, rs.timestamp_domain.system_time
        f.frame_number, f.profile = self.n, self.profile.as_video_stream_profile()
        f.depth_units = self.units_m
        self.sensor.on_video_frame(f)

    def next_frame(self) -> object | None:
        ok, frame = self.queue.try_wait_for_frame(1000)
        return frame if ok else None

    def close(self) -> None:
        self.sensor.stop()
        self.sensor.close()


@pytest.mark.parametrize("units_m", [0.001, 0.0001])
def test_a_device_frame_becomes_uint16_mm_with_the_device_intrinsics(units_m: float) -> None:
    cam = SoftwareDepth(units_m)
    try:
        raw = np.zeros((480, 848), np.uint16)
        raw[100:200, 300:500] = round(0.25 / units_m)  # a leaf at 0.25 m
        raw[300:, :] = round(1.5 / units_m)  # the wall
        cam.push(raw)
        frame = cam.next_frame()
        assert frame is not None
        depth_mm, k = convert_depth(frame)
        assert depth_mm.dtype == np.uint16 and depth_mm.shape == (480, 848)
        assert depth_mm[150, 400] == 250 and depth_mm[400, 10] == 1500
        assert depth_mm[50, 50] == 0  # invalid stays invalid
        assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (425.0, 425.0, 423.0, 240.0, 848,
                                                               480)  # fmt: skip
    finally:
        cam.close()


def test_the_backend_reads_filters_and_converts_frames_from_its_source() -> None:
    cam = SoftwareDepth(0.001, width=640, fx=384.0)
    try:
        backend = RealSenseCamera(cam.next_frame, [rs.spatial_filter()])
        rng = np.random.default_rng(0)
        raw = (400 + rng.integers(-3, 4, (480, 640))).astype(np.uint16)
        cam.push(raw)
        got = backend.read()
        assert got is not None
        depth_mm, k = got
        assert depth_mm.shape == (480, 640) and k.width == 640 and k.fx == 384.0
        # the spatial filter smooths: less spread than the raw frame, about the same level
        # (it filters in disparity, which biases the mean upward by ~1 % here)
        assert depth_mm[10:-10, 10:-10].std() < raw.std()
        assert abs(float(np.median(depth_mm)) - 400) <= 5
        assert backend.frames == 1
        assert RealSenseCamera(lambda: None).read() is None  # no frame in time: nothing
    finally:
        cam.close()


def test_without_a_device_open_says_what_it_looked_for() -> None:
    if len(rs.context().query_devices()):
        pytest.skip("a RealSense device is connected here")
    cfg = load(None, ['camera.backend="realsense"', 'camera.serial="123456789012"']).camera
    with pytest.raises(CameraNotFoundError, match="looked for serial 123456789012"):
        RealSenseCamera.open(cfg)


def test_stream_rate_is_the_slowest_that_keeps_up() -> None:
    assert stream_fps(30.0) == 30 and stream_fps(10.0) == 15 and stream_fps(200) == 90
