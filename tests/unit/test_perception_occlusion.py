import numpy as np
import pytest

from leafbot.services.perception.occlusion import hidden_outline


def _square(shape, r0, r1, c0, c1):
    _, w = shape
    rows, cols = np.mgrid[r0:r1, c0:c1]
    return (rows * w + cols).reshape(-1)


def test_a_blade_before_a_far_wall_is_not_hidden_and_one_under_a_nearer_leaf_is():
    depth = np.full((100, 120), 1.2, np.float32)  # a wall behind
    depth[20:60, 20:60] = 0.5  # blade A, free
    depth[20:60, 70:110] = 0.5  # blade B ...
    depth[10:70, 95:115] = 0.4  # ... whose right side lies under a nearer leaf
    depth[60:80, 75:90] = 0.0  # invalid pixels below B are not nearer
    a = _square(depth.shape, 20, 60, 20, 60)
    b = _square(depth.shape, 20, 60, 70, 95)
    near_leaf = _square(depth.shape, 10, 70, 95, 115)
    hidden = hidden_outline(depth, [a, b, None, near_leaf, np.zeros(0, np.int64)])
    assert hidden[0] == 0.0
    # B's outline: 40 px on the right of 4 sides (2 x 40 + 2 x 25): about 30 % of it
    assert 0.2 < hidden[1] < 0.4
    assert hidden[2] is None and hidden[4] is None
    assert hidden[3] == 0.0  # the nearer leaf itself is in front of everything


def test_touching_blades_at_the_same_depth_do_not_hide_each_other():
    depth = np.full((80, 80), 0.6, np.float32)
    depth[10:70, 10:70] = 0.5
    left, right = _square(depth.shape, 10, 70, 10, 40), _square(depth.shape, 10, 70, 40, 70)
    assert hidden_outline(depth, [left, right]) == [0.0, 0.0]


def test_the_seam_between_parts_of_one_split_region_counts_as_hidden():
    """The same two blades, told apart only by the detector's split of one region: the
    seam is no seen edge of either, so it is hidden; a third blade beside them, of
    another region, still hides nothing."""
    depth = np.full((80, 120), 0.6, np.float32)
    depth[10:70, 10:70] = 0.5
    depth[10:70, 80:110] = 0.5
    left, right = _square(depth.shape, 10, 70, 10, 40), _square(depth.shape, 10, 70, 40, 70)
    free = _square(depth.shape, 10, 70, 80, 110)
    hidden = hidden_outline(depth, [left, right, free], regions=[3, 3, 0])
    # each part: one side of four (60 of ~2 x 60 + 2 x 30 outline pixels) on the seam
    assert 0.2 < hidden[0] < 0.45 and 0.2 < hidden[1] < 0.45
    assert hidden[2] == 0.0
    assert hidden_outline(depth, [left, right, free], regions=[3, 4, 0])[:2] == [0.0, 0.0]
    with pytest.raises(ValueError, match="regions"):
        hidden_outline(depth, [left, right], regions=[1])


def test_a_blade_cut_off_by_the_frame_or_the_left_band_is_partly_hidden():
    """Past the image border, or in the invalid run that starts a row (the D435's left
    band), the blade may go on: that part of its outline counts as hidden. Invalid pixels
    elsewhere (holes at a leaf's margin) do not."""
    depth = np.full((100, 120), 1.2, np.float32)
    depth[0:30, 50:80] = 0.5  # blade A runs into the top border
    depth[40:70, 20:50] = 0.5  # blade B runs into the left band ...
    depth[:, :25] = 0.0  # ... which is invalid on every row
    depth[80:100, 60:90] = 0.5  # blade C, free, with a hole beside it
    depth[75:80, 60:90] = 0.0
    a = _square(depth.shape, 0, 30, 50, 80)
    b = _square(depth.shape, 40, 70, 25, 50)
    c = _square(depth.shape, 80, 97, 60, 90)
    hidden_a, hidden_b, hidden_c = hidden_outline(depth, [a, b, c])
    # A: its top side (30 of 4 x ~30 outline pixels, their upward samples) is past the border
    assert 0.15 < hidden_a < 0.35
    assert 0.15 < hidden_b < 0.35
    assert hidden_c == 0.0


def test_pixels_outside_the_image_are_an_error():
    with pytest.raises(ValueError, match="outside"):
        hidden_outline(np.ones((10, 10), np.float32), [np.array([5, 100])])


@pytest.mark.parametrize(("z_m", "hidden"), [(0.3, True), (1.0, False)])
def test_nearer_means_beyond_the_noise_at_that_depth(z_m: float, hidden: bool):
    """7 mm in front is a nearer surface at 0.3 m (threshold 5 mm + 3 sigma = 6 mm), and
    stereo noise at 1 m (threshold 16 mm)."""
    depth = np.full((80, 100), z_m + 0.3, np.float32)
    depth[20:60, 20:60] = z_m  # the blade
    depth[10:70, 60:90] = z_m - 0.007  # a neighbour along its right side
    (h,) = hidden_outline(depth, [_square(depth.shape, 20, 60, 20, 60)], fx_px=424.0)
    assert (h > 0.15) is hidden
    assert h < 0.4
