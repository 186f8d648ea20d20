"""The camera service: depth frames at `camera.rate_hz` on `camera/depth`.

Backends: `synthetic` renders the simulated canopy from the camera pose (tool pose x mount,
from the arm's joint state) with the D435i's noise; `realsense` reads a RealSense D435i
through `pyrealsense2` (`realsense.py`). Every frame carries its intrinsics, stamp and the
camera pose in the base frame at the time it was taken.
"""

from __future__ import annotations

import logging
import threading
import time
import zlib
from typing import Protocol

import numpy as np

from leafbot.runtime import RateLoop, ServiceContext
from leafbot.schemas import (
    ArmState,
    CutOutcome,
    CutterStatus,
    DepthFrame,
    Intrinsics,
    NDArray,
    Pose,
    WorldTruth,
    keys,
)

log = logging.getLogger("leafbot.camera")
#: the synthetic camera takes no frame for at most this long (real s) after a cut while
#: the world has not judged it: a frame then would still show the leaves the cut severed
CUT_JUDGED_MAX_S = 3.0


class CameraBackend(Protocol):
    def grab(self) -> tuple[np.ndarray, Intrinsics, Pose, str] | None:
        """(depth uint16 mm, intrinsics, camera pose in base, scene) or None if not ready."""
        ...

    def close(self) -> None: ...


class SyntheticCamera:
    """Renders the world's canopy as the D435i would see it from the arm's camera frame."""

    def __init__(self, ctx: ServiceContext) -> None:
        from leafbot.services.world.layout import arm_model, make_canopy
        from leafbot.services.world.render import DepthRenderer, intrinsics_d435

        self._make_canopy = make_canopy
        self._renderer_cls = DepthRenderer
        self.ctx = ctx
        self.model = arm_model(ctx.config)
        fx, fy, cx, cy, w, h = intrinsics_d435(ctx.config.camera.width)
        self.intrinsics = Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=int(w), height=int(h))
        self._intr_tuple = (fx, fy, cx, cy, int(w), int(h))
        self.rng = np.random.default_rng(ctx.config.world.seed)
        self.lock = threading.Lock()
        self.scene: int | None = None
        self.removed: set[int] = set()
        self.renderer = None
        self.joints: np.ndarray | None = None
        self._pending: WorldTruth | None = None
        # A cut severs its leaves at once; the world says which a little later (its judgement
        # waits for an arm state from after the cut, and takes time of its own). Between the
        # two no frame is taken, else the robot's check of a cut (a fresh frame: is the leaf
        # gone?) could see the leaf that is gone. Since when (monotonic s) a cut waits, and
        # once judged the leaves it severed (None: not yet judged).
        self._cut_count: int | None = None
        self._cut_since_s: float | None = None
        self._cut_severed: set[int] | None = None
        self._last_outcome: tuple[int, set[int]] | None = None  # (stamp ns, severed)

    def on_truth(self, truth: WorldTruth) -> None:
        with self.lock:
            self._pending = truth

    def on_cutter(self, status: CutterStatus) -> None:
        with self.lock:
            before, self._cut_count = self._cut_count, status.cut_count
            if before is None or status.cut_count <= before:
                return
            last = self._last_outcome
            if last is not None and last[0] >= status.header.stamp_ns:
                self._cut_severed = last[1]  # (the world's judgement came first)
            else:
                self._cut_severed = None
            self._cut_since_s = time.monotonic()

    def on_outcome(self, outcome: CutOutcome) -> None:
        with self.lock:
            self._last_outcome = (outcome.header.stamp_ns, set(outcome.severed_ids))
            if self._cut_since_s is not None:
                self._cut_severed = set(outcome.severed_ids)

    def waiting_for_cut(self) -> bool:
        """Whether a cut's severed leaves are not yet gone from what the camera draws: the
        world has not judged it, or its truth without them has not come. At most
        `CUT_JUDGED_MAX_S` (the world may be gone): then frames come again, with a warning."""
        with self.lock:
            since, severed = self._cut_since_s, self._cut_severed
            if since is None:
                return False
            if severed is not None and severed <= self.removed:
                self._cut_since_s = None
                return False
            if time.monotonic() - since > CUT_JUDGED_MAX_S:
                self._cut_since_s = None
                log.warning(
                    "the world did not judge the last cut within %.0f s: frames go on",
                    CUT_JUDGED_MAX_S,
                )
                return False
            return True

    def on_arm(self, state: ArmState) -> None:
        with self.lock:
            self.joints = np.asarray(state.joints_rad, dtype=float)

    def _apply_truth(self) -> None:
        with self.lock:
            truth, self._pending = self._pending, None
        if truth is None:
            return
        if truth.scene_seed != self.scene:
            canopy = self._make_canopy(self.ctx.config, truth.scene_seed, self.model)
            self.renderer = self._renderer_cls(canopy)
            self.scene = truth.scene_seed
            with self.lock:
                self.removed = set()
                self._cut_since_s = None  # a new scene: nothing of the last one to wait for
            log.info("scene %d", truth.scene_seed)
        removed = set(truth.removed_ids)
        if removed != self.removed and self.renderer is not None:
            self.renderer.remove_leaves(sorted(removed - self.removed))
            with self.lock:
                self.removed = removed

    def view_rng(self, joints: np.ndarray) -> np.random.Generator:
        """The noise of a view (`camera.noise_seed = "view"`): a generator seeded by the
        world's seed, the scene, the leaves cut from it and the arm's joints to 1 urad."""
        with self.lock:
            removed = sorted(self.removed)
        cut = zlib.crc32(np.asarray(removed, np.int64).tobytes())
        micro = np.rint(np.asarray(joints, np.float64) * 1e6).astype(np.int64)
        entropy = [self.ctx.config.world.seed, self.scene or 0, len(removed), cut]
        return np.random.default_rng([int(v) % (1 << 63) for v in (*entropy, *micro)])

    def grab(self) -> tuple[np.ndarray, Intrinsics, Pose, str] | None:
        self._apply_truth()
        if self.waiting_for_cut():
            return None
        with self.lock:
            joints = self.joints
        if self.renderer is None or joints is None:
            return None
        cam = self.model.fk(joints, "camera")
        rng = self.rng if self.ctx.config.camera.noise_seed == "frame" else self.view_rng(joints)
        result = self.renderer.render(cam.position, cam.quat_xyzw, self._intr_tuple, rng)
        # float32 throughout (the frame is already quantised to the depth unit)
        depth_mm = np.rint(result.depth_m * np.float32(1000.0))
        np.clip(depth_mm, 0, 65535, out=depth_mm)
        depth_mm = depth_mm.astype(np.uint16)
        return (
            depth_mm,
            self.intrinsics,
            Pose.from_arrays(cam.position, cam.quat_xyzw),
            str(self.scene),
        )

    def close(self) -> None:
        pass


class LiveCamera:
    """A real camera's frames with the camera pose from the latest `arm/state` (tool pose x
    mount). Frames taken before any arm state arrives are dropped: without a pose the cloud
    cannot be put in the base frame."""

    def __init__(self, ctx: ServiceContext, source: RealSenseSource) -> None:
        from leafbot.services.world.layout import arm_model

        self.model = arm_model(ctx.config)
        self.source = source
        self.lock = threading.Lock()
        self.joints: np.ndarray | None = None
        self.without_pose = 0

    def on_arm(self, state: ArmState) -> None:
        with self.lock:
            self.joints = np.asarray(state.joints_rad, dtype=float)

    def grab(self) -> tuple[np.ndarray, Intrinsics, Pose, str] | None:
        got = self.source.read()
        if got is None:
            return None
        with self.lock:
            joints = self.joints
        if joints is None:
            self.without_pose += 1
            if self.without_pose in (1, 30) or self.without_pose % 300 == 0:
                log.warning(
                    "no arm/state yet: dropped %d frame(s) without a pose", self.without_pose
                )
            return None
        cam = self.model.fk(joints, "camera")
        return got[0], got[1], Pose.from_arrays(cam.position, cam.quat_xyzw), ""

    def close(self) -> None:
        self.source.close()


class RealSenseSource(Protocol):
    def read(self) -> tuple[np.ndarray, Intrinsics] | None: ...

    def close(self) -> None: ...


def run(ctx: ServiceContext) -> None:
    cfg = ctx.config.camera
    backend: CameraBackend
    if cfg.backend == "realsense":
        from .realsense import CameraNotFoundError, RealSenseCamera

        try:
            device = RealSenseCamera.open(cfg)
        except CameraNotFoundError as exc:
            log.error("%s", exc)
            raise SystemExit(2) from exc
        live = LiveCamera(ctx, device)
        ctx.bus.subscribe(keys.ARM_STATE, ArmState, live.on_arm)
        backend = live
    else:
        synthetic = SyntheticCamera(ctx)
        ctx.bus.subscribe(keys.WORLD_TRUTH, WorldTruth, synthetic.on_truth)
        ctx.bus.subscribe(keys.ARM_STATE, ArmState, synthetic.on_arm)
        ctx.bus.subscribe(keys.CUTTER_STATUS, CutterStatus, synthetic.on_cutter)
        ctx.bus.subscribe(keys.WORLD_OUTCOME, CutOutcome, synthetic.on_outcome)
        backend = synthetic
    pub = ctx.bus.publisher(keys.CAMERA_DEPTH)
    ctx.bus.declare_alive()
    log.info("camera ready (backend %s, %d px wide, %.0f Hz)", cfg.backend, cfg.width, cfg.rate_hz)

    def tick() -> None:
        stamp_ns = time.time_ns()
        got = backend.grab()
        if got is None:
            return
        depth_mm, intr, pose, scene = got
        pub.put(
            DepthFrame(
                header=pub.header("camera", stamp_ns=stamp_ns),
                depth=NDArray.from_numpy(depth_mm),
                intrinsics=intr,
                camera_pose=pose,
                robot_time_s=ctx.clock.robot_s(),
                scene=scene,
            )
        )

    try:
        RateLoop(cfg.rate_hz, ctx.stop).run(tick)
    finally:
        backend.close()
