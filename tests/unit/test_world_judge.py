import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from leafbot.services.world.canopy import Branch, Canopy, build_leaf, generate_canopy
from leafbot.services.world.errors import InvalidParameterError, UnknownLeafError, WorldError
from leafbot.services.world.judge import ideal_cut_pose, judge_cut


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
    assert j.category in ("middle", "miss")
    if j.category == "middle":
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
    with pytest.raises(WorldError):
        ideal_cut_pose(canopy.leaves[0], petiole_margin_m=-0.01)


def test_a_cut_goes_out_before_the_visibility_render_and_then_updates_it():
    """The world service's cut: the outcome and the removal are published at once (the
    camera stops drawing the cut leaf), the slow visibility render comes after."""
    import threading
    from types import SimpleNamespace

    from leafbot import config
    from leafbot.schemas import ArmState, CutterStatus, Header, Pose
    from leafbot.services.world.service import World

    cfg = config.load()
    world = World(SimpleNamespace(config=cfg, stop=threading.Event()))

    def clean(lf) -> bool:  # a visible leaf whose ideal cut is clean (no branch in the way)
        return (
            world.visible.get(lf.leaf_id, 0.0) > 0.5
            and judge_cut(world.canopy, world.canopy.leaf_ids, *ideal_cut_pose(lf)).category
            == "clean"
        )

    leaf = next(lf for lf in world.canopy.leaves if clean(lf))
    p, q = ideal_cut_pose(leaf)
    header = Header(stamp_ns=0, seq=1, frame_id="base", source="t")
    world.on_arm(ArmState(header=header, joints_rad=[0.0] * 6, tool_pose=Pose.from_arrays(p, q),
                          moving=False, phase="idle"))  # fmt: skip

    def status(count: int) -> CutterStatus:
        return CutterStatus(
            header=header,
            state="ARMED",
            armed=True,
            switch_armed=True,
            gate_pulse_us=1500,
            gates_closed=count > 0,
            cut_count=count,
        )

    class Pub:
        def __init__(self) -> None:
            self.sent: list = []

        def header(self, frame_id: str = "") -> Header:
            return header

        def put(self, msg) -> None:
            self.sent.append(msg)

    pub = Pub()
    assert not world.on_cutter(status(0), pub)  # the first status only sets the count
    assert world.on_cutter(status(1), pub)
    (outcome,) = pub.sent
    assert leaf.leaf_id in outcome.severed_ids and leaf.leaf_id in world.removed
    # the removal is known at once; the visible fractions are still those before the cut
    assert world.visibility_stale and world.visible[leaf.leaf_id] > 0.5
    assert world.refresh_visibility()
    assert world.visible.get(leaf.leaf_id, 0.0) == 0.0
    assert not world.refresh_visibility()  # nothing left to do
