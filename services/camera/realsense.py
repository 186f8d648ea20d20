"""The `realsense` camera backend: an Intel RealSense D435i through `pyrealsense2`.

Depth at `camera.width` x 480 (z16) at the stream rate nearest above `camera.rate_hz`
(6, 15, 30, 60 or 90 fps), with the intrinsics and the depth scale the device reports.
Options (`[camera]` in the configuration): `serial` to pick one device, `preset` (the D400
visual preset, `high_accuracy` by default, as Intel recommends for measuring), and
`spatial_filter` / `temporal_filter` for Intel's post-processing filters. Frames are turned
into millimetres whatever the device's depth unit, so a `DepthFrame` always holds uint16 mm.

Without a device, `RealSenseCamera.open` raises `CameraNotFoundError` naming what it looked
for. `convert_depth` is the device-free part and is tested with librealsense's software
device (a real `rs.depth_frame`, no hardware).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from leafbot.schemas import Intrinsics

log = logging.getLogger("leafbot.camera")

STREAM_FPS = (6, 15, 30, 60, 90)
PRESETS = ("default", "high_accuracy", "high_density", "medium_density")


class CameraNotFoundError(RuntimeError):
    """No camera matching the configuration is connected (or the SDK is missing)."""


def stream_fps(rate_hz: float) -> int:
    """The slowest D435 depth stream rate that keeps up with `rate_hz`."""
    for fps in STREAM_FPS:
        if fps >= rate_hz - 1e-9:
            return fps
    return STREAM_FPS[-1]


def convert_depth(frame: Any) -> tuple[np.ndarray, Intrinsics]:
    """An `rs.depth_frame` as (depth uint16 mm, H x W; 0 = invalid) and its intrinsics."""
    depth = frame.as_depth_frame()
    raw = np.asanyarray(depth.get_data())
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"expected a z16 depth image, got {raw.dtype} {raw.shape}")
    units_m = float(depth.get_units())
    if not units_m > 0:
        raise ValueError(f"the device reports a depth unit of {units_m} m")
    if abs(units_m - 0.001) < 1e-9:
        depth_mm = raw.copy()
    else:
        depth_mm = np.round(raw.astype(np.float64) * (units_m * 1000.0)).clip(0, 65535)
        depth_mm = depth_mm.astype(np.uint16)
    k = depth.profile.as_video_stream_profile().intrinsics
    return depth_mm, Intrinsics(
        fx=float(k.fx), fy=float(k.fy), cx=float(k.ppx), cy=float(k.ppy),
        width=int(k.width), height=int(k.height),
    )  # fmt: skip


class RealSenseCamera:
    """Depth frames from a frame source (the device's pipeline, or any callable returning
    an `rs.frame` or None), post-processed by the configured filters.

    A source that falls silent (the camera unplugged, a USB reset) is said once in the log
    after `silence_s`, and `restart` (the pipeline's stop and start) is tried every
    `restart_every_s` until frames come again, which is said too."""

    def __init__(
        self,
        next_frame: Callable[[], Any],
        filters: list[Any] | None = None,
        on_close: Callable[[], None] | None = None,
        restart: Callable[[], None] | None = None,
        silence_s: float = 1.0,
        restart_every_s: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._next_frame = next_frame
        self._filters = list(filters or [])
        self._on_close = on_close
        self._restart = restart
        self._silence_s = silence_s
        self._restart_every_s = restart_every_s
        self._clock = clock
        self._last_frame_t: float | None = None
        self._silent = False
        self._next_restart = 0.0
        self.frames = 0
        self.restarts = 0

    @classmethod
    def open(cls, cfg: Any) -> RealSenseCamera:
        try:
            import pyrealsense2 as rs
        except ImportError as exc:
            raise CameraNotFoundError(
                f"the realsense backend needs pyrealsense2 ({exc}); "
                "install leafbot[realsense] or set camera.backend = 'synthetic'"
            ) from exc
        wanted = f"serial {cfg.serial}" if cfg.serial else "any RealSense D400 device"
        devices = rs.context().query_devices()
        found = [d.get_info(rs.camera_info.serial_number) for d in devices]
        if not found or (cfg.serial and cfg.serial not in found):
            raise CameraNotFoundError(
                f"no RealSense camera found: looked for {wanted} on USB through librealsense, "
                f"found {found or 'none'} (is it plugged in with a USB 3 cable, and are "
                "Intel's udev rules installed?)"
            )
        fps = stream_fps(cfg.rate_hz)
        config = rs.config()
        if cfg.serial:
            config.enable_device(cfg.serial)
        config.enable_stream(rs.stream.depth, cfg.width, 480, rs.format.z16, fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:  # busy, or the mode is not offered
            raise CameraNotFoundError(
                f"the RealSense {found[0] if not cfg.serial else cfg.serial} would not start "
                f"depth {cfg.width}x480 z16 @ {fps} fps: {exc}"
            ) from exc

        def apply_preset(started: Any) -> Any:
            sensor = started.get_device().first_depth_sensor()
            if cfg.preset != "default" and sensor.supports(rs.option.visual_preset):
                sensor.set_option(
                    rs.option.visual_preset, int(getattr(rs.rs400_visual_preset, cfg.preset))
                )
            return sensor

        sensor = apply_preset(profile)
        filters: list[Any] = []
        if cfg.spatial_filter:
            filters.append(rs.spatial_filter())
        if cfg.temporal_filter:
            filters.append(rs.temporal_filter())
        log.info(
            "RealSense %s: depth %dx480 @ %d fps, unit %.5f m, preset %s, filters %s",
            found[0] if not cfg.serial else cfg.serial, cfg.width, fps,
            sensor.get_depth_scale(), cfg.preset,
            [type(f).__name__ for f in filters] or "none",
        )  # fmt: skip

        def next_frame() -> Any:
            ok, frames = pipeline.try_wait_for_frames(200)
            return frames.get_depth_frame() if ok else None

        def restart() -> None:
            with contextlib.suppress(RuntimeError):
                pipeline.stop()
            apply_preset(pipeline.start(config))  # (a replugged device has its defaults)

        return cls(next_frame, filters, on_close=pipeline.stop, restart=restart)

    def read(self) -> tuple[np.ndarray, Intrinsics] | None:
        """The next depth frame in mm and its intrinsics, or None if none came."""
        try:
            frame = self._next_frame()
        except RuntimeError as exc:  # librealsense's error for a device gone mid-wait
            log.debug("RealSense wait: %s", exc)
            frame = None
        now = self._clock()
        if frame is None:
            self._quiet(now)
            return None
        if self._silent:
            # (`_quiet`, which made it silent, had a frame time: the first read sets one)
            log.info("RealSense frames again after %.1f s", now - self._last_frame_t)
            self._silent = False
        self._last_frame_t = now
        for f in self._filters:
            frame = f.process(frame)
        self.frames += 1
        return convert_depth(frame)

    def _quiet(self, now: float) -> None:
        if self._last_frame_t is None:
            self._last_frame_t = now  # (silent since the start: counted from the first read)
        quiet_s = now - self._last_frame_t
        if quiet_s < self._silence_s:
            return
        if not self._silent:
            self._silent = True
            log.warning(
                "no depth frame from the RealSense for %.1f s (unplugged?)%s",
                quiet_s, "; restarting its pipeline" if self._restart else "",
            )  # fmt: skip
        if self._restart is not None and now >= self._next_restart:
            self.restarts += 1
            try:
                self._restart()
            except Exception as exc:  # librealsense: the device is not back yet
                log.warning("RealSense restart %d failed: %s", self.restarts, exc)
            # (from when the restart returned: a slow start still gets its time for frames)
            self._next_restart = self._clock() + self._restart_every_s

    def close(self) -> None:
        if self._on_close is not None:
            try:
                self._on_close()
            except Exception as exc:
                log.debug("closing the RealSense pipeline: %s", exc)
