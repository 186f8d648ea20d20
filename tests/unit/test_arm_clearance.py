"""The chamber's swept-box clearance against a point cloud."""

from __future__ import annotations

import numpy as np

from leafbot import config
from leafbot.schemas import (
    DepthFrame,
    Header,
    Intrinsics,
    LeafCandidate,
    LeafCandidates,
    NDArray,
    Pose,
)
from leafbot.services.arm.clearance import (
    ChamberBox,
    exclude_leaf,
    points_in_box_at_poses,
    points_in_swept_box,
    voxel_downsample,
)
from leafbot.services.arm.service import CloudCache

BOX = ChamberBox()
# a 160 x 120 px camera at the base frame's origin (camera frame = base frame)
K = Intrinsics(fx=200.0, fy=200.0, cx=80.0, cy=60.0, width=160, height=120)


def _frame(depth_mm: np.ndarray) -> DepthFrame:
    """A depth frame (seq 7) from the camera `K` at the origin."""
    return DepthFrame(header=Header(stamp_ns=0, seq=7, frame_id="camera", source="t"),
                      depth=NDArray.from_numpy(depth_mm), intrinsics=K,
                      camera_pose=Pose(position=(0.0, 0.0, 0.0)))  # fmt: skip


def _leaves(
    candidates: list[LeafCandidate], seq: int = 1, mask: NDArray | None = None
) -> LeafCandidates:
    """Perception's answer to frame 7 (`_frame`)."""
    return LeafCandidates(header=Header(stamp_ns=0, seq=seq, frame_id="base", source="t"),
                          frame_seq=7, frame_stamp_ns=0, camera_pose=Pose(position=(0, 0, 0)),
                          method="t", candidates=candidates, timing_ms={},
                          blade_mask_bits=mask)  # fmt: skip


def _twig_leaf(cid: int, stem: tuple[float, float, float]) -> LeafCandidate:
    """A leaf whose midrib runs along +x from `stem`: its twig prior lies along -x."""
    centre = (stem[0] + 0.05, stem[1], stem[2])
    return LeafCandidate(candidate_id=cid, pose_camera=Pose(position=centre),
                         pose_base=Pose(position=centre), size_m=(0.1, 0.05, 0.003),
                         stem_base=stem, points=100, score=1.0)  # fmt: skip


def test_a_point_in_the_path_counts_and_one_beside_it_does_not() -> None:
    # cut frame: chamber behind the opening (z < 0); travel 0.1 m further back
    pts = np.array([[0.0, 0.0, -0.25], [0.0, 0.0, -0.40], [0.2, 0.0, -0.1], [0.0, 0.0, 0.05]])
    # -0.25 is inside chamber + body + travel (0.185 + 0.04 + 0.1); -0.40 is behind it
    assert points_in_swept_box(pts, travel_m=0.1, box=BOX, margin_m=0.005) == 1
    assert points_in_swept_box(pts, travel_m=0.3, box=BOX, margin_m=0.005) == 2


def test_margin_grows_the_box() -> None:
    edge = np.array([[BOX.width_m / 2 + 0.003, 0.0, -0.05]])
    assert points_in_swept_box(edge, 0.0, BOX, margin_m=0.0) == 0
    assert points_in_swept_box(edge, 0.0, BOX, margin_m=0.005) == 1


def test_target_leaf_and_petiole_are_left_out() -> None:
    rng = np.random.default_rng(0)
    blade = np.column_stack(
        [rng.uniform(-0.045, 0.045, 200), rng.uniform(-0.02, 0.02, 200), np.zeros(200)]
    )
    petiole = np.column_stack([np.linspace(-0.06, -0.045, 10), np.zeros(10), np.zeros(10)])
    branch = np.array([[0.0, 0.0, 0.08]])
    cloud = np.vstack([blade, petiole, branch]) + [0.5, 0.0, 0.3]
    kept = exclude_leaf(
        cloud,
        np.array([0.5, 0.0, 0.3]),
        np.array([0, 0, 0, 1.0]),
        (0.09, 0.04, 0.003),
        stem_m=np.array([0.455, 0.0, 0.3]),
        cut_position_m=np.array([0.44, 0.0, 0.3]),
    )
    np.testing.assert_allclose(kept, branch + [0.5, 0.0, 0.3])


def test_joint_move_check_takes_the_worst_pose() -> None:
    pts = np.array([[0.0, 0.0, -0.1]])
    positions = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    rotations = np.array([np.eye(3), np.eye(3)])
    assert points_in_box_at_poses(pts, positions, rotations, BOX, 0.0) == 1


def test_the_move_check_counts_as_a_pose_by_pose_test_does() -> None:
    """Only points within the chamber's reach of some pose are tested (a tree over the
    poses drops the rest): the counts are those of testing every point at every pose."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    positions = np.cumsum(rng.normal(0.0, 0.02, (40, 3)), axis=0)
    rotations = Rotation.random(40, random_state=4).as_matrix()
    points = rng.uniform(-0.6, 0.6, (3000, 3))
    half = np.array([BOX.width_m / 2 + 0.005, BOX.height_m / 2 + 0.005])
    z_lo = -(BOX.depth_m + BOX.body_depth_m + 0.005)

    def each_pose() -> int:
        worst = 0
        for pos, rot in zip(positions, rotations, strict=True):
            local = (points - pos) @ rot
            inside = (np.abs(local[:, :2]) <= half).all(axis=1) & (local[:, 2] <= 0.005)
            worst = max(worst, int(np.count_nonzero(inside & (local[:, 2] >= z_lo))))
        return worst

    expected = each_pose()
    assert expected > 0
    assert points_in_box_at_poses(points, positions, rotations, BOX, 0.005) == expected
    assert points_in_box_at_poses(points[:0], positions, rotations, BOX, 0.005) == 0
    far = points + 10.0  # out of every pose's reach
    assert points_in_box_at_poses(far, positions, rotations, BOX, 0.005) == 0


def test_voxel_downsample_keeps_one_point_per_voxel() -> None:
    pts = np.array([[0.001, 0.001, 0.001], [0.002, 0.002, 0.002], [0.011, 0.0, 0.0]])
    assert len(voxel_downsample(pts, 0.005)) == 2
    assert voxel_downsample(np.zeros((0, 3)), 0.005).shape == (0, 3)


def test_the_twig_prior_puts_wood_beyond_every_stem_but_the_targets() -> None:
    cache = CloudCache(twig_prior_m=0.03)
    cache.set_leaves(_leaves([_twig_leaf(1, (0.5, 0.0, 0.5)), _twig_leaf(2, (0.5, 0.2, 0.5))]))
    pts = cache.twig_points(np.array([0.5, 0.0, 0.5]), weight=4)  # leaf 1 is the target
    assert len(pts) == 7 * 4  # 6, 10, ..., 30 mm beyond leaf 2's stem, 4 times each
    assert np.allclose(pts[:, 1], 0.2) and np.all(pts[:, 0] < 0.5 - 0.005)
    assert np.isclose(pts[:, 0].min(), 0.5 - 0.03)
    assert len(cache.twig_points(None, weight=1)) == 14  # no target: both leaves' twigs
    assert len(CloudCache(twig_prior_m=0.0).twig_points(None, 1)) == 0  # off


def test_blade_pixels_leave_out_the_blade_and_keep_the_branch_across_it() -> None:
    """A flat blade at 0.4 m with a branch (a column of pixels 10 mm nearer) across
    it: the blade's box hides the branch; perception's blade pixels do not."""
    h, w = K.height, K.width
    depth = np.zeros((h, w), np.uint16)
    depth[30:90, 40:120] = 400  # the blade, mm
    depth[30:90, 74:86] = 390  # a branch in front of it, 12 px wide
    blade = depth == 400
    frame = _frame(depth)
    # the blade as perception would give it: its centre, normal along the camera's z
    leaf = LeafCandidate(candidate_id=0, pose_camera=Pose(position=(0.0, 0.0, 0.4)),
                         pose_base=Pose(position=(0.0, 0.0, 0.4)), size_m=(0.16, 0.12, 0.003),
                         points=100, score=1.0)  # fmt: skip

    def candidates(mask: NDArray | None, seq: int) -> LeafCandidates:
        return _leaves([leaf], seq, mask)

    def branch_points(cloud: np.ndarray) -> int:
        return int(np.count_nonzero(np.isclose(cloud[:, 2], 0.39, atol=0.002)))

    cache = CloudCache(voxel_m=0.002, stride=1)
    cache.set_frame(frame)
    cache.set_leaves(candidates(None, 1))
    boxed = cache.obstacles()
    assert cache.exclusion == "blade boxes" and branch_points(boxed) == 0
    cache.set_leaves(candidates(NDArray.from_mask(blade), 2))
    masked = cache.obstacles()
    assert cache.exclusion == "blade pixels"
    assert branch_points(masked) > 10 and len(masked) == branch_points(masked)
    # a mask of another frame's size is not applied: back to the boxes
    cache.set_leaves(candidates(NDArray.from_mask(np.zeros((h, w + 8), bool)), 3))
    assert branch_points(cache.obstacles()) == 0
    assert cache.exclusion == "blade boxes"


def test_the_blade_margin_keeps_what_lies_in_front_of_a_blades_edge() -> None:
    """A blade at 0.4 m; beside its right edge, within the 10 px margin, a twig 30 mm
    nearer (in front), flying pixels 30 mm farther (behind) and its rim at its own depth.
    The margin hides the rim and the flying pixels; with blade_front_m >= 0 the twig stays
    in the cloud; off (< 0) it is the plain dilation. Between two blades, what lies in
    front of the farther one only is hidden."""
    from scipy import ndimage

    from leafbot.services.arm.service import blade_exclusion

    depth = np.zeros((60, 80), np.float32)
    depth[10:50, 10:40] = 0.40
    blade = depth > 0
    depth[10:50, 40:42] = 0.40  # the rim
    depth[10:50, 42:44] = 0.43  # flying pixels
    depth[10:50, 45:48] = 0.37  # a twig across
    depth[:, 60:] = 0.9  # the background, beyond the margin
    hidden = blade_exclusion(depth, blade, 10, 0.0, 425.0)
    assert hidden[blade].all()
    assert hidden[10:50, 40:44].all()  # rim and flying pixels
    assert not hidden[10:50, 45:48].any()  # the twig
    assert hidden[10:50, 44].all() and hidden[10:50, 48:50].all()  # invalid: as before
    assert not hidden[:, 60:].any()
    grown = ndimage.binary_dilation(blade, iterations=10)
    assert np.array_equal(blade_exclusion(depth, blade, 10, -1.0, 425.0), grown)
    assert np.array_equal(hidden | grown, grown)  # it only gives back margin pixels
    # a twig only 5 mm in front is kept at 0 but not at 0.01 m (plus 3 sigma, 0.6 mm here)
    depth[10:50, 45:48] = 0.395
    assert not blade_exclusion(depth, blade, 10, 0.0, 425.0)[10:50, 45:48].any()
    assert blade_exclusion(depth, blade, 10, 0.01, 425.0)[10:50, 45:48].all()
    assert np.array_equal(blade_exclusion(depth, blade, 0, 0.0, 425.0), blade)
    # flying pixels between a nearer blade and a farther one lie in front of the farther
    # one, but not of every blade near them: hidden
    two = np.zeros((60, 80), np.float32)
    two[10:50, 10:40] = 0.35  # the nearer blade
    two[10:50, 44:70] = 0.45  # the farther one
    both = two > 0
    two[10:50, 40:44] = 0.40  # flying pixels between them
    assert blade_exclusion(two, both, 10, 0.0, 425.0)[10:50, 40:44].all()


def test_the_twig_prior_keeps_out_of_the_free_space_the_camera_saw_through() -> None:
    """A leaf's prior twig lies 0.5 m ahead of the camera (base = camera frame here). Where
    the camera saw a wall at 0.8 m behind it, no twig can be there: the points go; where
    it saw a nearer surface (0.3 m), or nothing valid, or the points lie outside the image,
    they stay."""

    def prior(depth_mm: int, stem_x_m: float = 0.0, carve_m: float = 0.01) -> int:
        cache = CloudCache(twig_prior_m=0.03, twig_carve_m=carve_m)
        cache.set_frame(_frame(np.full((K.height, K.width), depth_mm, np.uint16)))
        cache.set_leaves(_leaves([_twig_leaf(1, (stem_x_m, 0.0, 0.5))]))
        return len(cache.twig_points(None, weight=1))

    assert prior(800) == 0  # seen through to the wall: free space
    assert prior(800, carve_m=0.0) == 7  # carving off: 6, 10, ..., 30 mm
    assert prior(505) == 7  # the surface seen is within 10 mm of the points: it may be twig
    assert prior(300) == 7  # hidden behind a nearer surface
    assert prior(0) == 7  # nothing valid seen there
    assert prior(800, stem_x_m=1.0) == 7  # outside the image (x / z = 2: u = 480)


def test_the_target_band_sets_how_far_behind_its_blade_a_branch_is_left_out() -> None:
    # a point 20 mm behind the blade's middle (a twig the blade lies against): left out with
    # the 10 mm band (its box is thickness / 2 + 12 mm + 10 mm across), kept without it
    leaf = (np.array([0.5, 0.0, 0.3]), np.array([0, 0, 0, 1.0]), (0.09, 0.04, 0.003))
    behind = np.array([[0.5, 0.0, 0.32]])
    assert len(exclude_leaf(behind, *leaf, None, leaf[0])) == 0
    kept = exclude_leaf(behind, *leaf, None, leaf[0], band_m=0.0)
    np.testing.assert_allclose(kept, behind)
    cache = CloudCache.from_config(config.load(overrides=["arm.target_band_m=0"]).arm)
    assert (cache.target_band_m, cache.target_margin_m) == (0.0, 0.012)
