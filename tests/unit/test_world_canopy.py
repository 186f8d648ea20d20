import math

import numpy as np
import pytest

from leafbot.services.world.canopy import CROPS, generate_canopy
from leafbot.services.world.errors import (
    InvalidParameterError,
    InvalidSeedError,
    UnknownCropError,
    WorldError,
)


def _arrays(canopy):
    for leaf in canopy.leaves:
        yield from (leaf.blade_vertices_m, leaf.petiole_vertices_m, leaf.centre_m, leaf.normal)
    for branch in canopy.branches:
        yield from (branch.start_m, branch.end_m)


def test_same_seed_gives_identical_canopy_and_different_seeds_differ():
    a, b, c = generate_canopy(3), generate_canopy(3), generate_canopy(4)
    assert len(a.leaves) == len(b.leaves)
    assert all(np.array_equal(x, y) for x, y in zip(_arrays(a), _arrays(b), strict=True))
    assert not np.allclose(a.leaves[0].blade_vertices_m, c.leaves[0].blade_vertices_m)


@pytest.mark.parametrize("crop", sorted(CROPS))
def test_leaf_sizes_and_petioles_are_in_the_crop_ranges(crop):
    spec = CROPS[crop]
    canopy = generate_canopy(1, crop)
    lengths = np.array([leaf.length_m for leaf in canopy.leaves])
    widths = np.array([leaf.width_m for leaf in canopy.leaves])
    petioles = np.array([leaf.petiole_length_m for leaf in canopy.leaves])
    assert lengths.min() >= spec.length_range_m[0] - 1e-9
    assert lengths.max() <= spec.length_range_m[1] + 1e-9
    assert widths.min() >= spec.width_range_m[0] - 1e-9
    assert widths.max() <= spec.width_range_m[1] + 1e-9
    assert petioles.min() >= spec.petiole_length_range_m[0] - 1e-9
    assert petioles.max() <= spec.petiole_length_range_m[1] + 1e-9
    assert abs(lengths.mean() - spec.length_mean_m) < 0.1 * spec.length_mean_m
    assert abs(widths.mean() - spec.width_mean_m) < 0.15 * spec.width_mean_m


def test_avocado_leaf_geometry_is_consistent():
    canopy = generate_canopy(0, facing=(0.0, -1.0, 0.0), centre_m=(0.0, 0.7, 0.4))
    facing = np.array([0.0, -1.0, 0.0])
    tilts = []
    for leaf in canopy.leaves:
        assert math.isclose(np.linalg.norm(leaf.normal), 1.0, abs_tol=1e-9)
        assert math.isclose(np.linalg.norm(leaf.axis), 1.0, abs_tol=1e-9)
        assert abs(np.dot(leaf.normal, leaf.axis)) < 1e-9
        assert np.dot(leaf.normal, facing) > 0
        tilts.append(math.degrees(math.acos(np.dot(leaf.normal, facing))))
        np.testing.assert_allclose(leaf.midrib_m[0], leaf.blade_start_m, atol=1e-12)
        arc = np.linalg.norm(np.diff(leaf.midrib_m, axis=0), axis=1).sum()
        assert math.isclose(arc, leaf.length_m, rel_tol=1e-9)
        # the blade is bent and cupped, but stays within the chamber's 45 mm across
        offsets = (leaf.blade_vertices_m - leaf.blade_start_m) @ leaf.normal
        assert np.ptp(offsets) < 0.040
    assert np.mean(np.array(tilts) <= 50.0) >= 0.95
    assert max(tilts) <= 56.0
    assert any(np.ptp((leaf.blade_vertices_m - leaf.centre_m) @ leaf.normal) > 0.004
               for leaf in canopy.leaves)  # fmt: skip
    radii = [b.radius_m for b in canopy.branches]
    assert min(radii) >= 0.004 and max(radii) <= 0.012
    assert [leaf.leaf_id for leaf in canopy.leaves] == list(range(len(canopy.leaves)))


def test_blade_outline_is_obovate():
    leaf = generate_canopy(2).leaves[0]
    local = leaf.blade_vertices_m - leaf.blade_start_m
    along = local @ leaf.axis
    across = np.abs(local @ leaf.width_direction)
    bins = np.digitize(along / leaf.length_m, np.linspace(0, 1, 11))
    widest = max(range(1, 11), key=lambda b: across[bins == b].max(initial=0))
    assert widest >= 6  # widest beyond the middle


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        ({"seed": -1}, InvalidSeedError),
        ({"seed": 1.5}, InvalidSeedError),
        ({"seed": "1"}, InvalidSeedError),
        ({"seed": True}, InvalidSeedError),
        ({"seed": 1, "crop": "banana"}, UnknownCropError),
        ({"seed": 1, "facing": (0, 0, 0)}, InvalidParameterError),
        ({"seed": 1, "centre_m": (0, 0)}, InvalidParameterError),
        ({"seed": 1, "width_m": -0.1}, InvalidParameterError),
    ],
)
def test_bad_inputs_raise_world_errors_with_messages(kwargs, error):
    with pytest.raises(error) as info:
        generate_canopy(**kwargs)
    assert isinstance(info.value, WorldError)
    assert str(info.value)


def test_unknown_crop_message_lists_the_known_crops():
    with pytest.raises(UnknownCropError, match="avocado"):
        generate_canopy(0, "banana")
