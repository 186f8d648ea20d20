"""The world service (simulation only): the canopy, its ground truth, and the cut judgement.

It publishes `world/truth` (for scoring; the orchestrator never reads it), judges every cut
from the cutter's closing and the cutter pose at that moment (`world/outcome`), removes the
severed leaves, and resets to a new scene on `world/cmd`.

A cut's sweep (what its collision is judged on) is the chamber's path from the last time
the arm was at rest at home; the way back after the cut, until the arm is at rest at home
again, is judged on its own (`world/retreat`), so a retreat through a branch is not charged
to the next leaf's approach.

A cut is judged at the chamber's pose when the gates closed: at the last arm state
stamped at or before the cutter's report, once one stamped after it has come (so that
none from before is still on its way; a report that comes late is judged at once, at
that earlier state). The arm's states and the cutter's come on
separate subscriptions; one that falls behind must not have a cut judged where the arm
was a motion earlier (at a time scale of 10 a whole retrieval takes about a second). The
visibility render (about 1 s) runs on the truth loop, outside the lock, never in a
callback.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from leafbot.runtime import RateLoop, ServiceContext
from leafbot.schemas import (
    ArmState,
    CutOutcome,
    CutterStatus,
    LeafTruth,
    OrchestratorState,
    Pose,
    RetreatOutcome,
    WorldCommand,
    WorldReply,
    WorldTruth,
    keys,
)
from leafbot.services.bus import TypedPublisher

from .canopy import Canopy
from .errors import InvalidParameterError, WorldError
from .judge import chamber_collisions, checked_pose, judge_cut
from .layout import arm_model, make_canopy

log = logging.getLogger("leafbot.world")

#: How far the robot's announced target stem may be from a leaf for the world to take
#: that leaf as the intended one (the paper method's stem is a guess from its box).
INTENT_TOLERANCE_M = 0.04
#: The arm is home when at rest with every joint within this of the home configuration.
HOME_TOLERANCE_RAD = 0.02
#: A cut waits at most this long (s, wall) for an arm state from after it; then it is
#: judged at the last pose known (clocks of two hosts may disagree).
PENDING_CUT_MAX_S = 0.5


@dataclass
class PendingCut:
    """A cut the cutter reported before the world had the arm's state from that time."""

    stamp_ns: int
    publisher: TypedPublisher
    since_s: float  # time.monotonic() when it came


@dataclass(frozen=True)
class ArmSample:
    """One arm state as the world took it: its stamp, when it came, the chamber's pose, and
    how far the sweep then reached (`epoch` counts the sweep's restarts at home)."""

    stamp_ns: int
    received_s: float
    pose: Pose
    epoch: int
    n_sweep: int


@dataclass
class Retreat:
    """The way back after a cut: the chamber's poses from the cut pose on, and the branches
    the cut's approach touched (the same incident if the way back touches them again)."""

    cut_index: int
    approach_branch_ids: frozenset[int]
    poses: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)


def _t3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


class World:
    """The scene and its bookkeeping; the adapter below wires it to the bus."""

    def __init__(self, ctx: ServiceContext) -> None:
        self.ctx = ctx
        self.model = arm_model(ctx.config)
        self.lock = threading.RLock()
        self.seed = ctx.config.world.seed
        self.canopy: Canopy = make_canopy(ctx.config, self.seed, self.model)
        self.removed: set[int] = set()
        self.visible: dict[int, float] = {}
        self.cut_index = 0
        self.last_cut_count: int | None = None
        self.sweep: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=2000)
        self.retreat: Retreat | None = None
        self.was_moving = False
        self.samples: deque[ArmSample] = deque(maxlen=250)  # the last 10 s at 25 Hz
        self.sweep_epoch = 0
        self.pending_cut: PendingCut | None = None
        #: called (outside the lock) after every cut's outcome went out
        self.on_judged: Callable[[CutOutcome], None] | None = None
        self.version = 0  # counts changes of the scene or its removals (renders check it)
        self.visible_version = 0  # the version `visible` was rendered from
        self.intended_stem_m: tuple[float, float, float] | None = None
        self.visibility_stale = False
        self.visible = self._render_visibility(self.canopy, set())

    def reset(self, seed: int) -> None:
        canopy = make_canopy(self.ctx.config, seed, self.model)
        visible = self._render_visibility(canopy, set())  # (about 1 s: outside the lock)
        earlier = None
        with self.lock:
            if self.pending_cut is not None and self.samples:
                log.warning("new scene before cut %d was judged: judged now", self.cut_index + 1)
                earlier = self._judge_pending(self.pending_cut, timed_out=True)
            self.pending_cut = None
            self.seed, self.canopy = seed, canopy
            if self.retreat is not None:
                log.warning(
                    "cut %d: new scene before the arm was home again; its way back is not judged",
                    self.retreat.cut_index,
                )
            self.removed.clear()
            self.sweep.clear()
            self.sweep_epoch += 1
            self.samples.clear()
            self.retreat = None
            self.version += 1
            self.visibility_stale = False
            self.visible, self.visible_version = visible, self.version
        if earlier is not None:
            self._published(earlier)
        log.info("scene %d: %d leaves, %d branches", seed, len(canopy.leaves), len(canopy.branches))

    def _render_visibility(self, canopy: Canopy, removed: set[int]) -> dict[int, float]:
        """The visible fraction of each leaf from the camera at the home pose."""
        try:
            from .render import DepthRenderer, intrinsics_d435, visible_fraction
        except ImportError as exc:  # open3d missing: truth without visibility
            log.warning("no visibility in truth: %s", exc)
            return {}
        cam = self.model.fk(self.model.home_q, "camera")
        intr = intrinsics_d435(self.ctx.config.camera.width)
        renderer = DepthRenderer(canopy)
        if removed:
            renderer.remove_leaves(sorted(removed))
        result = renderer.render(cam.position, cam.quat_xyzw, intr, np.random.default_rng(0))
        return dict(visible_fraction(result.leaf_id, canopy, cam.position, cam.quat_xyzw, intr))

    def truth(self, pub: TypedPublisher) -> WorldTruth:
        with self.lock:
            leaves = [
                LeafTruth(
                    leaf_id=leaf.leaf_id,
                    centre_m=_t3(leaf.centre_m),
                    normal=_t3(leaf.normal),
                    axis=_t3(leaf.axis),
                    length_m=float(leaf.length_m),
                    width_m=float(leaf.width_m),
                    petiole_base_m=_t3(leaf.petiole_base_m),
                    blade_start_m=_t3(leaf.blade_start_m),
                    visible_fraction=float(self.visible.get(leaf.leaf_id, 0.0)),
                )
                for leaf in self.canopy.leaves
                if leaf.leaf_id not in self.removed
            ]
            return WorldTruth(
                header=pub.header("base"),
                scene_seed=self.seed,
                crop=self.canopy.crop,
                leaves=leaves,
                removed_ids=sorted(self.removed),
            )

    def at_home(self, state: ArmState) -> bool:
        if state.moving or len(state.joints_rad) != len(self.model.home_q):
            return False
        d = np.asarray(state.joints_rad, dtype=float) - self.model.home_q
        d = (d + np.pi) % (2 * np.pi) - np.pi  # continuous joints may be a turn round
        return bool(np.all(np.abs(d) <= HOME_TOLERANCE_RAD))

    def on_arm(self, state: ArmState, pub: TypedPublisher) -> RetreatOutcome | None:
        """Follow the chamber. A cut waiting for an arm state from after it is judged now
        (`_judge_pending`). At rest at home a retrieval's sweep starts afresh, and a way back
        under way since a cut ends: its judgement is put on `pub` and returned."""
        pose = (state.tool_pose.position_array(), state.tool_pose.quat_array())
        try:
            checked_pose("tool pose", *pose)
        except InvalidParameterError as exc:
            # in the sweep it would fail every judgement until the arm is home again
            log.warning("arm state %d ignored: %s", state.header.seq, exc)
            return None
        now = time.monotonic()
        judged: CutOutcome | None = None
        done: Retreat | None = None
        with self.lock:
            # while moving, and where a motion stopped (the corner between two moves)
            record = state.moving or self.was_moving
            self.was_moving = state.moving
            if record or not self.sweep:
                self.sweep.append(pose)
            if self.retreat is not None and record:
                self.retreat.poses.append(pose)
            self.samples.append(
                ArmSample(
                    state.header.stamp_ns, now, state.tool_pose, self.sweep_epoch, len(self.sweep)
                )
            )
            pending = self.pending_cut
            if pending is not None and (
                state.header.stamp_ns >= pending.stamp_ns
                or now - pending.since_s > PENDING_CUT_MAX_S
            ):
                self.pending_cut = None
                judged = self._judge_pending(
                    pending, timed_out=state.header.stamp_ns < pending.stamp_ns
                )
            at_home = self.at_home(state)
            if at_home:
                self.sweep.clear()
                self.sweep_epoch += 1
                self.sweep.append(pose)
                done, self.retreat = self.retreat, None
                if done is not None:
                    done.poses.append(pose)
            canopy, seed = self.canopy, self.seed
        if judged is not None:
            self._published(judged)
        if done is None:
            return None
        # (outside the lock: 14 ms median for a way back from a cut pose to home, and a
        # canopy is never changed, only replaced)
        hit = chamber_collisions(canopy, done.poses)
        new = sorted(b for b in hit if b not in done.approach_branch_ids)
        if new:
            log.warning("cut %d: the way back touched branches %s", done.cut_index, new)
        outcome = RetreatOutcome(
            header=pub.header("base"),
            scene_seed=seed,
            cut_index=done.cut_index,
            collision=bool(new),
            collision_branch_ids=new,
        )
        pub.put(outcome)
        return outcome

    def on_orchestrator(self, state: OrchestratorState) -> None:
        with self.lock:
            self.intended_stem_m = state.target_stem_m

    def intended_leaf(self, present: list[int]) -> int | None:
        """The leaf the robot said it was after: the one whose stem point (or centre) is
        nearest the stem the orchestrator announced, within `INTENT_TOLERANCE_M`."""
        if self.intended_stem_m is None or not present:
            return None
        stem = np.asarray(self.intended_stem_m)
        best, best_d = None, INTENT_TOLERANCE_M
        for i in present:
            leaf = self.canopy.leaf(i)
            d = min(
                float(np.linalg.norm(leaf.blade_start_m - stem)),
                float(np.linalg.norm(leaf.centre_m - stem)),
            )
            if d < best_d:
                best, best_d = i, d
        return best

    def refresh_visibility(self) -> bool:
        """Bring the leaves' visible fractions up to date after a cut; True if they changed.
        The render runs outside the lock: the arm's and the cutter's callbacks go on. A cut
        during the render leaves it in place and asks for another."""
        with self.lock:
            if not self.visibility_stale:
                return False
            self.visibility_stale = False
            canopy, removed, version = self.canopy, set(self.removed), self.version
        try:
            visible = self._render_visibility(canopy, removed)
        except Exception:
            with self.lock:
                self.visibility_stale = True  # try again on the next tick
            raise
        with self.lock:
            if self.canopy is not canopy or version <= self.visible_version:
                return False  # a new scene (its render came with it), or an older render
            self.visible, self.visible_version = visible, version
            if self.version != version:  # cut again meanwhile: once more
                self.visibility_stale = True
        return True

    def on_cutter(self, status: CutterStatus, pub: TypedPublisher) -> bool:
        """Judge a cut when the cutter reports one; True if it was judged now. A cut
        reported before the world has an arm state from its time waits for one (`on_arm`,
        `flush_pending`); either way the outcome goes on `pub` and to `on_judged`."""
        earlier = outcome = None
        with self.lock:
            first = self.last_cut_count is None
            new_cut = not first and status.cut_count > (self.last_cut_count or 0)
            self.last_cut_count = status.cut_count
            if not new_cut:
                return False
            if self.pending_cut is not None:
                if self.samples:
                    log.warning(
                        "cut %d came before cut %d was judged: that one is judged now",
                        self.cut_index + 2,
                        self.cut_index + 1,
                    )
                    earlier = self._judge_pending(self.pending_cut, timed_out=True)
                else:
                    log.warning("cut %d: no arm state came at all; not judged", self.cut_index + 1)
                self.pending_cut = None
            cut = PendingCut(status.header.stamp_ns, pub, time.monotonic())
            if self.samples and self.samples[-1].stamp_ns >= cut.stamp_ns:
                outcome = self._judge_pending(cut, timed_out=False)  # a late report
            else:
                self.pending_cut = cut
        for o in (earlier, outcome):
            if o is not None:
                self._published(o)
        return outcome is not None

    def flush_pending(self) -> bool:
        """Judge a cut that has waited more than `PENDING_CUT_MAX_S` for an arm state (the
        arm fell silent) where the arm was when the report came; True if it did. The truth
        loop calls it."""
        with self.lock:
            pending = self.pending_cut
            if (
                pending is None
                or not self.samples
                or time.monotonic() - pending.since_s <= PENDING_CUT_MAX_S
            ):
                return False
            self.pending_cut = None
            outcome = self._judge_pending(pending, timed_out=True)
        self._published(outcome)
        return True

    def _published(self, outcome: CutOutcome) -> None:
        log.info(
            "cut %d: %s (target %s, captured %s, severed %s%s)",
            outcome.cut_index,
            outcome.category,
            outcome.target_id,
            outcome.captured_ids,
            outcome.severed_ids,
            ", collision" if outcome.collision else "",
        )
        if self.on_judged is not None:
            try:
                self.on_judged(outcome)
            except Exception:  # the outcome went out; the world goes on
                log.exception("cut %d: after its outcome", outcome.cut_index)

    def _judge_pending(self, cut: PendingCut, *, timed_out: bool) -> CutOutcome:
        """Judge `cut` at the last arm state stamped at or before it, or (`timed_out`: no
        state from after it came; the arm's clock may differ) at the last one received
        before its report; the lock held, some sample there."""
        if timed_out:
            log.warning(
                "cut %d: no arm state from after it within %.1f s; judged where the arm was "
                "when the cutter's report came",
                self.cut_index + 1,
                PENDING_CUT_MAX_S,
            )
            before = [x for x in self.samples if x.received_s <= cut.since_s]
        else:
            before = [x for x in self.samples if x.stamp_ns <= cut.stamp_ns]
        sample = before[-1] if before else self.samples[0]
        sweep = list(self.sweep)
        if sample.epoch == self.sweep_epoch:
            up_to, after = sweep[: sample.n_sweep], sweep[sample.n_sweep :]
        else:  # the arm has been home since: the way there is gone
            up_to, after = [], sweep
        return self._judge(cut.publisher, sample.pose, up_to, after)

    def _judge(
        self,
        pub: TypedPublisher,
        pose: Pose,
        sweep: list[tuple[np.ndarray, np.ndarray]],
        after: list[tuple[np.ndarray, np.ndarray]],
    ) -> CutOutcome:
        """Judge a cut at `pose` after `sweep` (the lock held); `after` are the chamber's
        poses since, the start of the way back. The outcome goes on `pub` (the removal is
        known to `truth` from now on)."""
        present = [i for i in self.canopy.leaf_ids if i not in self.removed]
        j = judge_cut(
            self.canopy,
            present,
            pose.position_array(),
            pose.quat_array(),
            sweep,
            target_id=self.intended_leaf(present),
        )
        self.cut_index += 1
        self.removed.update(j.severed_ids)
        if j.severed_ids:
            self.version += 1
        self.sweep.clear()
        self.sweep.extend(after)
        if self.retreat is not None:  # (its poses are in this cut's sweep)
            log.warning(
                "cut %d came before the arm was home after cut %d: that way back is "
                "judged with this cut's approach",
                self.cut_index,
                self.retreat.cut_index,
            )
        self.retreat = Retreat(
            self.cut_index,
            frozenset(j.collision_branch_ids),
            [(pose.position_array(), pose.quat_array()), *after],
        )
        # the visibility (a render, about 1 s) is brought up to date after the outcome and
        # the removal have gone out: until then the camera still drew the cut leaves,
        # which at a time scale of 10 outlasted the retreat and fooled verification
        self.visibility_stale = self.visibility_stale or bool(j.severed_ids)
        outcome = CutOutcome(
            header=pub.header("base"),
            scene_seed=self.seed,
            cut_index=self.cut_index,
            target_id=j.target_id,
            category=j.category,
            captured_ids=list(j.captured_ids),
            severed_ids=list(j.severed_ids),
            collateral_ids=list(j.collateral_ids),
            collision=j.collision,
            cut_distance_from_stem_m=j.cut_distance_from_stem_m,
            cutter_pose=pose,
        )
        pub.put(outcome)
        return outcome


def run(ctx: ServiceContext) -> None:
    world = World(ctx)
    truth_pub = ctx.bus.publisher(keys.WORLD_TRUTH)
    outcome_pub = ctx.bus.publisher(keys.WORLD_OUTCOME)

    def publish_truth() -> None:
        truth_pub.put(world.truth(truth_pub))

    def handle(cmd: WorldCommand) -> WorldReply:
        try:
            world.reset(cmd.scene_seed)
        except WorldError as exc:
            return WorldReply(
                header=truth_pub.header(),
                command_id=cmd.command_id,
                accepted=False,
                reason=str(exc),
            )
        publish_truth()
        return WorldReply(header=truth_pub.header(), command_id=cmd.command_id, accepted=True)

    retreat_pub = ctx.bus.publisher(keys.WORLD_RETREAT)

    # the camera drops the severed leaves from its next frame
    world.on_judged = lambda outcome: publish_truth()
    ctx.bus.subscribe(keys.ARM_STATE, ArmState, lambda s: world.on_arm(s, retreat_pub))
    ctx.bus.subscribe(keys.ORCHESTRATOR_STATE, OrchestratorState, world.on_orchestrator)
    ctx.bus.subscribe(keys.CUTTER_STATUS, CutterStatus, lambda s: world.on_cutter(s, outcome_pub))
    ctx.bus.serve(keys.WORLD_CMD, WorldCommand, handle)
    ctx.bus.declare_alive()
    log.info("world ready: scene %d, %d leaves", world.seed, len(world.canopy.leaves))

    def tick() -> None:
        # (each step on its own: one that fails must not stop the truth or the others)
        for step in (world.flush_pending, world.refresh_visibility, publish_truth):
            try:
                step()  # refresh_visibility: after a cut the render, here, not in a callback
            except Exception:
                log.exception("world: %s failed", getattr(step, "__name__", step))

    RateLoop(ctx.config.world.truth_rate_hz, ctx.stop).run(tick)
