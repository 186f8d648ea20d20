"""The arm service: `arm/cmd` (home, move_joints, move_pose, move_linear, stop, check) and
`arm/state` at `arm.state_rate_hz`.

The backend here is the kinematic simulation (`sim.py`) on the Kinova model of
`kinematics.py`; a hardware backend (kinova-ros, or Kinova's SDK) implements the
`ArmBackend` interface of `backend.py` (start, step, stop, moving), which also says how
kinova-ros would map onto it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation

from leafbot.config import ArmSection
from leafbot.runtime import RateLoop, ServiceContext
from leafbot.schemas import (
    ArmCommand,
    ArmReply,
    ArmState,
    DepthFrame,
    LeafCandidates,
    OrchestratorState,
    Pose,
    keys,
)
from leafbot.services.bus import RecentAnswers
from leafbot.services.perception.occlusion import stereo_sigma_m

from .backend import ArmBackend
from .clearance import (
    ChamberBox,
    exclude_leaf,
    points_in_box_at_poses,
    points_in_swept_box,
    voxel_downsample,
)
from .errors import ArmError, PlanningError
from .heartbeat import Heartbeat
from .kinematics import ArmModel
from .motion import (
    DRIVER_DEFAULT,
    MAXIMUM,
    JointTrajectory,
    SpeedLimits,
    plan_joint_move,
    plan_linear_move,
)
from .sim import SimArm

log = logging.getLogger("leafbot.arm")
# the twig prior (see `CloudCache.twig_points`)
TWIG_START_M = 0.006
TWIG_STEP_M = 0.004
TWIG_SAME_M = (
    0.02  # a candidate whose stem is this close to the target's is the target (frames differ)
)

SPEEDS = {"maximum": MAXIMUM, "driver_default": DRIVER_DEFAULT}


class Planner:
    """Turns commands into trajectories and answers viability checks (no I/O)."""

    def __init__(
        self,
        model: ArmModel,
        limits: SpeedLimits,
        linear_speed_m_s: float,
        clearance_margin_m: float = 0.005,
        max_cloud_hits: int = 3,
    ) -> None:
        self.model = model
        self.limits = limits
        self.linear_speed_m_s = min(linear_speed_m_s, limits.cartesian_v_max_m_s)
        self.approach_variants = approach_variants()
        self.box = ChamberBox()
        self.margin_m = clearance_margin_m
        self.max_hits = max_cloud_hits  # a few stray (flying) pixels are not a branch
        # A joint move's clearance is tested at poses this far apart in time (and at 12 at
        # least). At the maximum speeds 25 ms turns a large joint 0.9 deg and a small one
        # 1.2 deg: the chamber moves about 1 cm between poses. 12 poses over a 2.6 s move
        # were some 20 cm apart and let a twig slip between two of them (bench capture,
        # seeds 11-140, viable / captured / collisions: 12 poses 183 / 148 / 19, every 25 ms
        # 181 / 149 / 17; the one collision on a move out went).
        self.move_check_step_s = 0.025
        self.max_candidate_probes = 3
        # IK is the cost of a check: at most this many clear approaches get one, each with
        # this many random restarts (after the current joints and home)
        self.max_ik_variants = 8
        self.ik_restarts = 2
        # ... and the offset pose's IK, besides the cut pose's branch and home, descends
        # from this many random seeds: the quickest of the branches found is tried first
        self.offset_ik_seeds = 0
        # "quickest": of the clear approaches that reach IK, validate the quickest
        # retrieval first (the joint move to the offset pose and back home, then the
        # line); "nearest": the one nearest the nominal approach first
        self.prefer = "quickest"
        # an approach must keep the detected blade this far inside the chamber's sides
        # (the 110 mm width and the 45 mm slot): room for perception's error
        self.capture_margin_m = 0.010
        # ... for a detected midrib this far off either way in the blade's plane
        self.capture_turn_rad = 0.0
        # the way back: a line this far back from the cut pose, then the joint move home,
        # where that move is clear of the cloud (0: back along the line to the offset pose)
        self.retreat_back_m = 0.0

    @classmethod
    def from_config(cls, model: ArmModel, cfg: ArmSection, speed: str | None = None) -> Planner:
        """A planner with the `[arm]` section's speeds (or the preset `speed`) and its
        viability-check settings."""
        planner = cls(
            model,
            SPEEDS[speed or cfg.speed],
            cfg.linear_speed_m_s,
            clearance_margin_m=cfg.clearance_margin_m,
            max_cloud_hits=cfg.max_cloud_hits,
        )
        planner.max_ik_variants = cfg.check_approaches
        planner.offset_ik_seeds = cfg.check_ik_seeds
        planner.prefer = cfg.prefer_approach
        planner.capture_margin_m = cfg.capture_margin_m
        planner.capture_turn_rad = float(np.radians(cfg.capture_turn_deg))
        planner.retreat_back_m = cfg.retreat_back_m
        return planner

    def joint_move(self, q: np.ndarray, goal: np.ndarray):
        return plan_joint_move(
            q, goal, self.limits.joint_v_max_rad_s, self.limits.joint_a_max_rad_s2, model=self.model
        )

    def pose_move(self, q: np.ndarray, pose: Pose, frame: str):
        ik = self.model.ik(pose.position_array(), pose.quat_array(), frame, q)
        if ik.joints is None:
            raise PlanningError(
                f"no IK solution for the {frame} pose: {ik.reason}", reason=str(ik.reason)
            )
        return self.joint_move(q, ik.joints)

    def linear_move(self, q: np.ndarray, pose: Pose, frame: str):
        return plan_linear_move(
            self.model,
            q,
            (pose.position_array(), pose.quat_array()),
            v_max_m_s=self.linear_speed_m_s,
            frame=frame,
            limits=self.limits,
        )

    def check(
        self,
        q: np.ndarray,
        cut: Pose,
        offset: Pose | None,
        obstacles_m: np.ndarray | None = None,
        blade_m: np.ndarray | None = None,
    ) -> CheckResult:
        """Viability of a retrieval, searching the approach directions around the given one.

        candidate = some approach puts the cutter at the cut pose (an IK solution); viable =
        for that approach the offset pose (the same distance back along it) is reachable,
        the straight line from it to the cut pose is feasible and free of self-collision,
        and (given `obstacles_m`, the latest cloud without the target leaf) neither that
        line nor the joint move to the offset pose puts cloud points inside the chamber.
        The search turns the approach about the cut pose's y axis (the leaf normal: the
        blade stays in the chamber's wide plane), tilts it about its x axis, and flips it
        about its own axis (the chamber is symmetric). The clear approaches (no more than
        `max_hits` cloud points in the swept chamber) get IK in order of increasing
        deviation, `max_ik_variants` of them at most; those that reach are validated
        quickest retrieval first (`prefer = "quickest"`: the joint move to the offset pose
        and back home) or nearest the nominal approach first (`"nearest"`), and the first
        valid one is returned. Given `blade_m` (points of the detected blade in the base
        frame, `blade_outline`), only approaches that keep every one of them at least
        `capture_margin_m` inside the chamber's sides are considered: a leaf turned in the
        chamber pivots about its stem at the opening, so a long leaf turned 25 deg puts
        its tip half out of the 110 mm width.
        """
        travel_m = (
            0.0
            if offset is None
            else float(np.linalg.norm(offset.position_array() - cut.position_array()))
        )
        origin = cut.position_array()
        r_cut = Rotation.from_quat(cut.quat_array())
        near: np.ndarray | None = None
        if obstacles_m is not None and len(obstacles_m):
            # Every variant's swept box lies in one ball about the cut pose (they share its
            # origin): points outside it cannot count, so each variant tests only the rest.
            rel = obstacles_m - origin
            near = rel[np.einsum("ij,ij->i", rel, rel) <= self._swept_reach_m(travel_m) ** 2]
        blade_rel = None if blade_m is None or not len(blade_m) else blade_m - origin
        variants = []
        unfit = 0
        for order, variant in enumerate(self.approach_variants):
            r = turned_approach(r_cut, variant)
            rm = r.as_matrix()
            if (
                blade_rel is not None
                and self.capture_room_m(blade_rel @ rm) < self.capture_margin_m
            ):
                unfit += 1
                continue
            hits = 0
            if near is not None and len(near):
                hits = points_in_swept_box(near @ rm, travel_m, self.box, self.margin_m)
            variants.append((hits > self.max_hits, order, hits, r, variant))
        variants.sort(key=lambda v: (v[0], v[1]))
        if not variants:  # a candidate still, if the cutter can be placed at all
            reachable = self.model.ik(origin, r_cut.as_quat(), "cutter", q, n_random_seeds=0).ok
            return CheckResult(
                False,
                f"the leaf does not fit the chamber {self.capture_margin_m * 1000:.0f} mm inside "
                f"its sides at any of {unfit} approaches",
                reachable,
                None,
                None,
                0.0,
                None,
                -1,
            )
        first_reason = ""
        candidate = False
        tried = 0
        # 1. IK for the clear approaches (nearest the nominal first): the joints at the
        #    offset pose and the joint move there
        solved = []
        for colliding, order, hits, r, variant in variants:
            if colliding or tried >= self.max_ik_variants:
                break
            tried += 1
            quat = r.as_quat()
            ik_cut = self.model.ik(origin, quat, "cutter", q, n_random_seeds=self.ik_restarts)
            if ik_cut.joints is None:
                first_reason = first_reason or f"cut pose unreachable ({ik_cut.reason})"
                continue
            candidate = True
            cut_v = Pose.from_arrays(origin, quat)
            if offset is None:
                return CheckResult(True, "", True, cut_v, None, 0.0, variant, hits)
            z = r.as_matrix()[:, 2]
            off_v = Pose.from_arrays(origin - z * travel_m, quat)
            # the offset pose's IK branches: the cut pose's (the line between them keeps to
            # one), and those from home and from random seeds (another elbow or wrist is
            # often a much shorter move), each with its continuous joints turned by whole
            # turns to within half a turn of where the arm is: the move is the short way
            off_qs = self.model.ik_solutions(
                off_v.position_array(),
                quat,
                "cutter",
                [ik_cut.joints],
                q,
                n_random_seeds=self.offset_ik_seeds,
            )
            if not off_qs:
                first_reason = first_reason or "offset pose unreachable (no IK solution)"
                continue
            taken: list[np.ndarray] = []  # a flip may land on another branch found
            for off_q in off_qs:
                off_q, flipped, to_offset = self._quicker_flip(q, off_q)
                if any(np.abs(off_q - t).max() < 1e-3 for t in taken):
                    continue
                taken.append(off_q)
                v, cut_f, off_f = variant, cut_v, off_v
                if flipped:  # the same approach, the cutter turned half a turn about its axis
                    v = (variant[0], variant[1], float((variant[2] + np.pi) % (2 * np.pi)))
                    quat_f = (r * Rotation.from_euler("z", np.pi)).as_quat()
                    cut_f = Pose.from_arrays(origin, quat_f)
                    off_f = Pose.from_arrays(off_v.position_array(), quat_f)
                # the retrieval's joint moves: there and (the same move reversed) back home
                key = 2.0 * to_offset.duration_s if self.prefer == "quickest" else float(order)
                solved.append((key, order, off_q, to_offset, cut_f, off_f, v, hits))
        # 2. validate them in that order (quickest or nearest first): the straight line on
        #    to the cut pose, self-collision along it, the cloud along the joint move
        solved.sort(key=lambda v: (v[0], v[1]))
        for _, _, off_q, to_offset, cut_v, off_v, variant, hits in solved:
            try:
                line = self.linear_move(off_q, cut_v, "cutter")
            except PlanningError as exc:
                first_reason = first_reason or f"approach line infeasible: {exc}"
                continue
            stride = max(1, len(line.waypoints) // 8)
            if any(self.model.self_collision(w) for w in line.waypoints[::stride]):
                first_reason = first_reason or "approach line in self-collision"
                continue
            if obstacles_m is not None and len(obstacles_m):
                worst = self._joint_move_hits(to_offset, obstacles_m)
                if worst > self.max_hits:
                    first_reason = first_reason or (
                        f"the move to the offset pose hits {worst} points of the cloud"
                    )
                    continue
            approach_s = float(to_offset.duration_s + line.duration_s)
            retreat = self._short_retreat(line.goal, cut_v, obstacles_m)
            return CheckResult(
                True, "", True, cut_v, off_v, approach_s, variant, hits, off_q, retreat
            )
        if not candidate:
            # label the leaf a candidate if the cutter can be placed at all, even colliding
            for _, _, _, r, _ in variants[: self.max_candidate_probes]:
                if self.model.ik(origin, r.as_quat(), "cutter", q, n_random_seeds=0).ok:
                    candidate = True
                    break
        if variants and variants[0][0]:
            least = min(v[2] for v in variants)
            first_reason = first_reason or (
                f"collision: the chamber would sweep at least {least} points of the cloud "
                f"on every one of {len(variants)} approaches"
            )
        return CheckResult(False, first_reason, candidate, None, None, 0.0, None, -1)

    def _short_retreat(
        self, cut_q: np.ndarray, cut: Pose, obstacles_m: np.ndarray | None
    ) -> Pose | None:
        """The pose `retreat_back_m` back along the approach from the cut pose, if the line
        there is feasible and the joint move from there home keeps the chamber clear of the
        cloud (the target leaf, in the chamber by then, is not in it) and the arm clear of
        itself; else None (the way back is the line to the offset pose)."""
        if self.retreat_back_m <= 0:
            return None
        r = Rotation.from_quat(cut.quat_array()).as_matrix()
        back = Pose.from_arrays(
            cut.position_array() - self.retreat_back_m * r[:, 2], cut.quat_array()
        )
        try:
            line = self.linear_move(cut_q, back, "cutter")
        except PlanningError:
            return None
        home = self.joint_move(line.goal, self.model.home_q)
        ts = np.linspace(0.0, home.duration_s, 12)
        if any(self.model.self_collision(home.sample(float(t))) for t in ts):
            return None
        blocked = (
            obstacles_m is not None
            and len(obstacles_m) > 0
            and self._joint_move_hits(home, obstacles_m, samples=24) > self.max_hits
        )
        return None if blocked else back

    def capture_room_m(self, local_m: np.ndarray) -> float:
        """How far the points (in a chamber's frame) stay inside its sides and bottom (the
        least of them; negative: out). The opening's side is left to the cut plan."""
        b = self.box
        return float(
            min(
                b.width_m / 2 - np.abs(local_m[:, 0]).max(),
                b.height_m / 2 - np.abs(local_m[:, 1]).max(),
                b.depth_m + local_m[:, 2].min(),
            )
        )

    def _quicker_flip(
        self, q: np.ndarray, goal: np.ndarray
    ) -> tuple[np.ndarray, bool, JointTrajectory]:
        """(joints, flipped, the joint move from `q` there): `goal`, or `goal` with the last
        joint half a turn round if the move there is quicker. The chamber is symmetric about
        its axis, which is the last joint's (its clearance is the same either way); the
        approach line, planned after, checks the flipped arm for self-collision."""
        move = self.joint_move(q, goal)
        other = goal.copy()
        other[5] += np.pi
        other = self.model.wrap_to_seed(other, q)
        if not self.model.within_limits(other) or self.model.self_collision(other):
            return goal, False, move
        move_other = self.joint_move(q, other)
        if move_other.duration_s < move.duration_s - 1e-3:
            return other, True, move_other
        return goal, False, move

    def _swept_reach_m(self, travel_m: float) -> float:
        """The radius about the cut pose's origin that holds the whole swept chamber."""
        m, b = self.margin_m, self.box
        along = b.depth_m + b.body_depth_m + travel_m + m
        return float(np.sqrt((b.width_m / 2 + m) ** 2 + (b.height_m / 2 + m) ** 2 + along**2))

    def _joint_move_hits(self, trajectory, obstacles_m: np.ndarray, samples: int = 12) -> int:
        """The most cloud points the chamber holds at any pose of the joint move, tested
        every `move_check_step_s` (`samples` poses at least)."""
        samples = max(samples, math.ceil(trajectory.duration_s / self.move_check_step_s) + 1)
        ts = np.linspace(0.0, trajectory.duration_s, samples)
        poses = [self.model.fk(trajectory.sample(float(t)), "cutter") for t in ts]
        positions = np.array([p.position for p in poses])
        rotations = np.array([p.rotation_matrix() for p in poses])
        return points_in_box_at_poses(obstacles_m, positions, rotations, self.box, self.margin_m)


@dataclass(frozen=True)
class CheckResult:
    viable: bool
    reason: str
    candidate: bool
    cut_pose: Pose | None
    offset_pose: Pose | None
    approach_s: float
    variant_rad: tuple[float, float, float] | None
    cloud_points_in_path: int = 0
    offset_joints_rad: np.ndarray | None = None
    retreat_pose: Pose | None = None

    def detail(self) -> dict[str, object]:
        d: dict[str, object] = {"candidate": self.candidate}
        if self.cloud_points_in_path >= 0:
            d["cloud_points_in_path"] = self.cloud_points_in_path
        if self.variant_rad is not None:
            d["yaw_rad"], d["tilt_rad"], d["flip_rad"] = self.variant_rad
            d["approach_s"] = self.approach_s
        return d


def blade_outline(
    centre_m: np.ndarray,
    quat_xyzw: np.ndarray,
    size_m: Sequence[float],
    stem_m: np.ndarray | None = None,
    samples: int = 12,
    turn_rad: float = 0.0,
) -> np.ndarray:
    """Points of a detected blade in the base frame: the obovate outline (half-width ~
    u^0.8 (1 - u)^0.5 along the midrib, u from the stem point to the tip, widest at
    width / 2) on both faces (+-thickness / 2 along the normal). Without a stem point the
    blade is centred on `centre_m`. With `turn_rad` > 0 also the outline turned that far
    either way in the blade's plane about the stem point (the detected midrib's
    uncertainty: a blade that must fit all three fits a midrib that far off)."""
    if turn_rad > 0:
        base = Rotation.from_quat(quat_xyzw)
        start = (
            np.asarray(stem_m, dtype=float)
            if stem_m is not None
            else np.asarray(centre_m, dtype=float) - base.as_matrix()[:, 0] * size_m[0] / 2
        )
        return np.concatenate(
            [
                blade_outline(
                    centre_m,
                    (base * Rotation.from_rotvec([0, 0, a])).as_quat(),
                    size_m,
                    start,
                    samples,
                )
                for a in (0.0, turn_rad, -turn_rad)
            ]
        )
    rot = Rotation.from_quat(quat_xyzw).as_matrix()
    x, y, z = rot[:, 0], rot[:, 1], rot[:, 2]
    length, width, thickness = (float(v) for v in size_m)
    start = (
        np.asarray(stem_m, dtype=float)
        if stem_m is not None
        else np.asarray(centre_m, dtype=float) - x * length / 2
    )
    u = np.linspace(0.0, 1.0, samples)
    shape = u**0.8 * (1.0 - u) ** 0.5
    half = shape / shape.max() * width / 2
    pts = []
    for side in (-1.0, 1.0):
        for face in (-1.0, 1.0):
            pts.append(
                start
                + np.outer(u * length, x)
                + np.outer(side * half, y)
                + face * thickness / 2 * z
            )
    return np.concatenate(pts)


def approach_variants(
    max_yaw_rad: float = np.radians(25), max_tilt_rad: float = np.radians(8), steps: int = 2
) -> list[tuple[float, float, float]]:
    """(yaw, tilt, flip) triples in order of increasing deviation from the nominal approach.

    Yaw turns the leaf within the chamber's 110 mm plane (a 91 x 48 mm leaf turned 25 deg
    still fits it); tilt lifts the tip out of the 45 mm slot (8 deg lifts a 150 mm leaf's
    tip 21 mm), so it stays small.
    """
    yaws = np.linspace(-max_yaw_rad, max_yaw_rad, 2 * steps + 1)
    tilts = np.linspace(-max_tilt_rad, max_tilt_rad, 2 * steps + 1)
    out = [(float(a), float(b), float(f)) for a in yaws for b in tilts for f in (0.0, np.pi)]
    out.sort(
        key=lambda v: (
            (abs(v[0]) / max(max_yaw_rad, 1e-9)) ** 2
            + (abs(v[1]) / max(max_tilt_rad, 1e-9)) ** 2
            + 0.01 * v[2]
        )
    )
    return out


def turned_approach(r_cut: Rotation, variant: tuple[float, float, float]) -> Rotation:
    """The cut pose's orientation turned by one of `approach_variants`: yaw about its y
    axis (the leaf normal), tilt about its x, flip about its own z."""
    return r_cut * Rotation.from_euler("yxz", list(variant))


def blade_exclusion(
    depth_m: np.ndarray, blade: np.ndarray, margin_px: int, front_m: float, fx_px: float
) -> np.ndarray:
    """The pixels left out of the clearance cloud as blade: `blade` grown by `margin_px`
    (4-connected steps: a blade's rim and flying pixels belong to no segment), less, with
    `front_m` >= 0, the grown pixels nearer than every blade pixel within `margin_px`
    (a square window) by more than `front_m` + 3 sigma (FACTS.md's D435i noise at that
    depth): what lies in front of every blade near it is none of them (a twig across a
    blade's edge), while a rim lies at its blade's depth and flying pixels behind the
    nearest blade (between it and what lies behind)."""
    if margin_px <= 0:
        return blade
    grown = ndimage.binary_dilation(blade, iterations=margin_px)
    if front_m < 0 or not blade.any():
        return grown
    nearest = ndimage.minimum_filter(
        np.where(blade & (depth_m > 0), depth_m, np.inf).astype(np.float32),
        size=2 * margin_px + 1,
        mode="constant",
        cval=np.inf,
    )
    ring = grown & ~blade & (depth_m > 0)
    z_blade = nearest[ring]
    sigma = stereo_sigma_m(z_blade, fx_px)
    front = depth_m[ring] < z_blade - front_m - 3.0 * sigma
    out = grown.copy()
    out.reshape(-1)[np.flatnonzero(ring)[front]] = False
    return out


class CloudCache:
    """The latest depth frame as a voxel-downsampled cloud in the base frame, made on demand
    (only a viability check needs it) and once per frame. The last `keep_frames` frames are
    kept, so perception's blade pixels can be taken out of the very frame they came from."""

    def __init__(
        self,
        voxel_m: float = 0.005,
        stride: int = 2,
        twig_prior_m: float = 0.0,
        keep_frames: int = 32,
        twig_carve_m: float = 0.0,
    ) -> None:
        self.voxel_m = voxel_m
        self.stride = stride
        self.twig_prior_m = twig_prior_m
        # a twig prior point the frame sees more than this beyond is in free space (0: off)
        self.twig_carve_m = twig_carve_m
        self._recent: deque[DepthFrame] = deque(maxlen=keep_frames)
        self._leaves: LeafCandidates | None = None
        self._obstacles: tuple[tuple[int, int], np.ndarray] | None = None
        self.leaf_margin_m = 0.004
        # the target leaf's own box and petiole, left out of its check (exclude_leaf)
        self.target_margin_m = 0.012
        self.target_band_m = 0.01
        # Blade pixels grown by this many pixels (about 1 mm each at 0.4 m) before they are
        # left out: a blade's rim and flying pixels belong to no segment. On the first views
        # of 4 demo scenes (seed 11 on): 0 px left 1 viable leaf of 319, 3 px 14 (the blade
        # boxes 14) while keeping 36 of the 104 cloud points that lay on branches the chamber
        # later hit (the boxes kept 24); 4 px 17 and 30. The service takes
        # arm.blade_margin_px (10: see config/default.toml).
        self.blade_margin_px = 3
        # ... but a pixel of that margin nearer than every blade pixel within the margin
        # by more than this plus 3 sigma of the depth noise stays (a twig in front of a
        # blade's edge; see `blade_exclusion`). < 0: off
        self.blade_front_m = -1.0
        self.use_blade_pixels = True  # False: always the blade boxes
        self._cached: tuple[int, np.ndarray] | None = None
        self._lock = threading.Lock()
        #: how the last obstacles were made: "blade pixels" or "blade boxes" (no mask, or
        #: its frame is gone)
        self.exclusion = ""

    @classmethod
    def from_config(cls, cfg: ArmSection) -> CloudCache:
        """A cache with the `[arm]` section's clearance settings."""
        cache = cls(voxel_m=0.005, twig_prior_m=cfg.twig_prior_m, twig_carve_m=cfg.twig_carve_m)
        cache.use_blade_pixels = cfg.clearance_blades == "pixels"
        cache.blade_margin_px = cfg.blade_margin_px
        cache.blade_front_m = cfg.blade_front_m
        cache.target_margin_m = cfg.target_margin_m
        cache.target_band_m = cfg.target_band_m
        return cache

    def without_target(
        self,
        points_m: np.ndarray,
        leaf_pose: Pose,
        leaf_size_m: Sequence[float],
        stem_m: np.ndarray | None,
        cut: Pose,
    ) -> np.ndarray:
        """`points_m` less the target leaf's own blade and petiole (`exclude_leaf`, with
        this cache's `target_margin_m` and `target_band_m`): what its check tests."""
        return exclude_leaf(
            points_m,
            leaf_pose.position_array(),
            leaf_pose.quat_array(),
            tuple(leaf_size_m),
            stem_m,
            cut.position_array(),
            margin_m=self.target_margin_m,
            band_m=self.target_band_m,
        )

    def set_frame(self, frame: DepthFrame) -> None:
        with self._lock:
            self._recent.append(frame)

    def _frame_of(self, seq: int) -> DepthFrame | None:
        with self._lock:
            return next((f for f in reversed(self._recent) if f.header.seq == seq), None)

    def set_leaves(self, candidates: LeafCandidates) -> None:
        with self._lock:
            self._leaves = candidates

    def obstacles(self) -> np.ndarray | None:
        """The cloud less every blade perception found: leaves are soft (the chamber pushes
        them aside); what is left (branches, petioles, what perception could not explain)
        is what the chamber must not touch. With perception's blade pixels (and their frame
        still here), exactly those pixels are left out; else each blade's box is, which
        also hides the branches that pass through it."""
        with self._lock:
            leaves = self._leaves
        if self.use_blade_pixels and leaves is not None and leaves.blade_mask_bits is not None:
            frame = self._frame_of(leaves.frame_seq)
            if frame is not None:
                key = (-1 - frame.header.seq, leaves.header.seq)
                if self._obstacles is not None and self._obstacles[0] == key:
                    return self._obstacles[1]
                depth = frame.depth.to_numpy()
                try:
                    blade = leaves.blade_mask_bits.to_mask(depth.shape)
                except ValueError as exc:
                    log.warning("blade mask of frame %d ignored: %s", frame.header.seq, exc)
                else:
                    depth_m = depth.astype(np.float32) * frame.depth_scale_m
                    blade = blade_exclusion(depth_m, blade, self.blade_margin_px,
                                            self.blade_front_m, frame.intrinsics.fx)  # fmt: skip
                    points = self._cloud(frame, keep=~blade)
                    self._obstacles = (key, points)
                    self.exclusion = "blade pixels"
                    return points
        points = self.points()
        if points is None or leaves is None:
            return points
        key = (self._cached[0] if self._cached else -1, leaves.header.seq)
        if self._obstacles is not None and self._obstacles[0] == key:
            return self._obstacles[1]
        if (
            self.use_blade_pixels
            and self.exclusion != "blade boxes"
            and leaves.blade_mask_bits is not None
        ):
            log.info(
                "clearance: blade pixels of frame %d not usable (frame gone or pixels off): "
                "leaving out blade boxes",
                leaves.frame_seq,
            )
        self.exclusion = "blade boxes"
        for c in leaves.candidates:
            points = exclude_leaf(
                points,
                c.pose_base.position_array(),
                c.pose_base.quat_array(),
                c.size_m,
                None,
                c.pose_base.position_array(),
                margin_m=self.leaf_margin_m,
            )
        self._obstacles = (key, points)
        return points

    def twig_points(self, target_stem_m: np.ndarray | None, weight: int) -> np.ndarray:
        """Points standing for the twig each detected leaf hangs on (none for the target):
        from 6 mm to `twig_prior_m` beyond its stem point along -midrib, every 4 mm, each
        `weight` times so that one of them inside the chamber is a collision. With
        `twig_carve_m` > 0, a point is dropped where the leaves' frame sees more than that
        beyond it: the camera looked through free space there, so no twig is there. A point
        behind a nearer surface, outside the image or on an invalid pixel stays."""
        with self._lock:
            leaves = self._leaves
        if leaves is None or self.twig_prior_m <= 0:
            return np.zeros((0, 3))
        steps = np.arange(TWIG_START_M, self.twig_prior_m + 1e-9, TWIG_STEP_M)
        out = []
        for c in leaves.candidates:
            if c.stem_base is None:
                continue
            stem = np.asarray(c.stem_base, dtype=float)
            if target_stem_m is not None and np.linalg.norm(stem - target_stem_m) < TWIG_SAME_M:
                continue
            axis = Rotation.from_quat(c.pose_base.quat_array()).as_matrix()[:, 0]
            out.append(stem - steps[:, None] * axis)
        if not out:
            return np.zeros((0, 3))
        points = np.vstack(out)
        if self.twig_carve_m > 0:
            frame = self._frame_of(leaves.frame_seq)
            if frame is not None:
                points = points[~self._seen_through(frame, points, self.twig_carve_m)]
        return np.repeat(points, weight, axis=0)

    @staticmethod
    def _seen_through(frame: DepthFrame, points_m: np.ndarray, beyond_m: float) -> np.ndarray:
        """Per point (base frame): whether `frame` sees a surface more than `beyond_m`
        farther than it along its pixel's ray (so the point lies in free space)."""
        pose = frame.camera_pose
        local = Rotation.from_quat(pose.quat_array()).inv().apply(points_m - pose.position_array())
        k = frame.intrinsics
        z = local[:, 2]
        ahead = z > 1e-6
        zs = np.where(ahead, z, 1.0)
        u = np.round(k.fx * local[:, 0] / zs + k.cx)
        v = np.round(k.fy * local[:, 1] / zs + k.cy)
        inside = ahead & (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
        seen_m = np.zeros(len(points_m))
        depth = frame.depth.to_numpy()
        rows, cols = v[inside].astype(np.intp), u[inside].astype(np.intp)
        seen_m[inside] = depth[rows, cols] * frame.depth_scale_m
        return inside & (seen_m > 0) & (seen_m > z + beyond_m)

    def points(self) -> np.ndarray | None:
        with self._lock:
            frame = self._recent[-1] if self._recent else None
        if frame is None:
            return None
        if self._cached is not None and self._cached[0] == frame.header.seq:
            return self._cached[1]
        points = self._cloud(frame)
        self._cached = (frame.header.seq, points)
        return points

    def _cloud(self, frame: DepthFrame, keep: np.ndarray | None = None) -> np.ndarray:
        """The frame's valid pixels (where `keep`, if given) every `stride`, in the base
        frame, one point per voxel."""
        s = self.stride
        depth = frame.depth.to_numpy()[::s, ::s].astype(np.float32) * frame.depth_scale_m
        k = frame.intrinsics
        valid = depth > 0
        if keep is not None:
            valid &= keep[::s, ::s]
        v, u = np.nonzero(valid)
        z = depth[v, u]
        x = (u * s - k.cx) * z / k.fx
        y = (v * s - k.cy) * z / k.fy
        cam = np.column_stack([x, y, z]).astype(np.float64)
        pose = frame.camera_pose
        base = Rotation.from_quat(pose.quat_array()).apply(cam) + pose.position_array()
        return voxel_downsample(base, self.voxel_m)


def check_leaf(
    planner: Planner,
    cloud: CloudCache,
    q: np.ndarray,
    cut: Pose,
    offset: Pose | None,
    leaf_pose: Pose | None,
    leaf_size_m: Sequence[float] | None,
    stem_m: Sequence[float] | None,
) -> CheckResult:
    """The viability check the arm serves: the latest cloud less the detected blades and
    this leaf's own blade and petiole, plus the twigs the other leaves hang on, and (given
    the leaf) its blade's outline that the chamber must hold."""
    stem = None if stem_m is None else np.asarray(stem_m, dtype=float)
    leaf = leaf_pose is not None and bool(leaf_size_m)
    obstacles = cloud.obstacles()
    if obstacles is not None and leaf:
        obstacles = cloud.without_target(obstacles, leaf_pose, leaf_size_m, stem, cut)  # type: ignore[arg-type]
    if obstacles is not None:
        twigs = cloud.twig_points(stem, planner.max_hits + 1)
        obstacles = np.vstack([obstacles, twigs]) if len(twigs) else obstacles
    blade = None
    if leaf:
        blade = blade_outline(
            leaf_pose.position_array(),  # type: ignore[union-attr]
            leaf_pose.quat_array(),  # type: ignore[union-attr]
            leaf_size_m,  # type: ignore[arg-type]
            stem,
            turn_rad=planner.capture_turn_rad,
        )
    return planner.check(q, cut, offset, obstacles, blade)


def run(ctx: ServiceContext) -> None:
    from leafbot.services.world.layout import arm_model

    cfg = ctx.config.arm
    model = arm_model(ctx.config)
    planner = Planner.from_config(model, cfg)
    sim: ArmBackend = SimArm(model.home_q)
    lock = threading.Lock()
    pub = ctx.bus.publisher(keys.ARM_STATE)
    clock = ctx.clock
    heartbeat = Heartbeat(cfg.orchestrator_timeout_s)

    def reply(cmd: ArmCommand, ok: bool, reason: str = "", **kw) -> ArmReply:
        if not ok:
            log.info("rejected %s %s: %s", cmd.kind, cmd.command_id, reason)
        return ArmReply(
            header=pub.header("base"), command_id=cmd.command_id, accepted=ok, reason=reason, **kw
        )

    cloud = CloudCache.from_config(cfg)
    # the motions last started, by id (kind, planned s): one sent again with its id and
    # kind is answered as the first was, and nothing starts twice
    started: RecentAnswers[tuple[str, float]] = RecentAnswers()
    # the checks last answered, by id: one sent again (its reply lost, or late) gets the
    # first answer, waiting for it if it is still being worked out. Checks take their own
    # lock, which motions and stops do not take.
    checks: RecentAnswers[ArmReply] = RecentAnswers()
    check_lock = threading.Lock()

    def handle(cmd: ArmCommand) -> ArmReply:
        if cmd.kind == "check":
            with check_lock:
                first_answer = checks.get(cmd.command_id)
                if first_answer is not None:
                    log.info("check %s again: answered as before", cmd.command_id)
                    return first_answer
                with lock:
                    q = sim.step(clock.robot_s()).joints_rad
                answer = check(cmd, q)
                checks.put(cmd.command_id, answer)
                return answer
        with lock:
            now = clock.robot_s()
            q = sim.step(now).joints_rad
            if cmd.kind == "stop":
                sim.stop(now)
                return reply(cmd, True)
            first = started.get(cmd.command_id)
            if first is not None and first[0] == cmd.kind:
                log.info("%s %s again: answered as before", cmd.kind, cmd.command_id)
                return reply(cmd, True, planned_duration_s=first[1])
            if sim.moving:
                return reply(cmd, False, f"busy with {sim.command_id}")
            try:
                if cmd.kind == "home":
                    traj = planner.joint_move(q, model.home_q)
                elif cmd.kind == "move_joints":
                    if cmd.joints_rad is None or len(cmd.joints_rad) != 6:
                        return reply(cmd, False, "move_joints needs 6 joint angles (rad)")
                    traj = planner.joint_move(q, np.asarray(cmd.joints_rad, dtype=float))
                elif cmd.kind in ("move_pose", "move_linear"):
                    if cmd.pose is None:
                        return reply(cmd, False, f"{cmd.kind} needs a pose")
                    move = planner.pose_move if cmd.kind == "move_pose" else planner.linear_move
                    traj = move(q, cmd.pose, cmd.frame)
                else:
                    return reply(cmd, False, f"unknown command {cmd.kind}")
            except ArmError as exc:
                return reply(cmd, False, str(exc))
            ok, why = sim.start(traj, cmd.command_id, now)
            if ok:
                started.put(cmd.command_id, (cmd.kind, float(traj.duration_s)))
                heartbeat.motion_started(cmd.header.source, time.monotonic())
            return reply(cmd, ok, why, planned_duration_s=float(traj.duration_s))

    def check(cmd: ArmCommand, q: np.ndarray) -> ArmReply:
        if cmd.pose is None:
            return reply(cmd, False, "check needs a cut pose")
        try:
            res = check_leaf(
                planner,
                cloud,
                q,
                cmd.pose,
                cmd.offset_pose,
                cmd.leaf_pose,
                cmd.leaf_size_m,
                cmd.stem_m,
            )
        except ArmError as exc:
            return reply(cmd, False, str(exc))
        return reply(
            cmd,
            True,
            res.reason,
            viable=res.viable,
            detail=res.detail(),
            cut_pose=res.cut_pose,
            offset_pose=res.offset_pose,
            offset_joints_rad=(
                None if res.offset_joints_rad is None else [float(v) for v in res.offset_joints_rad]
            ),
            retreat_pose=res.retreat_pose,
        )

    def publish() -> None:
        with lock:
            now = clock.robot_s()
            snap = sim.step(now)
            why = heartbeat.overdue(snap.moving, time.monotonic())
            if why:
                log.warning("%s (command %s)", why, snap.command_id)
                sim.stop(now, why)
                snap = sim.step(now)
        tool = model.fk(snap.joints_rad, "cutter")
        pub.put(
            ArmState(
                header=pub.header("base"),
                joints_rad=[float(v) for v in snap.joints_rad],
                tool_pose=Pose.from_arrays(tool.position, tool.quat_xyzw),
                moving=snap.moving,
                command_id=snap.command_id,
                phase=snap.phase,  # type: ignore[arg-type]
                fault_reason=snap.fault_reason,
                robot_time_s=clock.robot_s(),
                speed_preset=cfg.speed,
            )
        )

    ctx.bus.serve(keys.ARM_CMD, ArmCommand, handle)
    ctx.bus.subscribe(keys.CAMERA_DEPTH, DepthFrame, cloud.set_frame)
    ctx.bus.subscribe(keys.PERCEPTION_CANDIDATES, LeafCandidates, cloud.set_leaves)
    ctx.bus.subscribe(
        keys.ORCHESTRATOR_STATE, OrchestratorState, lambda _m: heartbeat.beat(time.monotonic())
    )
    ctx.bus.declare_alive()
    log.info("arm ready (sim %s, speed %s)", cfg.variant, cfg.speed)

    def on_state_failure(exc: Exception) -> None:
        # nobody sees a moving arm whose states do not go out: stop it
        with lock:
            if sim.moving:
                log.warning("the arm's state loop failed (%s): stopping the arm", exc)
                sim.stop(clock.robot_s())

    RateLoop(cfg.state_rate_hz, ctx.stop, give_up_s=1.0, on_failure=on_state_failure).run(publish)
