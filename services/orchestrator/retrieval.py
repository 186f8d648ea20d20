"""Retrieval geometry and the candidate queue: pure functions over candidates and poses.

A leaf is captured by sliding the cutter's chamber over it tip first, along its midrib, so
that at the cut the blade (across the chamber opening) crosses the petiole just outside the
blade. The cutter frame's z is the approach direction (tip -> stem), its x lies along the
leaf's width (the opening's 110 mm side).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from leafbot.schemas import LeafCandidate, Pose

LABELS = ("potential", "candidate", "viable")


@dataclass(frozen=True)
class RetrievalPlan:
    cut_pose: Pose
    offset_pose: Pose
    stem_m: tuple[float, float, float]
    stem_estimated: bool  # True when perception gave no stem point


def plan_retrieval(
    candidate: LeafCandidate, petiole_margin_m: float = 0.006, offset_beyond_tip_m: float = 0.015
) -> RetrievalPlan:
    """The cut pose (blade across the petiole) and the offset pose one leaf length back
    from the leaf's centre (the paper's), or with `offset_beyond_tip_m` > 0 the chamber's
    opening that far beyond the detected tip."""
    pose = candidate.pose_base
    rot = Rotation.from_quat(pose.quat_array()).as_matrix()
    x_leaf, y_leaf = rot[:, 0], rot[:, 1]
    length_m = float(candidate.size_m[0])
    centre = pose.position_array()
    if candidate.stem_base is not None:
        stem = np.asarray(candidate.stem_base, dtype=float)
        estimated = False
    else:
        stem = centre - x_leaf * length_m / 2.0
        estimated = True
    z_t = -x_leaf
    x_t = y_leaf
    y_t = np.cross(z_t, x_t)
    r_tool = np.column_stack([x_t, y_t, z_t])
    quat = Rotation.from_matrix(r_tool).as_quat()
    cut_origin = stem + z_t * petiole_margin_m
    # along the approach, back from the leaf's centre: one leaf length (the paper's), or
    # half a length and `offset_beyond_tip_m` (the chamber's opening that far past the tip)
    back_m = length_m if offset_beyond_tip_m <= 0 else length_m / 2.0 + offset_beyond_tip_m
    offset_origin = centre - z_t * back_m
    return RetrievalPlan(
        cut_pose=Pose.from_arrays(cut_origin, quat),
        offset_pose=Pose.from_arrays(offset_origin, quat),
        stem_m=(float(stem[0]), float(stem[1]), float(stem[2])),
        stem_estimated=estimated,
    )


@dataclass
class Target:
    """One leaf in the queue, with what the robot has learnt about it so far."""

    candidate: LeafCandidate
    plan: RetrievalPlan
    label: str = "potential"
    reason: str = ""
    tried: bool = False
    checked: bool = False
    # the frame of the view the arm's check saw (its candidates' frame_seq; -1: none)
    checked_frame: int = -1
    detail: dict[str, object] = field(default_factory=dict)
    # reachable, but partly hidden: tried only while the trial has no leaf (`promote_hidden`)
    hidden_fallback: bool = False
    # what the arm's check chose: the joints of the offset pose it validated (the joint move
    # there from home included); `planned_from` is the plan the check started from
    offset_joints_rad: tuple[float, ...] | None = None
    planned_from: RetrievalPlan | None = None
    # ... and the pose a short line back reaches, from which the move home is clear
    retreat_pose: Pose | None = None

    @property
    def promoted(self) -> bool:
        """Viable only as the fallback for a partly hidden leaf (`promote_hidden`)."""
        return self.hidden_fallback and self.label == "viable"

    @property
    def selectable(self) -> bool:
        """Not tried yet, and viable (or not checked yet)."""
        return not self.tried and (self.label == "viable" or not self.checked)

    @property
    def position(self) -> np.ndarray:
        return self.candidate.pose_base.position_array()


def same_leaf(
    a: LeafCandidate,
    b: LeafCandidate,
    tolerance_m: float = 0.02,
    max_normal_deg: float | None = None,
    max_length_ratio: float | None = None,
) -> bool:
    """Whether two detections (maybe from different frames) are the same leaf: centres
    within `tolerance_m`, and (where given) normals within `max_normal_deg` and lengths
    within a factor `max_length_ratio` (in a dense canopy a neighbour is often that close)."""
    da = a.pose_base.position_array() - b.pose_base.position_array()
    if np.linalg.norm(da) > tolerance_m:
        return False
    if max_normal_deg is not None:
        na = Rotation.from_quat(a.pose_base.quat_array()).as_matrix()[:, 2]
        nb = Rotation.from_quat(b.pose_base.quat_array()).as_matrix()[:, 2]
        if np.degrees(np.arccos(np.clip(abs(float(na @ nb)), -1.0, 1.0))) > max_normal_deg:
            return False
    if max_length_ratio is not None:
        la, lb = max(a.size_m[0], 1e-6), max(b.size_m[0], 1e-6)
        if max(la, lb) / min(la, lb) > max_length_ratio:
            return False
    return True


def same_plan(
    a: RetrievalPlan, b: RetrievalPlan, stem_tol_m: float = 0.008, axis_tol_deg: float = 15.0
) -> bool:
    """Whether two views of a leaf ask for the same retrieval: the stem point within
    `stem_tol_m` and the approach axis within `axis_tol_deg`."""
    if np.linalg.norm(np.subtract(a.stem_m, b.stem_m)) > stem_tol_m:
        return False
    za = Rotation.from_quat(a.cut_pose.quat_array()).as_matrix()[:, 2]
    zb = Rotation.from_quat(b.cut_pose.quat_array()).as_matrix()[:, 2]
    return float(np.degrees(np.arccos(np.clip(za @ zb, -1.0, 1.0)))) <= axis_tol_deg


# Why a checked leaf is not viable, by the start of its reason (the size and outline
# filters' and the arm check's wording); anything else is "other".
REASON_KINDS = (
    ("is shorter than", "too small"),
    ("long does not fit the chamber", "too long"),
    ("partly hidden", "partly hidden"),
    ("stem end unsure", "stem end unsure"),
    ("the leaf does not fit the chamber", "does not fit the chamber turned"),
    ("cut pose unreachable", "cut pose unreachable"),
    ("offset pose unreachable", "offset pose unreachable"),
    ("approach line infeasible", "approach line infeasible"),
    ("approach line in self-collision", "approach line in self-collision"),
    ("the move to the offset pose hits", "move to the offset pose blocked"),
    ("collision: the chamber would sweep", "approach blocked"),
    ("unreachable", "unreachable"),
)


def reason_kind(reason: str) -> str:
    for text, kind in REASON_KINDS:
        if text in reason:
            return kind
    return "other"


def outline_ok(candidate: LeafCandidate, max_hidden: float) -> tuple[bool, str]:
    """Whether the leaf was seen whole enough to be retrieved: at most `max_hidden` of its
    outline runs along nearer surfaces (perception's `hidden_outline`; unmeasured passes).
    A leaf that goes on under another is longer, turned otherwise or stemmed elsewhere than
    it looks, and its blade does not end up in the chamber."""
    hidden = candidate.hidden_outline
    if hidden is None or hidden <= max_hidden:
        return True, ""
    return False, (
        f"partly hidden: {hidden * 100:.1f} % of its outline runs along nearer surfaces "
        f"(at most {max_hidden * 100:.1f} %)"
    )


def reachable_verdict(
    candidate: LeafCandidate, max_hidden: float, fallback_hidden: float, min_confidence: float
) -> tuple[bool, str, bool]:
    """For a leaf the arm's check found reachable: (viable, why not, a fallback). Not viable
    when seen only in part (`outline_ok` with `max_hidden`) or unsure of its stem end
    (`stem_ok`); a partly hidden one with a sure stem end and at most `fallback_hidden` of
    its outline hidden is a fallback: tried while a trial has no leaf yet."""
    whole, hidden_why = outline_ok(candidate, max_hidden)
    sure, unsure_why = stem_ok(candidate, min_confidence)
    if not whole:
        return False, hidden_why, sure and outline_ok(candidate, fallback_hidden)[0]
    if not sure:
        return False, unsure_why, False
    return True, "", False


def stem_ok(candidate: LeafCandidate, min_confidence: float) -> tuple[bool, str]:
    """Whether perception is sure enough which end is the stem (its `stem_confidence`, the
    chance that the midrib points the right way): a leaf approached from the wrong end, or
    cut at a stem point inside its blade, is not captured."""
    if candidate.stem_confidence >= min_confidence:
        return True, ""
    return False, (
        f"stem end unsure: {candidate.stem_confidence:.2f} that it is the right end "
        f"(at least {min_confidence:.2f})"
    )


def size_ok(candidate: LeafCandidate, min_length_m: float, max_length_m: float) -> tuple[bool, str]:
    length = candidate.size_m[0]
    if length < min_length_m:
        return (
            False,
            f"leaf {length * 1000:.0f} mm long is shorter than {min_length_m * 1000:.0f} mm",
        )
    if length > max_length_m:
        return False, (
            f"leaf {length * 1000:.0f} mm long does not fit the chamber "
            f"(max {max_length_m * 1000:.0f} mm)"
        )
    return True, ""


# A detection shorter than this is most likely part of a leaf: on the tuning scenes (seeds 0-11
# indoor) the midrib was within 20 deg of the truth for 31 % of detections in the shortest
# quarter (< 55 mm) and 78 % in the longest (> 94 mm); the avocado's mean length is 91 mm.
FULL_LENGTH_M = 0.09


def rank_key(target: Target, home_position_m: np.ndarray) -> tuple[float, ...]:
    """Best first: higher confidence times how complete the leaf looks (its detected length
    up to `FULL_LENGTH_M`; a leaf's size beyond what the chamber takes is no viable leaf at
    all: `size_ok`), in steps of 0.1; then, where the arm has checked it, more clearance
    (fewer points of the cloud in the chamber's path) and quicker to reach (the chosen
    approach's robot seconds); then nearer the cutter's home position. A leaf not checked
    yet ranks as one with a clear path of unknown time (it is checked when it comes up)."""
    dist = float(np.linalg.norm(target.position - home_position_m))
    complete = min(1.0, float(target.candidate.size_m[0]) / FULL_LENGTH_M)
    in_path = target.detail.get("cloud_points_in_path", 0) if target.checked else 0
    reach_s = target.detail.get("approach_s", math.inf) if target.checked else math.inf
    return (
        -round(float(target.candidate.score) * complete, 1),
        float(in_path),  # type: ignore[arg-type]
        float(reach_s),  # type: ignore[arg-type]
        dist,
    )


class CandidateQueue:
    """The leaves perception found, labelled and ranked; refreshed after every attempt.

    `refresh()` takes a new perception: leaves seen before keep their labels (matched by
    position), leaves that vanished or moved are dropped, new leaves join as potential.
    The trial's statistics count the leaves of its first perception, as the paper counted
    the leaves of the one cloud each trial took (later views find the same leaves again
    with other ids and slightly other poses, and would count them twice), plus any leaf a
    later view found that the robot then attempted.
    """

    def __init__(
        self,
        petiole_margin_m: float = 0.006,
        match_tolerance_m: float = 0.02,
        offset_beyond_tip_m: float = 0.015,
    ) -> None:
        self.petiole_margin_m = petiole_margin_m
        self.offset_beyond_tip_m = offset_beyond_tip_m
        self.match_tolerance_m = match_tolerance_m
        # the same view again: a leaf still there is seen within noise of where it was
        self.verify_tolerance_m = min(match_tolerance_m, 0.012)
        self.targets: list[Target] = []
        self.seen: list[Target] = []  # every distinct leaf of this trial
        self.counted: list[Target] | None = None  # the first perception's leaves

    def refresh(self, candidates: list[LeafCandidate]) -> None:
        fresh: list[Target] = []
        matched = self._match_all(candidates)
        for c, prior in zip(candidates, matched, strict=True):
            if prior is not None:
                prior.candidate = c
                plan = plan_retrieval(c, self.petiole_margin_m, self.offset_beyond_tip_m)
                if not prior.checked:
                    prior.plan = plan
                elif not prior.tried and not same_plan(prior.planned_from or prior.plan, plan):
                    # seen otherwise now (another stem point or midrib): what the arm checked
                    # is not this leaf's retrieval any more; check it again when it comes up
                    prior.plan, prior.checked, prior.label, prior.reason = (
                        plan,
                        False,
                        "potential",
                        "",
                    )
                    prior.offset_joints_rad = prior.planned_from = prior.retreat_pose = None
                    prior.hidden_fallback = False
                # else: keep the approach the arm searched for and validated (a leaf already
                # tried keeps its plan and label: it is not chosen again, and counts as it was)
                fresh.append(prior)
            else:
                plan = plan_retrieval(c, self.petiole_margin_m, self.offset_beyond_tip_m)
                t = Target(candidate=c, plan=plan)
                fresh.append(t)
                self.seen.append(t)
        if self.counted is None:
            self.counted = list(fresh)
        self.targets = fresh

    def _match_all(self, candidates: list[LeafCandidate]) -> list[Target | None]:
        """Each detection's leaf seen before (or None: a new one), one to one: the
        nearest pairs within `match_tolerance_m` first, the latest view's leaves before
        older ones. Two leaves of one view are two leaves however close they lie: neither
        takes the other's place, and a leaf seen before is one detection's at most."""
        out: list[Target | None] = [None] * len(candidates)
        if not candidates:
            return out
        pos = np.array([c.pose_base.position_array() for c in candidates])
        taken: set[int] = set()
        latest = {id(t) for t in self.targets}
        for pool in (self.targets, [t for t in self.seen if id(t) not in latest]):
            if not pool:
                continue
            known = np.array([t.position for t in pool])
            d = np.linalg.norm(pos[:, None, :] - known[None, :, :], axis=2)
            order = np.unravel_index(np.argsort(d, axis=None, kind="stable"), d.shape)
            for i, j in zip(*order, strict=True):
                if d[i, j] > self.match_tolerance_m:
                    break
                if out[i] is None and id(pool[j]) not in taken:
                    out[i] = pool[j]
                    taken.add(id(pool[j]))
        return out

    def next(self, home_position_m: np.ndarray) -> Target | None:
        """The best untried target; viable ones first (unchecked ones count as maybe viable)."""
        untried = [
            t for t in self.targets if not t.tried and (t.label == "viable" or not t.checked)
        ]
        if not untried:
            return None
        untried.sort(key=lambda t: rank_key(t, home_position_m))
        target = untried[0]
        target.tried = True
        return target

    def attempting(self, target: Target) -> None:
        """The robot goes for `target` (the arm's check found it viable): a leaf of a later
        view counts from now on, so that captured <= viable holds. A leaf only selected,
        which the check then found not viable, does not."""
        if self.counted is not None and target not in self.counted:
            self.counted.append(target)

    def promote_hidden(self) -> int:
        """Label viable every untried leaf of the latest view that the arm's check found
        reachable but that was seen only in part (`Target.hidden_fallback`; its reason
        stays, for `demote_hidden`); how many."""
        n = 0
        for t in self.targets:
            if t.hidden_fallback and not t.tried and t.label != "viable":
                t.label = "viable"
                n += 1
        return n

    def demote_hidden(self) -> int:
        """Undo `promote_hidden` for the leaves not tried yet (the trial has its leaf now):
        candidates again, with their reason; how many."""
        n = 0
        for t in self.seen:
            if t.promoted and not t.tried:
                t.label = "candidate"
                n += 1
        return n

    def still_there(self, seen_before: LeafCandidate) -> bool:
        """Whether the latest view still shows a leaf seen before: a detection at its place,
        facing the same way, of about its length (a neighbour at the same place is not it)."""
        return any(
            same_leaf(t.candidate, seen_before, self.verify_tolerance_m, 25.0, 1.3)
            for t in self.targets
        )

    def counts(self) -> dict[str, int]:
        counted = self.counted or []
        potential = len(counted)
        candidate = sum(1 for t in counted if t.label in ("candidate", "viable"))
        viable = sum(1 for t in counted if t.label == "viable")
        return {"potential": potential, "candidate": candidate, "viable": viable}

    def not_viable(self) -> dict[str, int]:
        """Why the leaves of the first view that were checked are not viable, by kind."""
        out: dict[str, int] = {}
        for t in self.counted or []:
            if t.checked and t.label != "viable":
                kind = reason_kind(t.reason)
                out[kind] = out.get(kind, 0) + 1
        return dict(sorted(out.items(), key=lambda kv: -kv[1]))

    def __len__(self) -> int:
        return sum(
            1 for t in self.targets if not t.tried and (t.label == "viable" or not t.checked)
        )
