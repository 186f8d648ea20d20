import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from leafbot.services.world.canopy import Branch, Canopy, build_leaf, generate_canopy
from leafbot.services.world.errors import InvalidParameterError, UnknownLeafError
from leafbot.services.world.judge import ideal_cut_pose, judge_cut


def _header():
    from leafbot.schemas import Header

    return Header(stamp_ns=0, seq=1, frame_id="base", source="t")


def _world():
    """The world service's core on the default scene, without a bus."""
    import threading
    from types import SimpleNamespace

    from leafbot import config
    from leafbot.services.world.service import World

    return World(SimpleNamespace(config=config.load(), stop=threading.Event()))


class _Pub:
    """A publisher that keeps what is put on it."""

    def __init__(self) -> None:
        self.sent: list = []

    def header(self, frame_id: str = ""):
        return _header()

    def put(self, msg) -> None:
        self.sent.append(msg)


def _cutter(count: int):
    """An armed cutter's status after `count` cuts."""
    from leafbot.schemas import CutterStatus

    return CutterStatus(header=_header(), state="ARMED", armed=True, switch_armed=True,
                        gate_pulse_us=1500, gates_closed=count > 0, cut_count=count)  # fmt: skip


def _one_leaf_canopy(branches=()):
    # Leaf in the x-y plane facing +z (the robot), midrib along +x, petiole 20 mm.
    leaf = build_leaf(
        0, "avocado", petiole_base_m=(0.48, 0.0, 0.5), petiole_direction=(1.0, 0.0, 0.0),
        petiole_length_m=0.020, axis=(1.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0),
        length_m=0.10, width_m=0.05, bend_sag_ratio=0.04, cup_edge_slope_rad=0.3,
    )  # fmt: skip
    return Canopy(0, "avocado", np.array([0.55, 0.0, 0.5]), np.array([0.0, 0.0, 1.0]),
                  (leaf,), tuple(branches))  # fmt: skip


def _shift_into_blade(leaf, position, quat, into_m):
    along = np.dot(leaf.blade_start_m - position, leaf.axis) + into_m
    return position + along * leaf.axis, quat


def test_ideal_pose_is_a_clean_cut_at_the_margin():
    canopy = _one_leaf_canopy()
    leaf = canopy.leaves[0]
    p, q = ideal_cut_pose(leaf)
    rot = Rotation.from_quat(q).as_matrix()
    np.testing.assert_allclose(rot[:, 2], -leaf.axis, atol=1e-9)
    np.testing.assert_allclose(rot[:, 0], leaf.width_direction, atol=1e-9)
    j = judge_cut(canopy, [0], p, q)
    assert j.target_id == 0
    assert j.category == "clean"
    assert j.cut_distance_from_stem_m == pytest.approx(-0.008, abs=1e-4)
    assert j.captured_ids == (0,) and j.severed_ids == (0,)
    assert j.collateral_ids == () and not j.collision


def test_shift_into_the_blade_gives_near_miss_then_middle():
    canopy = _one_leaf_canopy()
    leaf = canopy.leaves[0]
    p, q = _shift_into_blade(leaf, *ideal_cut_pose(leaf), 0.012)
    j = judge_cut(canopy, [0], p, q)
    assert j.category == "near_miss"
    assert 0.012 <= j.cut_distance_from_stem_m < 0.014  # the arc is a bit longer than the chord
    assert j.severed_ids == (0,) and j.captured_ids == ()
    p, q = _shift_into_blade(leaf, *ideal_cut_pose(leaf), 0.05)
    j = judge_cut(canopy, [0], p, q)
    assert j.category == "middle"
    assert j.cut_distance_from_stem_m > 0.02


def test_petiole_cut_outside_the_clean_window_is_a_near_miss():
    canopy = _one_leaf_canopy()
    leaf = canopy.leaves[0]
    p, q = ideal_cut_pose(leaf, petiole_margin_m=0.001)
    assert judge_cut(canopy, [0], p, q).category == "near_miss"


def test_far_away_is_a_miss_with_nothing_captured():
    canopy = _one_leaf_canopy()
    j = judge_cut(canopy, [0], (2.0, 2.0, 2.0), (0.0, 0.0, 0.0, 1.0))
    assert j.category == "miss" and j.target_id is None
    assert j.captured_ids == j.severed_ids == j.collateral_ids == ()
    assert j.cut_distance_from_stem_m is None


def test_removed_leaf_is_not_judged():
    canopy = _one_leaf_canopy()
    p, q = ideal_cut_pose(canopy.leaves[0])
    assert judge_cut(canopy, [], p, q).category == "miss"


def test_branch_across_the_swept_box_is_a_collision_and_a_miss():
    # A twig just beyond the chamber's far end at the cut pose, across the approach path.
    twig = Branch(0, np.array([0.70, -0.1, 0.5]), np.array([0.70, 0.1, 0.5]), 0.005)
    canopy = _one_leaf_canopy([twig])
    leaf = canopy.leaves[0]
    p, q = ideal_cut_pose(leaf)
    start = p + 0.2 * leaf.axis  # offset pose: chamber fully beyond the tip
    clear = judge_cut(canopy, [0], p, q)
    assert not clear.collision and clear.category == "clean"
    j = judge_cut(canopy, [0], p, q, swept_cutter_poses=[(start, q), (p, q)])
    assert j.collision and j.collision_branch_ids == (0,)
    assert j.category == "miss" and j.severed_ids == ()
    # The same approach without the twig is clean.
    free = judge_cut(_one_leaf_canopy(), [0], p, q, swept_cutter_poses=[(start, q), (p, q)])
    assert free.category == "clean" and not free.collision


def test_ideal_pose_is_clean_for_most_leaves_of_a_canopy_when_no_branch_is_in_the_way():
    canopy = generate_canopy(5)
    present = canopy.leaf_ids
    clean = free = auto = 0
    for leaf in canopy.leaves[::3]:
        p, q = ideal_cut_pose(leaf)
        j = judge_cut(canopy, present, p, q, target_id=leaf.leaf_id)
        if j.collision:
            continue
        free += 1
        clean += j.category == "clean"
        auto += judge_cut(canopy, present, p, q).target_id == leaf.leaf_id
    assert free >= 15
    assert clean / free >= 0.9
    assert auto / free >= 0.5


def test_bad_inputs_raise_world_errors():
    canopy = _one_leaf_canopy()
    p, q = ideal_cut_pose(canopy.leaves[0])
    with pytest.raises(UnknownLeafError, match="unknown leaf"):
        judge_cut(canopy, [0, 7], p, q)
    with pytest.raises(InvalidParameterError, match="unit quaternion"):
        judge_cut(canopy, [0], p, (0.0, 0.0, 0.0, 2.0))
    with pytest.raises(InvalidParameterError):
        judge_cut(canopy, [0], (0.0, 1.0), q)
    with pytest.raises(InvalidParameterError, match="target_id"):
        judge_cut(canopy, [0], p, q, target_id=3)
    with pytest.raises(InvalidParameterError, match="petiole_margin_m"):
        ideal_cut_pose(canopy.leaves[0], petiole_margin_m=-0.01)


def _clean_leaf(world):
    """A visible leaf of the world's scene whose ideal cut is clean."""
    return next(
        lf
        for lf in world.canopy.leaves
        if world.visible.get(lf.leaf_id, 0.0) > 0.5
        and judge_cut(world.canopy, world.canopy.leaf_ids, *ideal_cut_pose(lf)).category == "clean"
    )


def test_a_cut_goes_out_before_the_visibility_render_and_then_updates_it():
    """The world service's cut: the outcome and the removal are published at once (the
    camera stops drawing the cut leaf), the slow visibility render comes after."""
    from leafbot.schemas import ArmState, Pose

    world = _world()
    leaf = _clean_leaf(world)
    p, q = ideal_cut_pose(leaf)
    pub = _Pub()
    world.on_arm(ArmState(header=_header(), joints_rad=[0.0] * 6,
                          tool_pose=Pose.from_arrays(p, q), moving=False, phase="idle"),
                 pub)  # fmt: skip
    assert not world.on_cutter(_cutter(0), pub)  # the first status only sets the count
    assert world.on_cutter(_cutter(1), pub)
    (outcome,) = pub.sent
    assert leaf.leaf_id in outcome.severed_ids and leaf.leaf_id in world.removed
    # the removal is known at once; the visible fractions are still those before the cut
    assert world.visibility_stale and world.visible[leaf.leaf_id] > 0.5
    assert world.refresh_visibility()
    assert world.visible.get(leaf.leaf_id, 0.0) == 0.0
    assert not world.refresh_visibility()  # nothing left to do


def _arm_at(pose, stamp_ns: int, moving: bool = False, joints=None):
    from leafbot.schemas import ArmState, Header

    head = Header(stamp_ns=stamp_ns, seq=1, frame_id="base", source="t")
    joints = [0.0] * 6 if joints is None else [float(v) for v in joints]
    return ArmState(header=head, joints_rad=joints, tool_pose=pose, moving=moving,
                    phase="idle")  # fmt: skip


def _home(world, stamp_ns: int, pub) -> None:
    """The arm at rest at home (a retrieval's sweep starts there)."""
    from leafbot.schemas import Pose

    q = world.model.home_q
    fk = world.model.fk(q, "cutter")
    world.on_arm(_arm_at(Pose.from_arrays(fk.position, fk.quat_xyzw), stamp_ns, joints=q), pub)


def _cutter_at(count: int, stamp_ns: int):
    from leafbot.schemas import CutterStatus, Header

    c = _cutter(count)
    head = Header(stamp_ns=stamp_ns, seq=1, frame_id="base", source="t")
    return CutterStatus(**{**{f: getattr(c, f) for f in c.__struct_fields__}, "header": head})


def _poses(leaf):
    """The leaf's ideal cut pose, and poses 15 cm and 2 cm back along its approach."""
    from leafbot.schemas import Pose

    p, q = ideal_cut_pose(leaf)
    z = Rotation.from_quat(q).as_matrix()[:, 2]
    return (Pose.from_arrays(p, q), Pose.from_arrays(p - 0.15 * z, q),
            Pose.from_arrays(p - 0.02 * z, q))  # fmt: skip


def test_a_cut_is_judged_where_the_arm_was_in_whatever_order_the_reports_come(monkeypatch):
    from leafbot.services.world import service

    world = _world()
    leaves = [lf for lf in world.canopy.leaves if world.visible.get(lf.leaf_id, 0.0) > 0.5]
    clean = [
        lf
        for lf in leaves
        if judge_cut(world.canopy, world.canopy.leaf_ids, *ideal_cut_pose(lf)).category == "clean"
    ]
    from leafbot.schemas import CutOutcome

    pub = _Pub()

    def cuts() -> list:
        return [o for o in pub.sent if isinstance(o, CutOutcome)]

    world.on_cutter(_cutter_at(0, 1), pub)
    # 1. the cutter's report before any arm state: judged at the first one that comes
    cut, _, back = _poses(clean[0])
    assert not world.on_cutter(_cutter_at(1, 100), pub)
    world.on_arm(_arm_at(cut, 150), pub)
    assert [o.category for o in cuts()] == ["clean"]
    # 2. a report that comes late, the arm already on the way back: judged at the state
    #    from before it, not at the newest one (2 cm back: a near miss)
    _home(world, 160, pub)
    cut, _, back = _poses(clean[1])
    world.on_arm(_arm_at(cut, 200), pub)
    world.on_arm(_arm_at(back, 260, moving=True), pub)
    assert world.on_cutter(_cutter_at(2, 230), pub)
    assert cuts()[-1].category == "clean" and clean[1].leaf_id in cuts()[-1].captured_ids
    # 3. no state from after it within PENDING_CUT_MAX_S (the arm's clock behind): judged
    #    where the arm was when the report came, not where it went since
    _home(world, 270, pub)
    cut, _, back = _poses(clean[2])
    world.on_arm(_arm_at(cut, 300), pub)
    assert not world.on_cutter(_cutter_at(3, 10**12), pub)
    monkeypatch.setattr(service, "PENDING_CUT_MAX_S", 0.0)  # it has waited long enough
    world.on_arm(_arm_at(back, 400, moving=True), pub)
    assert len(cuts()) == 3 and cuts()[-1].category == "clean"

    # 4. a hook that fails loses neither the outcome nor the arm state that judged it
    def boom(outcome):
        raise RuntimeError("hook")

    world.on_judged = boom
    _home(world, 450, pub)
    cut, _, _ = _poses(clean[3])
    world.on_arm(_arm_at(cut, 500), pub)
    world.on_cutter(_cutter_at(4, 550), pub)
    world.on_arm(_arm_at(cut, 600), pub)
    assert len(cuts()) == 4 and world.samples[-1].stamp_ns == 600


def test_a_cut_is_judged_at_the_arm_pose_from_after_the_gates_closed():
    """The cutter's report can overtake the arm's states (separate subscriptions, a callback
    thread behind): the cut waits for an arm state stamped at or after it, and is judged at
    the last one from before it, not a motion earlier (at a time scale of 10 a retrieval
    takes about 1 s) nor on the way back."""
    from leafbot.schemas import ArmState, CutterStatus, Header, Pose

    world = _world()
    leaf = _clean_leaf(world)
    cut_pose = Pose.from_arrays(*ideal_cut_pose(leaf))
    p, q = ideal_cut_pose(leaf)
    r = Rotation.from_quat(q).as_matrix()
    offset_pose = Pose.from_arrays(p - 0.15 * r[:, 2], q)  # 15 cm back along the approach

    def arm(pose, stamp_ns):
        head = Header(stamp_ns=stamp_ns, seq=1, frame_id="base", source="t")
        return ArmState(header=head, joints_rad=[0.0] * 6, tool_pose=pose, moving=False,
                        phase="idle")  # fmt: skip

    def cutter(count, stamp_ns):
        c = _cutter(count)
        return CutterStatus(**{**{f: getattr(c, f) for f in c.__struct_fields__},
                               "header": Header(stamp_ns=stamp_ns, seq=1, frame_id="base",
                                                source="t")})  # fmt: skip

    pub = _Pub()
    judged = []
    world.on_judged = judged.append
    world.on_cutter(cutter(0, 50), pub)
    world.on_arm(arm(offset_pose, 100), pub)  # the last state the world has handled
    assert not world.on_cutter(cutter(1, 200), pub)  # gates closed at 200: wait
    assert pub.sent == [] and world.pending_cut is not None
    world.on_arm(arm(cut_pose, 150), pub)  # the approach's end, still before the cut
    assert pub.sent == []
    # after the cut, and already on the way back: judged at the state before it
    world.on_arm(arm(offset_pose, 210), pub)
    (outcome,) = pub.sent
    assert judged == [outcome] and world.pending_cut is None
    assert outcome.category == "clean" and leaf.leaf_id in outcome.captured_ids
    # at the offset pose, where the world would have judged it before, it severs nothing
    stale = judge_cut(world.canopy, [leaf.leaf_id], offset_pose.position_array(), q)
    assert leaf.leaf_id not in stale.severed_ids

    # a cut that no later arm state follows within PENDING_CUT_MAX_S is judged at the last
    # pose known (with a warning), not lost
    world.on_cutter(cutter(2, 10**12), pub)
    assert len(pub.sent) == 1 and world.pending_cut is not None
    world.pending_cut.since_s -= 1.0
    world.on_arm(arm(cut_pose, 300), pub)
    assert len(pub.sent) == 2 and world.pending_cut is None
    # nor when the arm falls silent: the truth loop judges it
    world.on_cutter(cutter(3, 10**12), pub)
    assert not world.flush_pending()  # not yet
    world.pending_cut.since_s -= 1.0
    assert world.flush_pending() and len(pub.sent) == 3 and world.pending_cut is None


def test_the_visibility_render_holds_no_lock():
    """After a cut the render (about 1 s) runs without the lock: the arm's and the cutter's
    callbacks are not held up behind it."""
    import threading

    world = _world()
    leaf = _clean_leaf(world)
    world.removed.add(leaf.leaf_id)  # as a cut does
    world.version += 1
    world.visibility_stale = True
    render = world._render_visibility
    free = []

    def take_and_give_back() -> None:
        if world.lock.acquire(timeout=1.0):
            world.lock.release()
            free.append(True)
        else:
            free.append(False)

    def probe(canopy, removed):
        t = threading.Thread(target=take_and_give_back)  # another callback's thread
        t.start()
        t.join()
        return render(canopy, removed)

    world._render_visibility = probe
    assert world.refresh_visibility()
    assert free == [True]
    assert world.visible.get(leaf.leaf_id, 0.0) == 0.0

    # a cut while it renders: that render stands (it is newer than what was there), and
    # another one follows for the second cut; a render that fails is tried again
    other = next(lf for lf in world.canopy.leaves
                 if world.visible.get(lf.leaf_id, 0.0) > 0.5 and lf is not leaf)  # fmt: skip

    def cut_meanwhile(canopy, removed):
        with world.lock:
            world.removed.add(other.leaf_id)
            world.version += 1
        return render(canopy, removed)

    world.visibility_stale = True
    world.version += 1
    world._render_visibility = cut_meanwhile
    assert world.refresh_visibility() and world.visibility_stale
    assert world.visible.get(other.leaf_id, 0.0) > 0.5  # (rendered before that cut)

    def fails(canopy, removed):
        raise RuntimeError("render")

    world._render_visibility = fails
    with pytest.raises(RuntimeError):
        world.refresh_visibility()
    assert world.visibility_stale
    world._render_visibility = render
    assert world.refresh_visibility() and not world.visibility_stale
    assert world.visible.get(other.leaf_id, 0.0) == 0.0


def test_a_retreat_through_a_branch_is_judged_on_its_own_not_charged_to_the_next_cut():
    """The world's sweep of a cut starts where the arm last rested at home: the way back
    after a cut (here through a branch) goes out on `world/retreat` as that cut's, and the
    next cut, from home, is judged on its own path."""
    from leafbot.schemas import ArmState, CutOutcome, Pose, RetreatOutcome
    from leafbot.services.world.judge import chamber_collisions

    world = _world()
    home = world.model.fk(world.model.home_q, "cutter")
    home_pose = (home.position, home.quat_xyzw)

    def clear_from_home(lf) -> bool:  # its ideal cut is clean and the way from home is free
        cut = ideal_cut_pose(lf)
        j = judge_cut(world.canopy, world.canopy.leaf_ids, *cut)
        return (
            j.target_id == lf.leaf_id
            and j.category == "clean"
            and not j.collateral_ids
            and not chamber_collisions(world.canopy, [home_pose, cut])
        )

    first, second = [lf for lf in world.canopy.leaves if clear_from_home(lf)][:2]
    branch = world.canopy.branches[0]
    through_branch = ((branch.start_m + branch.end_m) / 2, home.quat_xyzw)
    assert chamber_collisions(world.canopy, [through_branch])

    def arm(pose, moving: bool, at_home: bool = False) -> ArmState:
        joints = list(world.model.home_q) if at_home else [0.0] * 6
        return ArmState(header=_header(), joints_rad=joints, tool_pose=Pose.from_arrays(*pose),
                        moving=moving)  # fmt: skip

    pub = _Pub()
    world.on_cutter(_cutter(0), pub)
    assert world.on_arm(arm(home_pose, moving=False, at_home=True), pub) is None
    for lf, count in ((first, 1), (second, 2)):
        world.on_arm(arm(ideal_cut_pose(lf), moving=True), pub)
        world.on_arm(arm(ideal_cut_pose(lf), moving=False), pub)
        assert world.on_cutter(_cutter(count), pub)
        if count == 1:  # the way back through a branch, to rest at home
            world.on_arm(arm(through_branch, moving=True), pub)
            world.on_arm(arm(home_pose, moving=True), pub)
            assert world.on_arm(arm(home_pose, moving=False, at_home=True), pub) is not None
    outcomes = [m for m in pub.sent if isinstance(m, CutOutcome)]
    retreats = [m for m in pub.sent if isinstance(m, RetreatOutcome)]
    assert [o.target_id for o in outcomes] == [first.leaf_id, second.leaf_id]
    assert [o.collision for o in outcomes] == [False, False]
    assert [o.category for o in outcomes] == ["clean", "clean"]
    assert len(retreats) == 1 and retreats[0].cut_index == outcomes[0].cut_index
    assert retreats[0].collision and branch.branch_id in retreats[0].collision_branch_ids


def test_the_demo_counts_a_retrieval_with_a_collision_once_on_either_way():
    """score_trial: collisions are retrievals whose chamber touched a branch going in
    (`world/outcome`) or coming back (`world/retreat`); one that did both counts once."""
    from leafbot.demo import score_trial
    from leafbot.schemas import CutOutcome, Pose, RetreatOutcome, TrialSummary

    h = _header()
    pose = Pose.from_arrays([0.0, 0.0, 0.5], [0.0, 0.0, 0.0, 1.0])

    def cut(i: int, collision: bool) -> CutOutcome:
        return CutOutcome(header=h, scene_seed=1, cut_index=i, target_id=i,
                          category="miss" if collision else "clean",
                          captured_ids=[] if collision else [i],
                          severed_ids=[] if collision else [i], collateral_ids=[],
                          collision=collision, cutter_pose=pose)  # fmt: skip

    def back(i: int, collision: bool) -> RetreatOutcome:
        return RetreatOutcome(header=h, scene_seed=1, cut_index=i, collision=collision,
                              collision_branch_ids=[7] if collision else [])  # fmt: skip

    summary = TrialSummary(header=h, trial=1, counts={"viable": 4}, attempts=[], perception_s=0)
    outcomes = [cut(1, False), cut(2, True), cut(3, True), cut(4, False)]
    retreats = [back(1, True), back(2, True), back(3, False), back(4, False)]
    scored = score_trial(summary, outcomes, retreats)
    assert scored["counts"]["collisions"] == 3
    assert scored["counts"]["captured"] == 2 and scored["counts"]["clean"] == 2
    assert [o["retreat_collision"] for o in scored["outcomes"]] == [True, True, False, False]
    assert score_trial(summary, outcomes)["counts"]["collisions"] == 2


def test_home_within_a_tolerance_and_a_way_back_through_the_approachs_branch_is_one_incident():
    import math

    from leafbot.schemas import ArmState, Pose
    from leafbot.services.world.service import HOME_TOLERANCE_RAD

    world = _world()
    home = world.model.fk(world.model.home_q, "cutter")
    branch = world.canopy.branches[0]
    at_branch = Pose.from_arrays((branch.start_m + branch.end_m) / 2, home.quat_xyzw)

    def arm(joints, moving: bool, pose: Pose = at_branch) -> ArmState:
        return ArmState(header=_header(), joints_rad=list(joints), tool_pose=pose, moving=moving)

    q = np.asarray(world.model.home_q)
    assert world.at_home(arm(q, False))
    assert world.at_home(arm(q + np.array([2 * math.pi, 0, 0, -2 * math.pi, 0, 0]), False))
    assert not world.at_home(arm(q + 2 * HOME_TOLERANCE_RAD, False))
    assert not world.at_home(arm(q, True))  # passing through home is not being home

    pub = _Pub()
    world.on_cutter(_cutter(0), pub)
    world.on_arm(arm(q, False, Pose.from_arrays(home.position, home.quat_xyzw)), pub)
    world.on_arm(arm(np.zeros(6), True), pub)  # into the branch, and cut there
    world.on_arm(arm(np.zeros(6), False), pub)
    assert world.on_cutter(_cutter(1), pub)
    (outcome,) = pub.sent
    assert outcome.collision
    world.on_arm(arm(np.zeros(6), True), pub)  # back out through it
    back = world.on_arm(arm(q, False, Pose.from_arrays(home.position, home.quat_xyzw)), pub)
    assert back is not None and back.cut_index == outcome.cut_index
    assert not back.collision and branch.branch_id not in back.collision_branch_ids
    assert world.on_arm(arm(q, False), pub) is None  # judged once


def test_the_trial_picture_says_which_cut_touched_a_branch_on_the_way_back():
    from leafbot.schemas import CutOutcome, Pose
    from leafbot.trial_picture import outcome_lines

    h = _header()
    pose = Pose.from_arrays([0.0, 0.0, 0.5], [0.0, 0.0, 0.0, 1.0])
    cuts = [
        CutOutcome(
            header=h,
            scene_seed=1,
            cut_index=i,
            target_id=i,
            category="clean",
            captured_ids=[i],
            severed_ids=[i],
            collateral_ids=[],
            collision=False,
            cutter_pose=pose,
        )
        for i in (4, 5)
    ]
    assert outcome_lines(cuts, {5}) == ["cut 1: clean", "cut 2: clean (branch on the way back)"]
    assert outcome_lines([]) == ["no cut"]


def test_an_arm_state_with_a_broken_pose_is_ignored_not_swept(caplog):
    """A tool pose that is not finite (or not a unit quaternion) stays out of the sweep,
    where it would fail every judgement until the arm is home: the cut after it is judged."""
    from leafbot.schemas import CutOutcome, Pose

    world = _world()
    leaves = [lf for lf in world.canopy.leaves if world.visible.get(lf.leaf_id, 0.0) > 0.5]
    leaf = next(
        lf
        for lf in leaves
        if judge_cut(world.canopy, world.canopy.leaf_ids, *ideal_cut_pose(lf)).category == "clean"
    )
    pub = _Pub()
    world.on_cutter(_cutter_at(0, 1), pub)
    _home(world, 10, pub)
    cut, offset, _ = _poses(leaf)
    world.on_arm(_arm_at(offset, 20, moving=True), pub)
    broken = Pose.from_arrays(np.array([np.nan, 0.0, 0.5]), cut.quat_array())
    n = len(world.sweep)
    with caplog.at_level("WARNING", logger="leafbot.world"):
        assert world.on_arm(_arm_at(broken, 25, moving=True), pub) is None
    assert len(world.sweep) == n
    assert any("ignored" in r.getMessage() for r in caplog.records)
    world.on_arm(_arm_at(cut, 30), pub)
    world.on_cutter(_cutter_at(1, 35), pub)  # judged at the next arm state (from after it)
    world.on_arm(_arm_at(cut, 40), pub)
    outcomes = [o for o in pub.sent if isinstance(o, CutOutcome)]
    assert outcomes and outcomes[-1].category == "clean"
