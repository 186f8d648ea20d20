"""The perception service: newest depth frame in, leaf candidates out.

Frames arrive on the Zenoh callback thread and are kept in a one-slot buffer; one worker
processes the newest and counts the ones it had to skip (`dropped_frames`). Every result
carries the per-stage timings. A frame that cannot be processed yields an empty result with
its `error` set; the service keeps serving.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from leafbot.config import Config, ConfigError
from leafbot.runtime import ServiceContext
from leafbot.schemas import (
    DepthFrame,
    Header,
    LeafCandidate,
    LeafCandidates,
    NDArray,
    Pose,
    keys,
)

from .errors import PerceptionError
from .occlusion import hidden_outline
from .paper import PaperDetector, PaperParams
from .types import Detection, LeafDetector

log = logging.getLogger("leafbot.perception")


def make_detector(method: str, params: dict | None = None) -> LeafDetector:
    """The detector called `method` ('paper' or 'default')."""
    if method == "paper":
        return PaperDetector(PaperParams.from_dict(params or {}))
    if method == "default":
        from .leafseg import LeafSegDetector  # leafbot's own method

        return LeafSegDetector.from_dict(params or {})
    raise PerceptionError(f"unknown perception method {method!r} (paper | default)")


def frame_depth_m(frame: DepthFrame) -> np.ndarray:
    depth = frame.depth.to_numpy()
    return depth.astype(np.float32) * np.float32(frame.depth_scale_m)


def to_candidate(
    i: int, d: Detection, camera_pose: Pose, hidden: float | None = None
) -> LeafCandidate:
    """A detection in the camera frame, also expressed in the base frame; `hidden`: the
    fraction of its outline under a nearer surface (`occlusion.hidden_outline`)."""
    r_cam = Rotation.from_quat(camera_pose.quat_array())
    t_cam = camera_pose.position_array()
    # (Detection's arrays are read-only; scipy's apply needs writable buffers)
    position = np.array(d.position_m, dtype=float)
    r_leaf = Rotation.from_quat(np.array(d.quat_xyzw, dtype=float))
    pos_b = r_cam.apply(position) + t_cam
    quat_b = (r_cam * r_leaf).as_quat()
    stem_c = None if d.stem_m is None else tuple(float(v) for v in d.stem_m)
    stem_b = (
        None
        if d.stem_m is None
        else tuple(float(v) for v in r_cam.apply(np.array(d.stem_m, dtype=float)) + t_cam)
    )
    return LeafCandidate(
        candidate_id=i,
        pose_camera=Pose.from_arrays(position, d.quat_xyzw),
        pose_base=Pose.from_arrays(pos_b, quat_b),
        size_m=tuple(float(v) for v in d.size_m),  # type: ignore[arg-type]
        stem_camera=stem_c,  # type: ignore[arg-type]
        stem_base=stem_b,  # type: ignore[arg-type]
        points=int(d.points),
        score=float(d.score),
        stem_confidence=float(d.stem_confidence),
        hidden_outline=hidden,
    )


def process(
    detector: LeafDetector, frame: DepthFrame, header: Header, dropped: int
) -> LeafCandidates:
    """Perception's answer to one frame (an empty one, with the error, for a bad frame)."""
    t0 = time.perf_counter()
    error = ""
    candidates: list[LeafCandidate] = []
    mask_bits: NDArray | None = None
    timing: dict[str, float] = {}
    try:
        intr = frame.intrinsics
        depth_m = frame_depth_m(frame)
        result = detector.detect(depth_m, intr.as_tuple())
        part_pixels = [px for _, px in result.blade_parts]  # blade in no detection
        t_hidden = time.perf_counter()
        hidden: list[float | None] = [None] * len(result.detections)
        try:
            hidden = hidden_outline(
                depth_m,
                [d.pixel_indices for d in result.detections] + part_pixels,
                fx_px=intr.fx,
                regions=[d.region for d in result.detections] + [r for r, _ in result.blade_parts],
            )[: len(result.detections)]
        except ValueError as exc:  # the detections stand without it
            log.warning("frame %d: no hidden outlines: %s", frame.header.seq, exc)
        hidden_ms = (time.perf_counter() - t_hidden) * 1000.0
        candidates = [
            to_candidate(i, d, frame.camera_pose, h)
            for i, (d, h) in enumerate(zip(result.detections, hidden, strict=True))
        ]
        mask_bits = blade_mask_bits(
            result.detections,
            (intr.height, intr.width),
            np.concatenate(part_pixels) if part_pixels else None,
        )
        timing = dict(result.timing_ms)
        timing["hidden_outline"] = hidden_ms
    except (PerceptionError, ValueError) as exc:  # a bad frame: an empty result, keep serving
        error = str(exc)
        log.warning("frame %d: %s", frame.header.seq, exc)
    except Exception as exc:  # a detector's own defect: said, with its traceback; keep serving
        error = f"detector failed: {type(exc).__name__}: {exc}"
        log.exception("frame %d: the %s detector failed", frame.header.seq, detector.name)
    timing["total"] = (time.perf_counter() - t0) * 1000.0
    return LeafCandidates(
        header=header,
        frame_seq=frame.header.seq,
        frame_stamp_ns=frame.header.stamp_ns,
        camera_pose=frame.camera_pose,
        method=detector.name,
        candidates=candidates,
        timing_ms=timing,
        dropped_frames=dropped,
        error=error,
        blade_mask_bits=mask_bits,
    )


def blade_mask_bits(
    detections: list[Detection], shape: tuple[int, int], extra: np.ndarray | None = None
) -> NDArray | None:
    """The pixels of every detection's blade and the `extra` blade pixels (a detector's
    `DetectionResult.blade_parts`' pixels), packed (see `LeafCandidates`); None if any detection
    lacks its pixels (a detector that does not trace them)."""
    if any(d.pixel_indices is None for d in detections):
        return None
    mask = np.zeros(shape[0] * shape[1], bool)
    for d in detections:
        mask[d.pixel_indices] = True
    if extra is not None:
        mask[extra] = True
    return NDArray.from_mask(mask.reshape(shape))


def check_config(config: Config) -> None:
    """Raise `ConfigError` if either method's parameters cannot be used, the other one's too
    (called before the service opens its session: a bad parameter stops it at start-up)."""
    for method in ("default", "paper"):
        try:
            make_detector(method, service_params(config, method))
        except PerceptionError as exc:
            raise ConfigError(f"perception.{method}: {exc}") from exc


def service_params(config: Config, method: str | None = None) -> dict[str, Any]:
    """The parameters the service runs a method's detector with (default: the configured
    method): `perception.max_points`, under `[perception.<method>]`."""
    cfg = config.perception
    method = method or cfg.method
    return {"max_points": cfg.max_points, **(cfg.paper if method == "paper" else cfg.default)}


def run(ctx: ServiceContext) -> None:
    cfg = ctx.config.perception
    detector = make_detector(cfg.method, service_params(ctx.config))
    pub = ctx.bus.publisher(keys.PERCEPTION_CANDIDATES)
    slot: list[DepthFrame | None] = [None]
    cond = threading.Condition()
    counters = {"dropped": 0, "processed": 0}

    watch = FrameWatch(cfg.silence_warn_s)

    def on_frame(frame: DepthFrame) -> None:
        with cond:
            if slot[0] is not None:
                counters["dropped"] += 1  # never processed: a newer one replaced it
            slot[0] = frame
            cond.notify()

    ctx.bus.subscribe(keys.CAMERA_DEPTH, DepthFrame, on_frame)
    ctx.bus.declare_alive()
    log.info("perception ready (method %s)", detector.name)
    while not ctx.stop.is_set():
        with cond:
            if slot[0] is None:
                cond.wait(0.1)
                if slot[0] is None:
                    now = time.monotonic()
                    watch.check(now)
                    if watch.renew_due(now):
                        n = ctx.bus.renew(keys.CAMERA_DEPTH)
                        log.warning(
                            "still no depth frame after %.1f s: renewed %d subscription(s)",
                            now - (watch.last_t or now),
                            n,
                        )
                continue
            frame, slot[0] = slot[0], None
            dropped = counters["dropped"]
        watch.arrived(frame.header.seq, time.monotonic())
        result = process(detector, frame, pub.header("camera"), dropped)
        pub.put(result)
        counters["processed"] += 1
        log.debug(
            "frame %d: %d candidates in %.1f ms, published (%d skipped so far)",
            frame.header.seq,
            len(result.candidates),
            result.timing_ms.get("total", 0.0),
            dropped,
        )


class FrameWatch:
    """Says in the log when depth frames stop coming (once, after `warn_after_s`) and when
    they come back, with the gap and the frames on either side of it: a lost link or a stuck
    camera shows in perception's log, not only as an orchestrator's timeout."""

    def __init__(self, warn_after_s: float, renew_max_s: float = 60.0) -> None:
        self.warn_after_s = warn_after_s
        self.renew_max_s = renew_max_s
        self.last_seq: int | None = None
        self.last_t: float | None = None
        self.warned = False
        self._renew_at: float | None = None

    def renew_due(self, now: float) -> bool:
        """True when the subscription should be declared afresh: at twice the warning's
        silence, then after each doubled wait (capped at `renew_max_s`), until a frame
        comes (see `Bus.renew`)."""
        if self.last_t is None or self.warn_after_s <= 0:
            return False
        if self._renew_at is None:
            self._renew_at = self.last_t + 2 * self.warn_after_s
        if now < self._renew_at:
            return False
        wait = min(2 * (self._renew_at - self.last_t), self.renew_max_s)
        self._renew_at = now + wait
        return True

    def check(self, now: float) -> bool:
        """True (and a warning) the first time the silence passes `warn_after_s`."""
        if self.warned or self.last_t is None or self.warn_after_s <= 0:
            return False
        silent_s = now - self.last_t
        if silent_s < self.warn_after_s:
            return False
        self.warned = True
        log.warning("no depth frame for %.1f s (the last was frame %d)", silent_s, self.last_seq)
        return True

    def arrived(self, seq: int, now: float) -> None:
        if self.warned and self.last_t is not None:
            log.info(
                "depth frames back after %.1f s: frame %d (the last before the gap was %d)",
                now - self.last_t,
                seq,
                self.last_seq,
            )
        self.warned = False
        self._renew_at = None
        self.last_seq, self.last_t = seq, now
