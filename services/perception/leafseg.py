"""leafbot's own leaf detector ("default"): segmentation of the organised depth image.

The depth image is a grid: neighbours in pixels are neighbours on a surface unless the
depth or the surface direction jumps between them. The pipeline works on that grid and
lets the D435i noise model set every scale, so one set of defaults serves 0.2 m and 1.6 m:

1. `prepare`: valid pixels inside [min_range_m, max_range_m]; a range gate drops depths
   more than `max_depth_span_m` behind the nearest surface (the 1st percentile of the
   valid depths: walls, ground and far trees behind the canopy); the image is cropped to
   the remaining pixels' bounding box (the intrinsics follow). The foreground depth z_ref
   is the `foreground_percentile` of what is left; the image is decimated by block means
   (up to `decimation`, only while a decimated pixel stays under `max_pixel_m` at z_ref,
   so far frames keep their full resolution).
2. `smooth`: a masked box mean of the depth over a window whose size makes the normal
   noise about `normal_noise_deg` at z_ref (a plane fit over n x n pixels has slope noise
   ~ 3.5 sigma(z) / (pixel size * n^2), with sigma(z) = z^2 * subpixel / (fx * baseline)
   * noise_factor and the depth unit's quantisation added), no wider than
   `max_window_m`. Far away (outdoors beyond about 1 m) such a window leaves the normals
   20-50 deg noisy and the second difference's threshold (below) at 23-38 mm, so neither
   could tell apart two blades a centimetre apart in depth: there the window grows as far
   as keeps the normals' noise under `max_normal_noise_deg` (to 9 pixels at 1.2-1.3 m).
   A shift of the edge tests (below) that lands off any surface says nothing of an edge
   in such a grown window, which spans more than a narrow blade (10 pixels at 1.3 m).
   Held out (seeds 1000-1009), outdoors, recall / precision 0.787 / 0.890 -> 0.832 /
   0.868, with the merge's angle grown by its normals' noise (`merge_angle_se`, step 6);
   tuning seeds 0-29 0.731 / 0.854 -> 0.765 / 0.852; indoors and at the robot's home
   range the window is never grown, and nothing changed there.
3. `normals`: per-pixel normals from the smoothed depth's central differences.
4. `edges`: a pixel is an edge where the depth's second difference across the window
   exceeds `depth_edge_sigmas` times its noise at that pixel's own depth plus an
   allowance for a blade's own curvature (a crease or a step, never a tilt; a blade seen
   obliquely bends more per pixel, so the allowance grows as 1 / cos(tilt)^2 up to
   `edge_tilt_max_deg`: a cupped blade seen 66-70 deg across its width was all edges
   before; tuning seeds 0-99, recall indoors 0.876 -> 0.897, at home 0.858 -> 0.867,
   precision the same), where the normals across the window differ by more than
   `normal_edge_deg` (curvature: branches and petioles are cylinders of a few mm), where
   two neighbours' raw depths jump by more than `jump_sigmas` sigma(z) plus
   `jump_pixels` pixel footprints (sigma counted at most `max_jump_sigma_px` footprints:
   far away the noise outgrows the footprint, and a threshold that grew with it let
   regions grow over the steps between leaves), and where the window is mostly invalid.
   The smooth pixels are then opened with a square whose side is `cut_width_m` at z_ref,
   which cuts the remaining thin bridges (petioles, twigs, overlap slivers).
5. `label`: connected components (4-connected) of the smooth pixels, grown back over the
   edge bands by a watershed on the raw depth jumps. The watershed floods all it can
   reach, across any step, and an invalid area is a plateau to it (no step within it):
   the first label into one ran on across it to band pixels of other leaves far away,
   and a region of 64 seed pixels could hold 4388 in 152 pieces all over the frame (then
   thrown out as too big). What of a label no longer joins its seed (`kernels.seed_reach`)
   is a region of its own, one per connected piece (`stray_regions`): a blade seen only
   past occluders' edges, all band, or a branch's rounded side, so a region without a
   smooth pixel scores its thickness against `seedless_thickness_scale` x the limit (the
   merge still takes such pixels for the label that reached them: a twig across a blade
   keeps its two fragments neighbours). Held out (seeds 1000-1009), recall / precision:
   indoor 0.945 / 0.902 -> 0.962 / 0.908, at home 0.865 / 0.892 -> 0.912 / 0.891,
   outdoor 0.764 / 0.883 -> 0.787 / 0.890, and the errors fell on every range (indoor
   midrib 18.4 -> 17.4 deg, home normal 4.6 -> 3.6 deg, outdoor stem median 16.4 -> 15.0
   mm); tuning seeds 0-29 indoor 0.885 / 0.888 -> 0.918 / 0.902, at home 0.861 / 0.902
   -> 0.899 / 0.895, outdoor 0.704 / 0.852 -> 0.731 / 0.854; the small leaves of the
   world's clementine canopy (held out, indoors) 0.776 / 0.886 -> 0.840 / 0.920.
6. `fit`, all regions at once (labelled sums with `np.bincount`, or in one compiled pass
   each where `kernels` can, batched `eigh`; no per-region Python loop except for the few
   regions that are split):
   - speckle: regions under `min_pixels`, or under `min_area_fraction` of the smallest
     leaf's length x width at their depth, are dropped before anything else;
   - surface: a region bigger than `surface_area_m2` (about three of the largest
     leaves) and flat, thinner than `surface_thickness_m` less the depth noise, is a
     wall, a board or the ground: it is dropped (its pixels stay obstacles). Split, its
     pieces were flat leaf-sized patches: a noisy wall filling the frame at 0.8, 1.2
     and 1.6 m gave 68, 1027 and 857 "leaves" (0, 0 and 3 now; at 2.5 m, beyond the
     working range, the noise breaks it into pieces before this test and 875 remain);
   - split: a region bigger or longer than the largest leaf is split by a
     distance-transform watershed (one marker per core wider than `split_core_m`; on
     every other row and column where the region's box is large);
   - plane split: touching leaves at different angles, too near in depth for an edge
     (outdoors a step of a few mm is noise), are one region whose interior normals fall
     in two groups. Such a region (2-means of its interior normals, all regions at once;
     groups at least `plane_split_deg` apart, the smaller 15 % of it or more, not
     suspiciously clean, see `_split_planes_all`) is cut between the groups, and each
     part may be cut again. The parts share a `region` id: their seam is no seen edge,
     and perception counts it in their hidden outline. On the tuning scenes (seeds 0-19),
     without -> with it: recall indoors 0.810 -> 0.845, outdoors 0.577 -> 0.622;
     precision 0.909 -> 0.896 and 0.846 -> 0.855. A blade cupped past ~30 deg at its
     margins would be split too (the world's go to 25 deg);
   - plane: unweighted PCA (on every other pixel), then the points within 3 sigma(z) +
     2 mm of that plane are refitted with weights z^2 (the area a pixel covers), less the
     covariance that the depth noise adds along each pixel's ray (`plane_denoise`: far
     away the noise is a blade's width and tipped the normal towards the rays; tuning
     seeds 0-99 outdoors, recall / precision / normal 0.612 / 0.840 / 13.3 deg -> 0.706 /
     0.822 / 9.0 deg; held out, seeds 1000-1009, 0.703 / 0.866 / 10.2 deg -> 0.767 /
     0.864 / 7.6 deg; indoors and at home recall and precision within 0.002; the merge's
     test of a union's thickness less it too, which far away had kept every blade's
     fragments apart: 0.706 / 0.822 -> 0.698 / 0.852 and, held out, 0.767 / 0.864 ->
     0.764 / 0.883);
   - merge: fragments of one blade (cut in two by an occluding petiole or twig, or by a
     crease) join: regions within `merge_gap_m` of each other in the image whose planes
     agree (normals within `merge_angle_deg`, grown by `merge_angle_se` standard errors
     of the two normals: far away, two fragments of one blade have normals good to a
     median 17 deg together;
     centroids within `merge_offset_m` + sigma of each other's plane), where, where
     they meet, the pixels on one region's plane also lie on the other's
     (`merge_agree`; an overlap puts the front blade's margin in front of the rear
     one's plane), and whose union is still one leaf (length, width,
     aspect, thickness); best pairs first, the moments of a union from its parts'. This
     gives the blade centroid, the normal
     (z, towards the camera), the long in-plane axis (x); length and width from the
     outline's second moments (an obovate blade is 4.16 sigma long and 4.08 sigma
     wide), thickness from the residuals less the depth noise along the normal and
     `thickness_sure` standard errors of the residual variance (noise x sqrt(2 / n));
   - score: soft shape priors (length, width, aspect ratio, thickness / width) times an
     occlusion term (the fraction of the 2-pixel ring around the region that lies in
     front of its plane: a patch of background seen through a gap is behind all its
     neighbours), a gate term (the fraction of that ring that lies just beyond the range
     gate, within one jump threshold of it: the gate cut a surface that runs on there, the
     ground outdoors; a blade ends at its outline; over `max_gated_ring` scores 0) and a
     cylinder term (the curvature across, of h = a x^2 + b y^2 fitted
     to the offsets from the plane, less one standard error: branches and twigs, 4-12 mm
     in radius, bend across far more than a blade; over `max_cross_curvature` scores 0);
     regions under `min_score` are dropped, and so are those a learned test calls no
     leaf (`nonleaf_max_p`: a logistic regression on the tuning scenes over the area,
     the roughness about the curvature fit and thickness / width; it drops duplicate
     fragments, branch strips and regions of two surfaces, and with them detections of
     mostly hidden leaves: held out, precision indoors 0.908 -> 0.924, at home 0.891 ->
     0.905, outdoors 0.868 -> 0.874, recall 0.962 -> 0.959, 0.912 -> 0.909, 0.832 ->
     0.827);
   - midrib: the long axis turns (by up to `curvature_turn_max_deg`, weighted by the
     significance) to the nearer principal direction of the blade's curvature (h = a x^2
     + b y^2 + t x y): a blade bends along its midrib and cups across it whatever part of
     it is seen, while an oblique occluder tilts the outline's axis (seeds 0-99 indoor,
     unflipped leaves: midrib error median 6.7 -> 3.1 deg, mean 12.7 -> 9.8 deg).
7. Stem end: the sign of x is a vote of antisymmetric cues, weights fitted by logistic
   regression on the tuning scenes (seeds 0-99: about 92 % right indoors, 91 % outdoors):
   - `towards_weight`: tips are held out of the canopy towards the viewer, so the tip
     end is the nearer one (tanh of -x_z / 0.15);
   - `logit_weight`: the obovate outline's mass lies towards the tip: the mean logit of
     the position along x between the outline's 1st and 99th percentiles;
   - `widen_weight`: the outline widens towards the tip;
   - `support_weight`: a leaf grows out of the canopy. Beyond its stem end the blade's
     plane, carried on, runs into the petiole, the branch and the canopy around them,
     which the depth image shows at or in front of that plane; beyond a tip held out
     into the open it shows only what lies behind, or nothing in range. Per end, the
     fraction of samples on the midline 10-100 mm beyond the outline (full-resolution
     depth) that lie no more than 4 sigma + 3 mm behind the plane; invalid samples are
     left out (petioles drop out), but an end with too few valid ones counts the
     missing ones as open. This cue compares each end with the leaf's surroundings
     rather than with the camera's axis, so it also holds when the view is oblique; it
     replaced a 2-20 mm "something behind the plane" cue (flips on seeds 0-99: indoor
     9.9 -> 7.7 %, outdoor 14.5 -> 9.0 %, with the weights refitted);
   - `skew_weight`, `thin_vote_weight` (off by default): the outline's third moment, and
     thin unsmooth structures at the leaf's depth leaving one end.
   The stem point is the outline's midline at the stem end (the 1st percentile along x),
   carried on by `stem_extension` x length, on the blade's own surface there (the
   offset from the plane of the pixels near the stem end, carried on along x: a bent
   blade's base lies off the plane through its centroid).
8. Outline (`_outline`, `outline_prior` > 0): the moments give the seen part of a blade,
   and a part under a nearer leaf or touching a neighbour at its own depth is not seen.
   Per region, an ellipse in its plane through the outline where the blade is seen to
   end (valid pixels 2-4 pixels out that lie behind its plane by 3 sigma + 3 mm, or just
   beyond the range gate) and around all its boundary pixels, with priors on its
   semi-axes (the moments') and aspect (all regions at once: Levenberg-Marquardt on
   labelled sums, `kernels.outline_system`). Where it fits, it gives the midrib's
   direction, the length and width, and the stem point (its end, carried on by
   `outline_stem_extension` x the semi-axis: an obovate base is a narrow cusp the
   ellipse falls short of); the centroid is the seen part's and the hidden part's (the
   ellipse less what is seen, the blade filling `outline_fill` of it) by area, so a
   blade seen whole keeps its own. Not for the parts of a split region, nor where the
   depth noise makes the samples unsure (`outline_max_margin_m`: outdoors beyond about
   0.63 m). Bench perception, seeds 1000-1009, without -> with: indoor position 8.0 ->
   6.4 mm, midrib 18.5 -> 16.9 deg, stem median 9.5 -> 7.2 mm; at the robot's home
   range 8.3 -> 8.0 mm, 23.2 -> 23.0 deg, but 11.2 -> 12.2 mm; outdoors 8.8 -> 8.7 mm,
   24.0 -> 24.1 deg, 16.8 -> 16.2 mm.
9. `dedup` (`_drop_duplicates`, `dedup_angle_deg` > 0): of two detections on one plane
   whose union is no longer than a leaf (`dedup_max_length_m`), the one with fewer points
   is dropped and its pixels stay blade. They are mostly a blade seen on both sides of an
   occluder, which step 6's merge cannot join since the parts do not touch; they were the
   largest share of the false detections.

Detections are sorted by score, best first. `points` counts the (decimated) depth
pixels of the blade fit; `pixel_indices` are the flat indices of the full-resolution
pixels under them.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation

from .cloud import as_points, validate_intrinsics
from .errors import CloudTooLargeError, IntrinsicsMismatchError, InvalidInputError, ParamsError
from .kernels import (
    EdgeTerms,
    block_pixels,
    block_stats,
    box_mean,
    curvature_sums,
    depth_in_range,
    edge_mask,
    group_fit_sums,
    image_normals,
    label4,
    label_stats,
    normal_sums,
    outline_system,
    project,
    range_gate,
    seed_reach,
    split_sides,
    warm_up,
    watershed_ift,
)
from .kernels import moments as _moments
from .occlusion import label_edges
from .types import Detection, DetectionResult, Intrinsics

# Outline moments of the avocado blade (half-width ~ u^0.8 (1-u)^0.5): length / sigma
# along the midrib and width / sigma across it.
LENGTH_PER_SIGMA = 4.16
WIDTH_PER_SIGMA = 4.08
_MAY_BE_ZERO = (
    "min_score",
    "stem_extension",
    "depth_unit_m",
    "skew_weight",
    "widen_weight",
    "thin_vote_weight",
    "towards_weight",
    "logit_weight",
    "support_weight",
    "support_min_valid",
    "curvature_axis_z",
    "stem_surface_max",
    "thickness_sure",
    "max_jump_sigma_px",
    "plane_split_deg",
    "plane_split_depth",
    "plane_split_clean",
    "outline_prior",
    "outline_stem_extension",
    "edge_tilt_max_deg",
    "max_normal_noise_deg",
    "merge_angle_se",
    "nonleaf_area_weight",
    "nonleaf_rough_weight",
    "nonleaf_thickness_weight",
    "dedup_angle_deg",
)
_EMPTY_STAGES = ("prepare", "smooth", "normals", "edges", "label", "fit", "dedup")


@dataclass(frozen=True)
class LeafSegParams:
    """Parameters of `LeafSegDetector`; checked when made. Distances in metres."""

    # Sensor noise model sigma(z) = z^2 * subpixel / (fx * baseline) * noise_factor.
    subpixel: float = 0.08
    baseline_m: float = 0.050
    noise_factor: float = 1.5  # sunlight and real units are noisier than the datasheet
    depth_unit_m: float = 0.001
    min_range_m: float = 0.10
    max_range_m: float = 3.0
    # Range gate: depths more than this behind the nearest surface (the 1st percentile
    # of the valid depths) are background (walls, ground, far trees).
    max_depth_span_m: float = 0.35
    # Decimate only while a decimated pixel stays under this footprint at z_ref.
    max_pixel_m: float = 0.0015
    # Foreground depth: this percentile of the valid depths sets the window sizes.
    foreground_percentile: float = 25.0
    normal_noise_deg: float = 4.0
    max_window_m: float = 0.012  # the smoothing window spans no more than this, except:
    # far away (outdoors beyond about 1 m) a window of max_window_m leaves the normals
    # too noisy to tell two blades' planes apart (22 deg at 1.2 m, 50 deg at 1.3 m: 5
    # and 3 pixels), and there the window grows as far as it must to keep their noise
    # under this (0: max_window_m holds). With it the normal-edge test, 4x the normals'
    # noise or more, runs far away too (at about 31 deg at 1.3 m: before, 200 deg, off).
    # Tuning seeds 0-29 outdoors, recall / precision, off -> 8 / 10 / 11 deg: 0.731 /
    # 0.854 -> 0.766 / 0.846, 0.771 / 0.839, 0.769 / 0.838 (6 deg: 0.737 / 0.845, the
    # frames at 0.8-0.95 m lost leaves). Indoors and at the robot's home range the window
    # stays under max_window_m: nothing changes there.
    max_normal_noise_deg: float = 10.0
    # Work on block means of decimation x decimation pixels (images >= 400 px wide).
    decimation: int = 2
    # Edges.
    depth_edge_sigmas: float = 5.0
    # A blade seen obliquely bends more per pixel than one seen face on: the second
    # difference's allowance for a blade's curvature grows as 1 / cos(tilt)^edge_tilt_power
    # (tilt: between its normal and the line of sight), up to edge_tilt_max_deg (0: off).
    # Chosen on tuning seeds 0-29, recall / precision, off -> 72.5 deg, power 2: indoor
    # 0.853 / 0.896 -> 0.885 / 0.887, home 0.852 / 0.897 -> 0.862 / 0.898, outdoor 0.620 /
    # 0.848 -> 0.626 / 0.845 (power 3: 0.884 / 0.887, 0.863 / 0.888, 0.630 / 0.840; 78.5
    # deg, power 3: 0.887 / 0.888 indoors; the tilt along each difference's own direction,
    # power 3: 0.868 / 0.883 indoors). Seeds 0-99: indoor 0.876 / 0.895 -> 0.897 / 0.894,
    # home 0.858 / 0.892 -> 0.867 / 0.892, outdoor 0.609 / 0.841 -> 0.612 / 0.840.
    edge_tilt_max_deg: float = 72.5
    edge_tilt_power: float = 2.0
    normal_edge_deg: float = 28.0
    jump_sigmas: float = 6.0
    jump_pixels: float = 3.0
    # The noise in the jump threshold counts at most this many pixel footprints. Far away
    # (0.5-1.6 m) the noise outgrows the footprint, and a threshold that grows with it let
    # the watershed grow regions over the steps between leaves a few cm apart. 0: the
    # footprint term alone; a large value (100): the noise uncapped, as before.
    max_jump_sigma_px: float = 1.0
    min_valid_fraction: float = 0.6
    # The band pixels that the watershed's labels reach only across an invalid area or
    # a jump, cut off from their own seed: regions of their own (False: dropped).
    stray_regions: bool = True
    # Thin structures narrower than this are cut.
    cut_width_m: float = 0.004
    # Leaf priors (FACTS.md: length 54-150 mm, width 24-86 mm), with room for partly
    # hidden blades (at least half visible) and for measurement error.
    min_length_m: float = 0.022
    max_length_m: float = 0.175
    min_width_m: float = 0.010
    max_width_m: float = 0.10
    max_aspect: float = 5.0
    max_thickness_ratio: float = 0.25  # residual thickness / width
    # ... times this for a region without a smooth pixel (see `_label`)
    seedless_thickness_scale: float = 0.5
    thickness_sure: float = 1.0
    # Regions with fewer pixels than this, or smaller than this fraction of the smallest
    # leaf's length x width at their depth, are speckle (dropped before fitting).
    min_pixels: int = 24
    min_area_fraction: float = 0.15
    split_core_m: float = 0.008
    # A region bigger than surface_area_m2 (about 3 of the largest leaves) that is flat,
    # thinner than surface_thickness_m, is a wall, a board or the ground, not leaves: it is
    # dropped (an obstacle), not split into leaf-sized pieces. A noisy wall filling the
    # frame at 0.8-1.6 m gave 68-1027 "leaves" (and up to 1.1 s) before, 0-3 with it.
    surface_area_m2: float = 0.05
    surface_thickness_m: float = 0.01
    # Two touching leaves at different angles, too near in depth for an edge (see
    # `_split_planes_all`): a region whose interior normals fall in two groups at least
    # plane_split_deg apart is split in two, and each part may be split again, to
    # plane_split_depth levels (0: off). The interior: the pixels whose neighbours out to
    # about plane_split_interior x the smoothing window (rows and columns) all lie in
    # their region (on the sample grid of every other row and column). A split
    # whose two groups fit the normals more than 1 / plane_split_clean times better than
    # a linear field of them is not taken: on the tuning scenes such splits cut one leaf
    # (its pieces both mostly one leaf), where those of two leaves fit 1.2-2.5 times
    # better. Seeds 0-19 (recall / precision), before the 15 % floor on the smaller
    # group: indoor 0.810 / 0.912 -> 0.851 / 0.900, outdoor 0.573 / 0.848 -> 0.606 /
    # 0.855 (at 20 deg 0.861 / 0.895 and 0.612 / 0.853; 30 deg 0.847 / 0.901 and 0.596 /
    # 0.852).
    plane_split_deg: float = 25.0
    plane_split_depth: int = 2
    plane_split_interior: float = 0.5
    plane_split_clean: float = 0.2
    grow_sigmas: float = 4.0
    # Stem-end vote (see the module docs): weights of its cues. Fitted by logistic
    # regression on the tuning scenes (seeds 0-99, both ranges pooled; 2-fold by seed).
    towards_weight: float = 1.1
    logit_weight: float = 1.75
    widen_weight: float = 0.65
    support_weight: float = 2.45
    # The midrib turns from the outline's long axis towards the blade's curvature
    # direction (see `_curvature_turn`) with the weight z^2 / (z^2 + curvature_axis_z^2),
    # z that direction's significance (0: the outline's axis). Off by default: at 5 it
    # improved the bench scenes (seeds 0-99 indoor: unflipped midrib mean 12.7 -> 9.8 deg,
    # flips 8.1 -> 7.4 %; held-out seeds 1000-1009 flips 4.4 -> 6.9 %), but on the demo's
    # first views (`leafbot bench capture`, seeds 41-80) it left fewer leaves viable and
    # fewer captured: 43 viable, 20 captured with it, 49 and 28 without.
    curvature_axis_z: float = 0.0
    # Turns of up to curvature_turn_full_deg are taken whole, falling to none at
    # curvature_turn_max_deg: an outline ~45 deg off the midrib is as near the width's
    # direction, and a turn to it would flip the midrib's line (flips on seeds 0-99
    # indoor: 7.4 % at 25/40, 8.2 % at 45/45).
    curvature_turn_full_deg: float = 25.0
    curvature_turn_max_deg: float = 40.0
    skew_weight: float = 0.0
    thin_vote_weight: float = 0.0
    # Support samples: on the midline from support_near_m to support_far_m beyond each
    # end of the outline, every support_step_m (past the petiole, 10-30 mm, into the
    # branch and the canopy around it); an end with fewer valid samples than
    # support_min_valid x their number counts the missing ones as open (no support).
    support_near_m: float = 0.010
    support_far_m: float = 0.100
    support_step_m: float = 0.004
    support_min_valid: float = 0.25
    # The narrow base of an obovate blade is thin in the image and loses pixels at depth
    # edges, so the points' stem end lies inside the blade: the stem point (and the length)
    # is extended beyond it by this fraction of the measured length. Measured on the tuning
    # scenes (seeds 12-23 indoor): the stem end sat a median 0.138 x length inside the blade.
    stem_extension: float = 0.13
    # The stem point is put on the blade's own surface (see `_stem_height`), carried on
    # from the pixels within 0.1 and stem_surface_span x length of the stem end; the
    # offset from the plane is clipped to stem_surface_max x length (0: on the plane). At
    # 0.08 the stem's error along the normal fell (seeds 0-99 indoor, median 2.7 -> 0.9 mm);
    # on stop 13's code bench capture (seeds 41-80) then fell from 49 viable, 28 captured to
    # 46 and 24, so it stayed off. On stop 15's code, at 0.04: bench perception seeds
    # 1000-1009 indoor stem median 10.5 -> 9.9 mm (outdoor 17.9 -> 18.1), bench capture
    # seeds 11-40 34 / 23 -> 37 / 27, 41-80 65 / 50 -> 65 / 49 (0.08: 37 / 27, 64 / 48).
    stem_surface_span: float = 0.3
    stem_surface_max: float = 0.04
    stem_surface_prior: float = 0.02
    # Branches and twigs (radius 4-12 mm) are cylinders: a region that bends across its
    # width with a radius under 1 / max_cross_curvature is not a blade (avocado blades,
    # 24-86 mm wide, are nearly flat across); the score falls to zero from 0.7 x it.
    max_cross_curvature: float = 60.0
    # Fragments of one blade (see `_merge`): regions this close in the image (at z_ref),
    # with normals within merge_angle_deg and centroids within merge_offset_m (plus the
    # depth noise) of each other's plane, join while their union is one leaf.
    merge_gap_m: float = 0.004
    merge_angle_deg: float = 16.0
    # ... grown by this many standard errors of the two normals (their noise along the
    # normal over the points' spread across the blade), to at most merge_angle_max_deg:
    # far away (tuning seeds 0-29 outdoors, beyond 1 m), the pairs of fragments of one
    # blade had a combined standard error of 11 / 17 / 24 deg (quartiles; the smaller
    # fragment a median 39 px). 0: merge_angle_deg alone.
    # Tuning seeds 0-29 outdoors, with max_normal_noise_deg 10, recall / precision /
    # duplicate detections (a first form of the standard error): off 0.771 / 0.839 / 195,
    # 0.7: 0.763 / 0.849 / 152, 1: 0.759 / 0.854 / 133, 2: 0.750 / 0.857 / 116; as built,
    # 1: 0.757 / 0.853 / 135.
    merge_angle_se: float = 1.0
    merge_angle_max_deg: float = 30.0
    merge_offset_m: float = 0.003
    # After the fit, two detections whose planes agree (normals within dedup_angle_deg,
    # each centroid within dedup_offset_m of the other's plane) and whose union along the
    # larger one's midrib is at most dedup_max_length_m are taken for parts of one leaf
    # (mostly a blade seen on both sides of an occluder, which the region merge cannot
    # join: the parts do not touch): the one with fewer points is dropped, its pixels kept
    # as blade (`DetectionResult.blade_parts`). On the tuning seeds the duplicates lay a
    # median 43 mm apart, 8.1 deg and 3.1 mm off each other's plane, against 106 mm,
    # 41 deg and 54 mm for neighbouring leaves. Recall / precision, off -> on: indoor
    # seeds 0-19 0.908 / 0.916 -> 0.908 / 0.934, 20-39 0.932 / 0.927 -> 0.931 / 0.942;
    # home 0-19 0.889 / 0.898 -> 0.888 / 0.917; outdoor 0-19 0.761 / 0.858 -> 0.761 /
    # 0.862 (with the offset grown by one sigma of the depth noise: 0.745 / 0.871, distinct
    # far leaves dropped). dedup_angle_deg 0 turns it off.
    dedup_angle_deg: float = 15.0
    dedup_offset_m: float = 0.003
    dedup_max_length_m: float = 0.12
    # Where two regions meet, at least this fraction of the pixels on one's plane must
    # lie on the other's plane too (3 sigma + merge_offset_m).
    merge_agree: float = 0.6
    # The plane from the moments less the depth noise's covariance along the rays (see
    # `_ray_noise`; False: the moments as they are).
    plane_denoise: bool = True
    min_score: float = 0.3
    # A learned test of what is no leaf (duplicate fragments, branch strips, regions of two
    # surfaces): the chance a region is a false detection, from a logistic regression on
    # the tuning scenes (seeds 0-59 indoor, home and outdoor, 16377 detections; positives
    # the false ones) over its area against the frame's (the median of its leaves': a
    # canopy of small leaves is not all fragments), the roughness of its points about the
    # curvature fit (their residual over the depth noise along the normal) and its
    # thickness over width: logit = area_weight ln(median area / area) + rough_weight
    # ln(rough) + thickness_weight t / w - offset. Regions over nonleaf_max_p are dropped
    # (1: off). Cross-validated (weights from seeds 0-29, tested on 30-59, and the other
    # way round) at 0.35: precision indoors 0.906 -> 0.925 and 0.902 -> 0.920, at home
    # 0.893 -> 0.904 and 0.894 -> 0.903, outdoors 0.844 -> 0.850 and 0.852 -> 0.856,
    # losing 1-7 detections of leaves seen half or more per range (of 1000-1600). Tuning
    # seeds 0-29, recall / precision: indoor 0.918 / 0.902 -> 0.915 / 0.923, home 0.898 /
    # 0.894 -> 0.891 / 0.904, outdoor 0.765 / 0.852 -> 0.763 / 0.856; clementine indoors
    # (seeds 0-19) 0.819 / 0.908 -> 0.810 / 0.919 (a fixed area instead of the frame's:
    # 0.783 / 0.934). bench capture (the robot's config), viable / captured / collisions,
    # off -> on: seeds 11-140 186 / 149 / 20 -> 183 / 148 / 19, held out 141-270 189 / 143 /
    # 33 -> 190 / 147 / 31.
    nonleaf_max_p: float = 0.35
    nonleaf_offset: float = 2.651
    nonleaf_area_weight: float = 0.899
    nonleaf_rough_weight: float = 0.514
    nonleaf_thickness_weight: float = 3.877
    # Regions whose ring lies more than this fraction just beyond the range gate are
    # pieces of a surface the gate cut (the score falls to zero from half of it; 1: off).
    # Gated pixels outside the crop (the valid pixels' bounding box) are not counted.
    max_gated_ring: float = 0.1
    # The blade's extent beyond what is seen (see `_outline`): an ellipse through the
    # outline where the blade is seen to end (samples outline_gap_px + 1 to
    # outline_ring_px pixels out, outline_reach_px beyond it on average), around all its
    # pixels; priors of weight outline_prior (0: off) on its semi-axes (the moments') and
    # its aspect. Chosen on seeds 0-19 indoor with an earlier form of the fit (the
    # ellipse's centre as the centroid, no stem extension), position mm / stem median mm,
    # gap 1: ring 2, reach 1.7: 7.5 / 10.5; ring 3, reach 2.2: 7.0 / 10.1; ring 4, reach
    # 2.7: 6.9 / 10.2. Before that (gap 2, the semi-axis prior without the stem
    # extension): ring 4 / 8, reach 3 / 5: 6.8 / 10.7 and 7.1 / 11.7; prior 0.15 / 0.3 /
    # 0.6 at ring 4: 6.9 / 11.5, 6.8 / 10.7, 7.0 / 11.6.
    outline_prior: float = 0.3
    outline_aspect: float = 0.5
    outline_gap_px: int = 1
    outline_ring_px: int = 4
    outline_reach_px: float = 2.7
    outline_min_samples: int = 8
    # A blade fills this fraction of its ellipse (an obovate outline's area over the
    # ellipse of its length and width: 0.93 for the world's avocado, 0.94 its citrus).
    outline_fill: float = 0.93
    # The stem point: the ellipse's end, carried on by this fraction of its semi-axis.
    # Seeds 0-19 indoor, stem median (the earlier form above): 0 10.2 mm, 0.05 and 0.1
    # 9.4 mm, 0.2 10.3 mm.
    outline_stem_extension: float = 0.08
    # Where the depth noise makes the outline's samples unsure (3 sigma + 3 mm, the
    # margin behind the surface that marks the blade's end, over this), no ellipse.
    outline_max_margin_m: float = 0.01
    # Refuse inputs with more valid points than this (CloudTooLargeError).
    max_points: int = 2_000_000
    trace_pixels: bool = True

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type == "bool":
                if not isinstance(value, bool):
                    raise ParamsError(f"{f.name} must be true or false, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, int | float | np.number):
                raise ParamsError(f"{f.name} must be a number, got {value!r}")
            if f.type == "int" and int(value) != value:
                raise ParamsError(f"{f.name} must be an integer, got {value!r}")
            if not math.isfinite(value):
                raise ParamsError(f"{f.name} must be finite, got {value!r}")
            if value < 0 or (value == 0 and f.name not in _MAY_BE_ZERO):
                raise ParamsError(f"{f.name} must be positive, got {value!r}")
        for low, high in (
            ("min_range_m", "max_range_m"),
            ("min_length_m", "max_length_m"),
            ("min_width_m", "max_width_m"),
            ("support_near_m", "support_far_m"),
            ("curvature_turn_full_deg", "curvature_turn_max_deg"),
        ):
            if getattr(self, low) >= getattr(self, high):
                raise ParamsError(f"need {low} < {high}")
        if not 0 < self.foreground_percentile <= 100 or self.min_score > 1:
            raise ParamsError("foreground_percentile must be in (0, 100], min_score <= 1")
        if self.merge_angle_max_deg < self.merge_angle_deg:
            raise ParamsError("need merge_angle_deg <= merge_angle_max_deg")
        if self.max_gated_ring > 1:
            raise ParamsError("max_gated_ring must be in (0, 1] (1: off)")
        if self.nonleaf_max_p > 1:
            raise ParamsError("nonleaf_max_p must be in (0, 1] (1: off)")
        if not 0 < self.min_valid_fraction <= 1:
            raise ParamsError("min_valid_fraction must be in (0, 1]")
        if self.edge_tilt_max_deg >= 85:
            raise ParamsError("edge_tilt_max_deg must be under 85 (0: off)")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> LeafSegParams:
        """Build from a mapping (a config section); unknown keys raise ParamsError."""
        allowed = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - allowed
        if unknown:
            raise ParamsError(
                f"unknown LeafSegParams keys {sorted(unknown)}; allowed keys: {sorted(allowed)}",
                unknown=unknown,
                allowed=allowed,
            )
        types = {f.name: f.type for f in dataclasses.fields(cls)}
        fixed = {}
        for key, value in values.items():
            if types[key] == "int" and isinstance(value, float) and value.is_integer():
                value = int(value)
            elif types[key] == "float" and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            fixed[key] = value
        return cls(**fixed)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def jump_m(self, sigma_m: np.ndarray | float, pixel_m: np.ndarray | float) -> Any:
        """The depth step between neighbours that is an edge: `jump_sigmas` times the noise,
        the noise counted at most `max_jump_sigma_px` pixel footprints, plus `jump_pixels`
        footprints (a steep blade's own slope)."""
        # (Python floats keep a float32 array float32)
        cap = self.max_jump_sigma_px * pixel_m
        return self.jump_sigmas * np.minimum(sigma_m, cap) + self.jump_pixels * pixel_m

    def noise_terms(self, fx_px: float) -> tuple[float, float]:
        """(coef, floor) of the noise model: sigma(z) = sqrt((z^2 coef)^2 + floor)."""
        coef = self.subpixel * self.noise_factor / (fx_px * self.baseline_m)
        return coef, self.depth_unit_m**2 / 12.0

    def sigma_m(self, z_m: np.ndarray | float, fx_px: float) -> np.ndarray | float:
        """RMS depth noise at `z_m`, quantisation included."""
        coef, floor = self.noise_terms(fx_px)
        noise = np.square(z_m) * coef
        return np.sqrt(noise**2 + floor)


def parse_params(items: Sequence[str]) -> dict[str, Any]:
    """`key=value` strings (values as JSON where they parse, else strings) to a dict."""
    import json

    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ParamsError(f"expected key=value, got {item!r}")
        try:
            out[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.strip()] = raw
    return out


class _Clock:
    def __init__(self) -> None:
        self.start = self._last = time.perf_counter()
        self.timing_ms: dict[str, float] = {}

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timing_ms[stage] = self.timing_ms.get(stage, 0.0) + (now - self._last) * 1e3
        self._last = now

    def total(self) -> dict[str, float]:
        self.timing_ms["total"] = (time.perf_counter() - self.start) * 1e3
        return self.timing_ms


@dataclass
class _Frame:
    """The per-image arrays the stages share; `z`, `valid`, `k` are decimated by `d`."""

    full_k: Intrinsics
    full_z: np.ndarray  # raw depth, 0 where invalid (float32)
    full_valid: np.ndarray
    d: int = 1
    k: Intrinsics | None = None
    z: np.ndarray | None = None
    valid: np.ndarray | None = None
    z_ref: float = 0.0
    window: int = 3
    window_grown: bool = False  # past max_window_m, to keep the normals' noise down
    zs: np.ndarray | None = None
    n: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # unit normals, to camera
    smooth: np.ndarray | None = None
    jump_thr: np.ndarray | None = None  # the raw depth step that is an edge, per pixel
    # per pixel cut off from its label's seed (`_label`), that label (the rest 0)
    flooded_by: np.ndarray | None = None
    normal_edge_deg: float = 0.0
    v0: int = 0  # the crop's origin and width in the input image
    u0: int = 0
    image_width: int = 0
    # pixels just beyond the range gate (full resolution, cropped), and decimated
    full_gated: np.ndarray | None = None
    gated: np.ndarray | None = None
    # (region, flat image indices) of the split regions' parts in no detection (`_fit`)
    blade_parts: list[tuple[int, np.ndarray]] = dataclasses.field(default_factory=list)

    def sigma(self, params: LeafSegParams, z_m: np.ndarray | float) -> np.ndarray | float:
        """Noise of one (decimated) pixel at depth `z_m`."""
        return params.sigma_m(z_m, self.full_k.fx_px) / self.d


def _valid_sample(z: np.ndarray, valid: np.ndarray, step: int = 7) -> np.ndarray:
    """The depths of every `step`-th pixel that is valid: nearly the same percentiles as all
    of them, for `step` times less work. All the valid pixels where that leaves fewer than
    16 (a sparse frame, whose few valid pixels can all miss the stride)."""
    sample = z.reshape(-1)[::step][valid.reshape(-1)[::step]]
    return sample if sample.size >= 16 else z[valid]


class LeafSegDetector:
    """leafbot's default detector (see the module docs); implements `LeafDetector`.

    `score` in [0, 1] is the product of soft shape priors (length, width, aspect ratio,
    planarity), an occlusion term, a gate term and a cylinder term. The midrib x points
    from the stem to the tip; `stem_m` is the stem point (where the petiole meets the
    blade).
    """

    name = "default"

    def __init__(self, params: LeafSegParams | None = None) -> None:
        self.params = params if params is not None else LeafSegParams()
        warm_up()  # the compiled kernels, once per process (`kernels`)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> LeafSegDetector:
        return cls(LeafSegParams.from_dict(values))

    # ------------------------------------------------------------------ entry points

    def detect(
        self, depth_m: np.ndarray, intrinsics: Intrinsics | Sequence[float]
    ) -> DetectionResult:
        """Detect leaves in a depth image (H, W) in metres; 0 / NaN / inf = invalid."""
        clock = _Clock()
        k = validate_intrinsics(intrinsics)
        depth = np.asarray(depth_m)
        if depth.ndim != 2 or depth.shape != (k.height_px, k.width_px):
            raise IntrinsicsMismatchError(tuple(depth.shape), k.width_px, k.height_px)
        if not np.issubdtype(depth.dtype, np.floating):
            raise InvalidInputError(
                f"depth_m must be floating point metres, got dtype {depth.dtype}; "
                "scale integer depth units to metres first"
            )
        if depth.size > self.params.max_points:
            raise CloudTooLargeError(int(depth.size), self.params.max_points)
        return self._run(depth, k, clock)

    def detect_points(self, points_m: np.ndarray) -> DetectionResult:
        """Detect leaves in an unorganised (N, 3) camera-frame cloud.

        The cloud is projected into a virtual depth image (the nearest point per pixel,
        the focal length chosen so that a pixel is ~1 mm at the cloud's median depth but
        no finer than the points' density, at most 848 x 480) and segmented like a
        depth image; `pixel_indices` (and `blade_parts`' indices) are rows of the input.
        """
        clock = _Clock()
        points = as_points(points_m)
        if len(points) > self.params.max_points:
            raise CloudTooLargeError(len(points), self.params.max_points)
        with np.errstate(invalid="ignore"):
            finite = np.all(np.isfinite(points), axis=1) & (points[:, 2] > 1e-6)
        rows = np.flatnonzero(finite)
        pts = points[rows]
        if len(pts) < 16:
            return self._empty(clock, len(pts))
        xn, yn = pts[:, 0] / pts[:, 2], pts[:, 1] / pts[:, 2]
        lo = np.percentile(np.c_[xn, yn], 0.5, axis=0)
        hi = np.percentile(np.c_[xn, yn], 99.5, axis=0)
        span = np.maximum(hi - lo, 1e-6)
        fx = float(np.clip(np.median(pts[:, 2]) / 0.001, 50.0, 1e4))
        # No finer than the points' own density (a sparse cloud would leave holes).
        fx = min(fx, 0.7 * math.sqrt(len(pts) / (span[0] * span[1])))
        fx = min(fx, 846.0 / span[0], 478.0 / span[1])
        width = int(np.clip(np.ceil(span[0] * fx) + 2, 16, 848))
        height = int(np.clip(np.ceil(span[1] * fx) + 2, 16, 480))
        k = Intrinsics(fx, fx, 1.0 - lo[0] * fx, 1.0 - lo[1] * fx, width, height)
        u = np.round(xn * fx + k.cx_px).astype(np.int64)
        v = np.round(yn * fx + k.cy_px).astype(np.int64)
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        flat = v[inside] * width + u[inside]
        z = pts[inside, 2]
        order = np.lexsort((z, flat))  # nearest point first within each pixel
        flat, z, src = flat[order], z[order], rows[inside][order]
        first = np.r_[True, flat[1:] != flat[:-1]]
        depth = np.zeros(width * height, np.float32)
        depth[flat[first]] = z[first]
        source = np.full(width * height, -1, np.int64)
        source[flat[first]] = src[first]
        result = self._run(depth.reshape(height, width), k, clock)
        detections = []
        for det in result.detections:
            idx = det.pixel_indices
            mapped = None if idx is None else source[idx][source[idx] >= 0]
            detections.append(dataclasses.replace(det, pixel_indices=mapped))
        parts = [(r, source[idx][source[idx] >= 0]) for r, idx in result.blade_parts]
        return dataclasses.replace(
            result, detections=detections, input_points=len(rows), blade_parts=parts
        )

    # ------------------------------------------------------------------ pipeline

    def _empty(self, clock: _Clock, input_points: int) -> DetectionResult:
        for stage in _EMPTY_STAGES:
            clock.lap(stage)
        return DetectionResult([], clock.total(), input_points, {}, 0, {})

    def _run(self, depth: np.ndarray, k: Intrinsics, clock: _Clock) -> DetectionResult:
        p = self.params
        z, valid = depth_in_range(depth, p.min_range_m, p.max_range_m)
        n_valid = int(np.count_nonzero(valid))
        dropped = {"invalid": int(depth.size - n_valid)}
        if n_valid < 64:
            return self._empty(clock, n_valid)
        # Range gate: keep the canopy's front, drop what lies far behind it.
        z_near = float(np.percentile(_valid_sample(z, valid), 1.0))
        cutoff = z_near + p.max_depth_span_m
        # just beyond the gate: a surface that runs on past it (the ground) was cut by it
        # (the noise uncapped here: the gate term's tuning does not follow max_jump_sigma_px)
        band = p.jump_sigmas * p.sigma_m(cutoff, k.fx_px) + p.jump_pixels * cutoff / k.fx_px
        gated = range_gate(z, valid, cutoff, cutoff + band)  # (z and valid in place)
        dropped["background"] = n_valid - int(np.count_nonzero(valid))
        # Crop to the valid pixels' bounding box (the intrinsics follow).
        rows = np.flatnonzero(valid.any(axis=1))
        cols = np.flatnonzero(valid.any(axis=0))
        v0, v1, u0, u1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        kc = Intrinsics(k.fx_px, k.fy_px, k.cx_px - u0, k.cy_px - v0, u1 - u0, v1 - v0)
        # (the crop copied once: contiguous for every pass after, and for the kernels)
        z = np.ascontiguousarray(z[v0:v1, u0:u1])
        f = _Frame(kc, z, valid[v0:v1, u0:u1], v0=v0, u0=u0,
                   image_width=k.width_px, full_gated=gated[v0:v1, u0:u1])  # fmt: skip
        self._prepare(f)
        clock.lap("prepare")
        if f.z is None or int(np.count_nonzero(f.valid)) < 16:
            return self._empty(clock, n_valid)
        self._smooth(f)
        clock.lap("smooth")
        self._normals(f)
        clock.lap("normals")
        self._edges(f)
        clock.lap("edges")
        labels, n_regions = self._label(f)
        clock.lap("label")
        detections, rejected = self._fit(f, labels, int(n_regions))
        clock.lap("fit")
        detections.sort(key=lambda det: -det.score)
        detections, duplicates = self._drop_duplicates(detections)
        if duplicates:  # (their pixels stay blade, where they were traced)
            rejected["duplicate"] = len(duplicates)
            f.blade_parts = [
                *f.blade_parts,
                *((d.region, d.pixel_indices) for d in duplicates if d.pixel_indices is not None),
            ]
        clock.lap("dedup")
        return DetectionResult(detections, clock.total(), n_valid, dropped, int(n_regions),
                               rejected, f.blade_parts)  # fmt: skip

    def _drop_duplicates(
        self, detections: list[Detection]
    ) -> tuple[list[Detection], list[Detection]]:
        """Drop the smaller of two detections that are parts of one leaf (see
        `LeafSegParams.dedup_angle_deg`); largest first (points, then the given order).
        Returns the kept detections and the dropped ones, each in the given order."""
        p = self.params
        n = len(detections)
        if p.dedup_angle_deg <= 0 or n < 2:
            return detections, []
        pos = np.stack([d.position_m for d in detections])
        frames = Rotation.from_quat(np.stack([d.quat_xyzw for d in detections])).as_matrix()
        x, z = frames[:, :, 0], frames[:, :, 2]
        half = 0.5 * np.array([d.size_m[0] for d in detections])
        dv = pos[None, :, :] - pos[:, None, :]  # [i, j]: from i's centre to j's
        off = np.maximum(
            np.abs(np.einsum("ijk,ik->ij", dv, z)), np.abs(np.einsum("ijk,jk->ij", dv, z))
        )
        along = np.einsum("ijk,ik->ij", dv, x)  # j's centre along i's midrib
        union = np.maximum(half[:, None], along + half[None, :]) - np.minimum(
            -half[:, None], along - half[None, :]
        )
        same = (
            (np.abs(z @ z.T) >= math.cos(math.radians(p.dedup_angle_deg)))
            & (off <= p.dedup_offset_m)
            & (union <= p.dedup_max_length_m)
        )
        order = np.argsort(-np.array([d.points for d in detections]), kind="stable")
        kept = np.zeros(n, bool)
        for j in order:
            kept[j] = not (same[kept, j]).any()
        pairs = list(zip(detections, kept, strict=True))
        return [d for d, k in pairs if k], [d for d, k in pairs if not k]

    def _prepare(self, f: _Frame) -> None:
        """Foreground depth; decimate by `d` (block means of consistent valid pixels)."""
        p = self.params
        k = f.full_k
        sample = _valid_sample(f.full_z, f.full_valid)
        f.z_ref = float(np.percentile(sample, p.foreground_percentile))
        d = p.decimation if f.image_width >= 400 else 1
        while d > 1 and d * f.z_ref / k.fx_px > p.max_pixel_m:
            d -= 1
        f.d = d
        if d == 1:
            f.k, f.z, f.valid, f.gated = k, f.full_z, f.full_valid, f.full_gated
            return
        h, w = k.height_px // d, k.width_px // d
        if h < 4 or w < 4:
            f.d = 1
            f.k, f.z, f.valid, f.gated = k, f.full_z, f.full_valid, f.full_gated
            return
        if f.full_gated is not None:
            gf = f.full_gated[: h * d, : w * d]
            f.gated = np.logical_or.reduce([gf[i::d, j::d] for i in range(d) for j in range(d)])
        total, count, hi, lo = block_stats(f.full_z, d)
        with np.errstate(invalid="ignore", divide="ignore"):
            zd = total / count
        thr = p.jump_m(p.sigma_m(zd, k.fx_px), d * zd / k.fx_px)
        valid = (count * 2 >= d * d) & (hi - lo <= thr)
        f.valid = valid
        if f.gated is not None:
            f.gated &= ~valid  # a block that is valid is not beyond the gate
        f.z = np.where(valid, zd, 0.0).astype(np.float32)
        f.k = Intrinsics(k.fx_px / d, k.fy_px / d, (k.cx_px - (d - 1) / 2) / d,
                         (k.cy_px - (d - 1) / 2) / d, w, h)  # fmt: skip

    def _smooth(self, f: _Frame) -> None:
        p = self.params
        pixel_m = f.z_ref / f.k.fx_px
        sigma = float(f.sigma(p, f.z_ref))
        n2 = 3.5 * sigma / pixel_m / math.tan(math.radians(p.normal_noise_deg))
        n_cap = max(3, int(p.max_window_m / pixel_m))
        n_max = n_cap
        if p.max_normal_noise_deg:
            # (far away: the window that keeps the normals' noise under the limit)
            need = 3.5 * sigma / pixel_m / math.tan(math.radians(p.max_normal_noise_deg))
            n_max = max(n_max, math.ceil(math.sqrt(need)))
        n = int(np.clip(math.ceil(math.sqrt(n2)), 3, n_max)) | 1
        f.window = n
        f.window_grown = n > (n_cap | 1)
        achieved_deg = math.degrees(math.atan(3.5 * sigma / pixel_m / n**2))
        f.normal_edge_deg = max(p.normal_edge_deg, 4.0 * achieved_deg)
        count = box_mean(f.valid.astype(np.float32), n)
        total = box_mean(f.z, n)
        with np.errstate(invalid="ignore", divide="ignore"):
            f.zs = np.where(count > 0, total / np.maximum(count, 1e-6), 0.0).astype(np.float32)
        f.smooth = count >= p.min_valid_fraction

    def _normals(self, f: _Frame) -> None:
        k = f.k
        uu, vv = _ray_grid(k, f.zs.shape)
        f.n = image_normals(f.zs, f.window // 2, uu, vv, k.fx_px, k.fy_px)

    def _edges(self, f: _Frame) -> None:
        """The smooth pixels: no depth edge, crease or raw jump in their window (the tests:
        `kernels.edge_mask`), opened to cut bridges narrower than cut_width_m."""
        p = self.params
        k = f.k
        s = f.window
        uu, vv = _ray_grid(k, f.zs.shape)
        # Second differences across non-overlapping windows: zero on any plane. The noise
        # of three window means, and a blade's own curvature (per pixel, more where it is
        # seen obliquely: see edge_tilt_max_deg). A window grown past max_window_m (far
        # frames) spans more than a narrow blade (31 mm wide at 1.3 m: 10 pixels): a shift
        # that lands on no surface (its window under min_valid_fraction valid) says nothing
        # of an edge there, and is not taken as one. Not where the window is not grown:
        # indoors (tuning seeds 0-29) it cost precision 0.902 -> 0.891 for recall 0.918 ->
        # 0.923, as branches beside invalid bands turned smooth.
        noise_coef, noise_floor = p.noise_terms(f.full_k.fx_px)
        terms = EdgeTerms(
            window=s,
            fx_px=k.fx_px,
            noise_coef=noise_coef,
            noise_floor=noise_floor,
            decimation=f.d,
            bend_coef=0.05 * s,
            min_cos=math.cos(math.radians(p.edge_tilt_max_deg)),
            tilt_power=p.edge_tilt_power if p.edge_tilt_max_deg > 0 else 0.0,
            d2_sigmas=p.depth_edge_sigmas * 2.45 / s,
            cos_edge=math.cos(math.radians(f.normal_edge_deg)),
            jump_sigmas=p.jump_sigmas,
            jump_pixels=p.jump_pixels,
            jump_cap_px=p.max_jump_sigma_px,
            grown=f.window_grown,
        )
        smooth, f.jump_thr = edge_mask(f.zs, f.z, f.valid, f.smooth, f.n, uu, vv, terms)
        # Opening: cut bridges narrower than cut_width_m at z_ref.
        side = round(p.cut_width_m * k.fx_px / f.z_ref)
        if side >= 2:
            eroded = box_mean(smooth.astype(np.float32), side) > 0.999
            smooth &= box_mean(eroded.astype(np.float32), side) > 1e-3
        f.smooth = smooth

    def _label(self, f: _Frame) -> tuple[np.ndarray, int]:
        """Components of the smooth pixels, grown over the edge bands by a watershed on
        the raw depth's jumps (in units of their threshold): each band pixel joins the
        region it reaches over the smallest jumps. Invalid pixels stay unlabelled."""
        seeds, n = label4(f.smooth)
        if n == 0:
            return seeds, 0
        z = f.z
        thr = f.jump_thr  # (from `_edges`)
        jump = np.zeros_like(z)
        dh = np.abs(z[:, 1:] - z[:, :-1])
        dv = np.abs(z[1:, :] - z[:-1, :])
        jump[:, 1:] = dh
        np.maximum(jump[:, :-1], dh, out=jump[:, :-1])
        np.maximum(jump[1:, :], dv, out=jump[1:, :])
        np.maximum(jump[:-1, :], dv, out=jump[:-1, :])
        with np.errstate(invalid="ignore", divide="ignore"):
            cost = np.clip(jump / np.maximum(thr, 1e-6) * 64.0, 0, 254).astype(np.uint8)
        cost[~f.valid] = 255
        grown = watershed_ift(cost, seeds.astype(np.int32))
        # A band pixel reached only over a real jump is not part of the surface.
        grown[~f.valid | (cost >= 64) & ~f.smooth] = 0
        # The watershed floods all it can reach, over any step: an invalid area is a
        # plateau (no step within it), so the first label into one runs on across it to
        # band pixels far away, whose own steps are small. What of a label no longer joins
        # its seed is a surface of its own (a blade all edge band) or nothing.
        stray = (grown > 0) & ~seed_reach(grown, f.smooth)  # (the seeds are the smooth pixels)
        # (the merge still takes a thin occluder's pixels for the label that reached
        # them, so that the two fragments of a blade it crosses are neighbours)
        f.flooded_by = np.where(stray, grown, 0)
        if self.params.stray_regions:
            extra, n_extra = label4(stray)
            grown[stray] = extra[stray] + n
            n += n_extra
        else:
            grown[stray] = 0
        return grown, int(n)

    def _fit(
        self, f: _Frame, labels: np.ndarray, n_regions: int
    ) -> tuple[list[Detection], dict[str, int]]:
        """All regions at once: labelled sums (bincount) give each region's moments."""
        p = self.params
        k = f.k
        rejected = {"small": 0, "surface": 0, "shape": 0, "score": 0, "nonleaf": 0}
        if n_regions == 0:
            return [], rejected
        w = labels.shape[1]
        counts, zsum, boxes = label_stats(labels, f.z, n_regions + 1)
        zmean = zsum / np.maximum(counts, 1)
        pix = np.maximum(zmean, 1e-3) / k.fx_px
        # Speckle: fewer pixels than a small fraction of the smallest leaf at its depth.
        min_area = p.min_area_fraction * p.min_length_m * p.min_width_m
        min_px = np.maximum(p.min_pixels, min_area / pix**2)
        keep = counts >= min_px
        keep[0] = False
        rejected["small"] = int(n_regions - np.count_nonzero(keep))
        ids = np.flatnonzero(keep)
        if len(ids) == 0:
            return [], rejected
        remap = np.zeros(n_regions + 1, np.int32)
        remap[ids] = np.arange(1, len(ids) + 1, dtype=np.int32)
        lab = remap[labels]
        n = len(ids)
        # Split regions too big or too long for one leaf (few: a loop is fine).
        area = counts[ids] * pix[ids] ** 2
        slices = [boxes[i] for i in ids]
        extent = np.array([max(s[0].stop - s[0].start, s[1].stop - s[1].start) for s in slices])
        extent_m = extent * pix[ids]
        big = (area > 0.75 * p.max_length_m * p.max_width_m) | (extent_m > p.max_length_m)
        for i in np.flatnonzero(big):
            vs, us = slices[i]
            crop = lab[vs, us]
            mask = crop == i + 1
            if area[i] > p.surface_area_m2 and self._flat(f, mask, vs, us):
                crop[mask] = 0  # a wall, a board or the ground: no leaves (an obstacle)
                rejected["surface"] += 1
                continue
            parts = self._split(f, mask, vs, us)
            for part in parts[1:]:
                if part.any():
                    n += 1
                    crop[part] = n
        group = np.zeros(n + 1, np.int64)
        if p.plane_split_deg > 0 and p.plane_split_depth > 0:
            n, group = self._split_planes_all(f, lab, n, slices, min_px[ids])
        # Per-pixel points of every region.
        idx = np.flatnonzero(lab.reshape(-1) > 0)
        lp = lab.reshape(-1)[idx].astype(np.int64)
        zp = f.z.reshape(-1)[idx].astype(np.float64)
        rr, cc = np.divmod(idx, w)
        pts = np.empty((len(idx), 3))
        pts[:, 0] = (cc - k.cx_px) * zp / k.fx_px
        pts[:, 1] = (rr - k.cy_px) * zp / k.fy_px
        pts[:, 2] = zp
        m = n + 1
        # Pass 1: plane by unweighted PCA; keep the points near it.
        # (every other pixel: the plane only picks the inliers; all pixels where that
        # leaves a region fewer than 12)
        half = ((rr + cc) & 1) == 0  # a checkerboard: by position, whatever else is in view
        cnt1, centre, cov = _moments(lp, pts, None, m, select=half)
        few = np.flatnonzero(cnt1 < 12)
        if len(few):
            sel1 = np.isin(lp, few)
            _, c_few, v_few = _moments(lp, pts, None, m, select=sel1)
            centre[few], cov[few] = c_few[few], v_few[few]
        _, vecs = _eigh(cov)
        normal = vecs[:, :, 0]
        off = np.abs(project(lp, pts, centre, (normal,))[0])
        sig_p = f.sigma(p, zp)  # each point's depth noise
        inl = off <= 3.0 * sig_p + 0.002
        inl = np.flatnonzero(inl)  # (the mask counted once for the five)
        lp, pts, zp, idx, sig_p = lp[inl], pts[inl], zp[inl], idx[inl], sig_p[inl]
        # Pass 2: each pixel covers an area ~ z^2 on the blade: weight by it.
        wts = zp**2
        wsum, centre, cov = _moments(lp, pts, wts, m)
        noise = self._ray_noise(lp, pts, sig_p, wts, m)
        vals, vecs = _eigh(cov if noise is None else cov - noise)
        # Fragments of one blade (cut by an occluding petiole, twig or crease) join.
        lab_near = lab
        if f.flooded_by is not None:
            # (the few flooded pixels written over a copy: no pass over the whole image)
            lab_near = lab.copy()
            flooded = np.flatnonzero(f.flooded_by > 0)
            lab_near.reshape(-1)[flooded] = remap[f.flooded_by.reshape(-1)[flooded]]
        # The depth noise's variance (weighted as the points) and the points per region.
        # Each normal's standard error, for the merge: the noise along it over the points'
        # spread across the blade (the tilt about the long axis, the less sure one).
        noise_sum = np.bincount(lp, wts * np.square(sig_p), m)
        npts = np.bincount(lp, minlength=m)
        noise_var = noise_sum / np.maximum(wsum, 1e-300)
        spread = np.maximum(vals[:, 1], 1e-8) * np.maximum(npts, 1)
        normal_se = np.sqrt(noise_var * np.square(vecs[:, 2, 0]) / spread)
        root = self._merge(f, lab_near, wsum, centre, cov, vecs[:, :, 0], noise, normal_se)
        if root is not None:
            lp, lab = root[lp], root[lab]
            # a union with a split region's part is a part of that region
            joined = np.zeros(m, np.int64)
            np.maximum.at(joined, root, group)
            group = joined
            # The union's moments from its parts' (they add as raw sums).
            raw1 = np.zeros((m, 3))
            raw2 = np.zeros((m, 3, 3))
            np.add.at(raw1, root, wsum[:, None] * centre)
            np.add.at(
                raw2, root, wsum[:, None, None] * (cov + centre[:, :, None] * centre[:, None, :])
            )
            if noise is not None:
                raw_n = np.zeros((m, 3, 3))
                np.add.at(raw_n, root, wsum[:, None, None] * noise)
            wsum = np.bincount(root, wsum, m)
            npts = np.bincount(root, npts, m).astype(np.int64)
            inv = 1.0 / np.maximum(wsum, 1e-300)
            noise_var = np.bincount(root, noise_sum, m) * inv
            centre = raw1 * inv[:, None]
            cov = raw2 * inv[:, None, None] - centre[:, :, None] * centre[:, None, :]
            if noise is not None:
                noise = raw_n * inv[:, None, None]
            vals, vecs = _eigh(cov if noise is None else cov - noise)
        if noise is not None:
            # the spread of the points themselves along the axes the noise hid
            vals = np.einsum("kia,kij,kja->ka", vecs, cov, vecs)
        vals = np.maximum(vals, 0.0)
        xax, yax, zax = vecs[:, :, 2], vecs[:, :, 1], vecs[:, :, 0]
        away = np.einsum("ij,ij->i", zax, -centre) < 0
        zax[away] = -zax[away]
        length = LENGTH_PER_SIGMA * np.sqrt(vals[:, 2])
        width = WIDTH_PER_SIGMA * np.sqrt(vals[:, 1])
        # Thickness from the residuals, less the depth noise (along the normal).
        cos_n = np.abs(zax[:, 2])
        # less `thickness_sure` standard errors of that variance (2 / n of it, squared):
        # far away, where the noise is a blade's own thickness, its estimate is noisy
        noise_n = noise_var * cos_n**2
        sure = p.thickness_sure * noise_n * np.sqrt(2.0 / np.maximum(npts, 1))
        thickness = 4.0 * np.sqrt(np.maximum(vals[:, 0] - noise_n - sure, 0.0))
        # A region without a smooth pixel (all edge band): a blade seen only past
        # occluders' edges, or a twig's or branch's rounded side; such blades lie flat.
        n_smooth = np.bincount(lp, f.smooth.reshape(-1)[idx], m)
        thick_scale = np.where(n_smooth == 0, p.seedless_thickness_scale, 1.0)
        thick_ratio = thickness / np.maximum(width, 1e-9)
        # Each region's footprint (m^2): its points' pixel areas over the view's cosine.
        cos_v = np.abs(np.einsum("ij,ij->i", zax, centre))
        cos_v /= np.maximum(np.linalg.norm(centre, axis=1), 1e-9)
        area_m2 = wsum / (k.fx_px * k.fy_px) / np.maximum(cos_v, 0.2)
        ok = (
            (npts >= p.min_pixels // 2)
            & (length >= p.min_length_m * 0.6)
            & (length <= p.max_length_m * 1.3)
            & (width >= p.min_width_m * 0.6)
            & (width <= p.max_width_m * 1.3)
        )
        ok[0] = False
        score = (
            _ramps(length, p.min_length_m * 0.6, p.min_length_m)
            * _ramps(-length, -p.max_length_m * 1.3, -p.max_length_m)
            * _ramps(width, p.min_width_m * 0.6, p.min_width_m)
            * _ramps(-width, -p.max_width_m * 1.3, -p.max_width_m)
            * _ramps(-length / np.maximum(width, 1e-9), -p.max_aspect * 1.4, -p.max_aspect)
            * _ramps(
                -thick_ratio / thick_scale,
                -p.max_thickness_ratio * 1.6,
                -p.max_thickness_ratio,
            )
        )
        # The ring: valid pixels of other regions or of none within 2 px of a region; and
        # the pixels just beyond the range gate within 2 px (the gate term, below).
        gate_on = f.gated is not None and p.max_gated_ring < 1.0 and bool(f.gated.any())
        rings = _ring(lab, 2, f.valid, *((f.gated,) if gate_on else ()))
        ring_l, ring_q = rings[0]
        zq = f.z.reshape(-1)[ring_q].astype(np.float64)
        rq, cq = np.divmod(ring_q, w)
        rays = np.stack([(cq - k.cx_px) / k.fx_px, (rq - k.cy_px) / k.fy_px, np.ones(len(rq))], 1)
        # Occlusion: the fraction of the outline where something is in front of the plane.
        zax_q = np.take(zax, ring_l, 0)
        denom = np.einsum("ij,ij->i", rays, zax_q)
        safe = np.where(np.abs(denom) > 1e-6, denom, 1.0)
        plane_z = np.where(
            np.abs(denom) > 1e-6,
            np.einsum("ij,ij->i", np.take(centre, ring_l, 0), zax_q) / safe,
            zq,
        )
        margin = 3.0 * f.sigma(p, zq) + 0.003
        ring_n = np.bincount(ring_l, minlength=m)
        occ = np.bincount(ring_l, zq < plane_z - margin, m) / np.maximum(ring_n, 1)
        score *= np.where(ring_n > 0, _ramps(-occ, -0.95, -0.8), 1.0)
        # Cut by the range gate: a surface that runs on just beyond it (the ground, a far
        # tree) is not a blade, which ends at its outline.
        if gate_on:
            gate_l, _ = rings[1]
            gate_n = np.bincount(gate_l, minlength=m)
            gate_frac = gate_n / np.maximum(gate_n + ring_n, 1)
            score *= _ramps(-gate_frac, -p.max_gated_ring, -0.5 * p.max_gated_ring)
        sx, sy, sh = project(lp, pts, centre, (xax, yax, zax))  # sh: offsets from the plane
        wn = wts / wsum[lp]
        # Cylinders: a blade is nearly flat across; a branch or twig bends across it
        # with its own radius (a few mm) and runs straight along it.
        # Only a curvature well above its noise counts (far frames are noisy).
        k_across, k_var, system, res2 = _cross_curvature(
            lp, sx, sy, sh, wn, vals[:, 2], vals[:, 1], with_twist=bool(p.curvature_axis_z),
            with_residual=p.nonleaf_max_p < 1.0,
        )  # fmt: skip
        k_sure = np.abs(k_across) - 1.0 * np.sqrt(k_var * noise_var / np.maximum(npts, 1))
        score *= _ramps(-k_sure, -p.max_cross_curvature, -0.7 * p.max_cross_curvature)
        rejected["shape"] = int(np.count_nonzero(~ok[1:])) - rejected["surface"]
        good = ok & (score >= p.min_score)
        rejected["score"] = int(np.count_nonzero(ok & ~good))
        if p.nonleaf_max_p < 1.0:
            logit = self._nonleaf_logit(res2, area_m2, zax, noise_var, thick_ratio, good)
            nonleaf = good & (logit > math.log(p.nonleaf_max_p / (1.0 - p.nonleaf_max_p)))
            good &= ~nonleaf
            rejected["nonleaf"] = int(np.count_nonzero(nonleaf))
        var_x, var_y = vals[:, 2], vals[:, 1]
        if p.curvature_axis_z:
            # The midrib from the blade's bend and cup (see `_curvature_turn`).
            turn = _curvature_turn(*system, noise_var / np.maximum(npts, 1))
            weight = 1.0 / (1.0 + np.square(p.curvature_axis_z / np.maximum(turn[1], 1e-9)))
            # Near 45 deg the nearer direction may as well be the width's: turn less.
            weight *= _ramps(
                -np.abs(turn[0]),
                -math.radians(p.curvature_turn_max_deg),
                -math.radians(p.curvature_turn_full_deg),
            )
            phi = np.where(good, turn[0] * weight, 0.0)
            c, s_ = np.cos(phi), np.sin(phi)
            xax, yax = c[:, None] * xax + s_[:, None] * yax, c[:, None] * yax - s_[:, None] * xax
            cp, sp = c[lp], s_[lp]
            sx, sy = cp * sx + sp * sy, cp * sy - sp * sx
            # x and y were uncorrelated (principal axes): the variances turn exactly
            var_x, var_y = c * c * var_x + s_ * s_ * var_y, s_ * s_ * var_x + c * c * var_y
        # Stem end (see the module docs): a vote of antisymmetric cues along +x.
        var_x, var_y = np.maximum(var_x, 1e-12), np.maximum(var_y, 1e-12)
        sd_x = np.sqrt(var_x)
        widen = np.bincount(lp, wn * sx * (sy**2 - var_y[lp]), m) / (sd_x * var_y)
        # The cues that are off by default cost nothing then.
        skew = thin_vote = np.zeros(m)
        if p.skew_weight:
            skew = np.bincount(lp, wn * sx * sx * sx, m) / sd_x**3
        if p.thin_vote_weight:
            # Thin structures (not smooth) at the leaf's depth beyond either end.
            thin = ~f.smooth.reshape(-1)[ring_q]
            qpts = rays * zq[:, None]
            s_q = np.einsum("ij,ij->i", qpts - centre[ring_l], xax[ring_l])
            near_depth = np.abs(zq - centre[ring_l, 2]) < 0.15 * length[ring_l] + 0.01
            sel = thin & near_depth
            tip = np.bincount(ring_l, sel & (s_q > 0.35 * length[ring_l]), m)
            base = np.bincount(ring_l, sel & (s_q < -0.35 * length[ring_l]), m)
            thin_vote = np.where(tip + base >= 3, (tip - base) / np.maximum(tip + base, 1), 0.0)
        # The ends of the outline along x (1st and 99th percentiles of sx) and what lies
        # beyond them in the full-resolution depth: the petiole continues the blade's
        # surface beyond the stem end; beyond the tip lies something else.
        # sorted by label, then by sx within each label: one float key (a quicksort is
        # ten times quicker than lexsort here; ties do not change the values)
        span_x = max(float(np.ptp(sx)), 1e-12) * 1.0001 if len(sx) else 1.0
        order = np.argsort(lp + (sx - (sx.min() if len(sx) else 0.0)) / span_x)
        sx_sorted = sx[order]
        starts = np.r_[0, np.cumsum(npts)[:-1]]
        has = npts > 0
        span = np.maximum(npts - 1, 0)
        lo = np.zeros(m)
        hi = np.zeros(m)
        lo[has] = sx_sorted[(starts + np.floor(0.01 * span).astype(np.int64))[has]]
        hi[has] = sx_sorted[(starts + np.ceil(0.99 * span).astype(np.int64))[has]]
        u = np.clip((sx - lo[lp]) / np.maximum(hi - lo, 1e-9)[lp], 0.02, 0.98)
        logit = np.bincount(lp, wn * np.log(u / (1.0 - u)), m)
        support_p = self._support(f, centre, xax, zax, hi, good, +1.0)
        support_m = self._support(f, centre, xax, zax, lo, good, -1.0)
        towards = -xax[:, 2]
        # Leaves on a canopy's face hold their tips out towards the viewer.
        vote = (
            p.towards_weight * np.tanh(towards / 0.15)
            + p.logit_weight * logit
            + p.widen_weight * widen
            + p.support_weight * (support_m - support_p)
            + p.skew_weight * -skew
            + p.thin_vote_weight * thin_vote
        )
        flip = vote < 0
        # the vote is a logit (its weights were fitted by logistic regression): the chance
        # that the stem end is the right one
        end_p = 1.0 / (1.0 + np.exp(-np.abs(vote)))
        xax[flip] = -xax[flip]
        sx = np.where(flip[lp], -sx, sx)
        yax = np.cross(zax, xax)
        # Stem point: the midline at the stem end (the 1st percentile of sx).
        lo = np.where(flip, -hi, lo)
        near = sx <= lo[lp] + 0.1 * length[lp]
        sy = np.where(flip[lp], -sy, sy)
        n_near = np.bincount(lp, near, m)
        stem_y = np.bincount(lp, near * sy, m) / np.maximum(n_near, 1)
        extend = p.stem_extension * length
        stem_x = lo - extend
        stem_h = self._stem_height(lp, sx, sh, near, lo, length, stem_x, noise_var, m)
        stem = centre + stem_x[:, None] * xax + stem_y[:, None] * yax + stem_h[:, None] * zax
        length = length + extend
        if p.outline_prior:
            # The blade beyond what is seen (see `_outline`): where it was fitted, the
            # ellipse's centre, axis, size and stem end replace the seen part's.
            ell, fitted = self._outline(f, lab, lp, idx, sx, sy, centre, xax, yax, zax,
                                        length, width, good)  # fmt: skip
            # (not the parts of a split region: their seam runs through a surface that
            # goes on at another angle, which says nothing of where either blade ends)
            fitted &= group == 0
            if fitted.any():
                ex, ey, th = ell[fitted, 0], ell[fitted, 1], ell[fitted, 2]
                a_m, b_m = np.exp(ell[fitted, 3]), np.exp(ell[fitted, 4])
                c_t, s_t = np.cos(th)[:, None], np.sin(th)[:, None]
                x_new = c_t * xax[fitted] + s_t * yax[fitted]
                seen = centre[fitted]
                c_ell = seen + ex[:, None] * xax[fitted] + ey[:, None] * yax[fitted]
                # The blade's centroid: the seen part's and the hidden part's (the
                # ellipse less what is seen, the blade filling outline_fill of its
                # ellipse), by area. A blade seen whole keeps its own centroid: an
                # obovate one's lies towards the tip of its ellipse's centre.
                area_seen = area_m2[fitted]
                area_ell = math.pi * a_m * b_m
                hidden = np.maximum(p.outline_fill * area_ell - area_seen, 0.0)
                c_hid = (area_ell[:, None] * c_ell - area_seen[:, None] * seen) / np.maximum(
                    area_ell - area_seen, 1e-12
                )[:, None]
                centre[fitted] = (area_seen[:, None] * seen + hidden[:, None] * c_hid) / (
                    area_seen + hidden
                )[:, None]
                xax[fitted] = x_new
                yax = np.cross(zax, xax)
                length[fitted], width[fitted] = 2.0 * a_m, 2.0 * b_m
                stem[fitted] = (
                    c_ell
                    - ((1.0 + p.outline_stem_extension) * a_m)[:, None] * x_new
                    + stem_h[fitted, None] * zax[fitted]
                )
        frames = np.stack([xax, yax, zax], axis=2)
        quats = Rotation.from_matrix(frames[good]).as_quat()
        # The parts of a split region that did not pass as leaves, where another part did,
        # and that look like blade all the same (leaf-sized, not bent across like a twig
        # or branch): kept out of the obstacles. A part that may be wood stays one.
        passed = np.zeros(m, bool)
        passed[group[good]] = True
        bladelike = ok & (k_sure < 0.7 * p.max_cross_curvature)
        leftover = ~good & bladelike & (group > 0) & passed[group]
        keep = good | leftover
        pixels = self._full_pixels(f, lp, idx, keep, m) if p.trace_pixels else None
        if pixels is not None:
            f.blade_parts = [(int(group[i]), pixels[i]) for i in np.flatnonzero(leftover)]
        gi = np.flatnonzero(good)
        detections = Detection.checked_batch(
            position_m=centre[gi],
            quat_xyzw=quats,
            size_m=np.stack([length[gi], width[gi], thickness[gi]], axis=1),
            stem_m=stem[gi],
            points=npts[gi],
            score=score[gi],
            stem_confidence=end_p[gi],
            region=group[gi],
            pixel_indices=None if pixels is None else [pixels[i] for i in gi],
        )
        return detections, rejected

    def _outline(
        self,
        f: _Frame,
        lab: np.ndarray,
        lp: np.ndarray,
        idx: np.ndarray,
        sx: np.ndarray,
        sy: np.ndarray,
        centre: np.ndarray,
        xax: np.ndarray,
        yax: np.ndarray,
        zax: np.ndarray,
        length: np.ndarray,
        width: np.ndarray,
        good: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per region, an ellipse in its plane through the outline where the blade is
        seen to end, and around all of it: the blade's extent where a nearer surface hides
        part of it, or a neighbour at its own depth touches it.

        The outline samples: valid pixels from `outline_gap_px` + 1 to `outline_ring_px`
        pixels out (the nearest hold the blade's own edge band; on every other row and
        column) that lie behind the region's plane by 3 sigma + 3 mm, or just beyond the
        range gate, carried onto the plane (where the line of sight meets it). Each lies
        `outline_reach_px` pixels beyond the outline, on average. Pixels in front (an
        occluder) or at the plane's depth (the blade's own band, a touching neighbour)
        say nothing of where the blade ends. Regions with fewer than
        `outline_min_samples` samples keep their moments' frame; so do fits that turn the
        axis by more than 40 deg, that come out wider than long, or larger than the
        largest leaf, and regions whose noise margin exceeds `outline_max_margin_m`.
        Returns the (m, 5) ellipses (`_fit_outline`) and which regions were fitted."""
        p = self.params
        m = len(centre)
        k = f.k
        # only the leaves' labels: where a window holds three (a sliver region between a
        # blade and what lies behind it), `_ring` leaves the middle one out
        lab = np.where(good, np.arange(m, dtype=lab.dtype), 0)[lab]  # (one gather)
        # (every other row and column of the band: a sample per pixel of outline; the
        # windows are taken there only)
        _, hi_gap, lo_gap, _ = _window_labels(lab, p.outline_gap_px, grid=True)
        hi_gap, lo_gap = hi_gap.reshape(-1), lo_gap.reshape(-1)
        masks = [f.valid[::2, ::2]]
        if f.gated is not None and f.gated.any():
            masks.append(f.gated[::2, ::2])
        rings = _ring(lab, p.outline_ring_px, *masks, grid=True)
        z_flat = f.z.reshape(-1)
        w = lab.shape[1]
        w_grid = (w + 1) // 2
        labels_all, x_all, y_all = [], [], []
        for which, (ring_l, ring_g) in enumerate(rings):
            band = (hi_gap[ring_g] != ring_l) & (lo_gap[ring_g] != ring_l) & good[ring_l]
            ring_l, ring_g = ring_l[band], ring_g[band]
            rq, cq = 2 * (ring_g // w_grid), 2 * (ring_g % w_grid)
            ring_q = rq * w + cq
            rays = np.stack(
                [(cq - k.cx_px) / k.fx_px, (rq - k.cy_px) / k.fy_px, np.ones(len(rq))], 1
            )
            n_q = np.take(zax, ring_l, 0)
            c_q = np.take(centre, ring_l, 0)
            denom = np.einsum("ij,ij->i", rays, n_q)
            ok = np.abs(denom) > 0.2 * np.linalg.norm(rays, axis=1)  # not grazing
            t = np.einsum("ij,ij->i", c_q, n_q) / np.where(ok, denom, 1.0)
            ok &= t > 0
            if which == 0:
                zq = z_flat[ring_q].astype(np.float64)
                ok &= zq > t + 3.0 * f.sigma(p, t) + 0.003
            local = rays[ok] * t[ok, None] - c_q[ok]
            lq = ring_l[ok]
            labels_all.append(lq)
            x_all.append(np.einsum("ij,ij->i", local, np.take(xax, lq, 0)))
            y_all.append(np.einsum("ij,ij->i", local, np.take(yax, lq, 0)))
        ol = np.concatenate(labels_all)
        ox, oy = np.concatenate(x_all), np.concatenate(y_all)
        z_centre = np.abs(centre[:, 2])
        reach = p.outline_reach_px * np.take(z_centre, ol) / k.fx_px
        # the blade's own boundary: its pixels with a 4-neighbour of another label
        on_edge = label_edges(lab).reshape(-1)[idx] & good[lp]
        # (a checkerboard: half of them; by a gather, not a division per pixel)
        board = np.zeros(lab.shape, bool)
        board[::2, ::2] = board[1::2, 1::2] = True
        on_edge &= board.reshape(-1)[idx]
        il, ix, iy = lp[on_edge], sx[on_edge], sy[on_edge]
        ell, _ = _fit_outline(
            np.concatenate([ol, il]),
            np.concatenate([ox, ix]),
            np.concatenate([oy, iy]),
            np.concatenate([reach, np.zeros(len(il))]),
            np.r_[np.zeros(len(ol), bool), np.ones(len(il), bool)],
            0.5 * length,
            0.5 * width,
            p.outline_prior,
            p.outline_aspect,
        )
        a_m, b_m = np.exp(ell[:, 3]), np.exp(ell[:, 4])
        n_out = np.bincount(ol, minlength=m)
        margin = 3.0 * f.sigma(p, z_centre) + 0.003
        fitted = (
            good
            & (margin <= p.outline_max_margin_m)
            & (n_out >= p.outline_min_samples)
            & (np.abs(ell[:, 2]) <= math.radians(40.0))
            & (a_m > b_m)
            & (2.0 * a_m <= 1.3 * p.max_length_m)
            & (2.0 * b_m <= 1.3 * p.max_width_m)
            & (np.hypot(ell[:, 0], ell[:, 1]) <= 0.5 * length)
        )
        return ell, fitted

    def _nonleaf_logit(
        self,
        res2: np.ndarray,
        area_m2: np.ndarray,
        zax: np.ndarray,
        noise_var: np.ndarray,
        thick_ratio: np.ndarray,
        good: np.ndarray,
    ) -> np.ndarray:
        """Per region, the log-odds that it is no leaf (see `nonleaf_max_p`): from its area
        (`area_m2`, the points' footprint) against the median of the `good` regions' (the
        frame's leaves), the roughness of its points about h = a x^2 + b y^2 (`res2`, the
        curvature fit's weighted mean square residual, over the depth noise along the
        normal: its root) and its thickness over width."""
        p = self.params
        rough = np.sqrt(res2 / np.maximum(noise_var * np.square(zax[:, 2]), 1e-30))
        log_area = np.log(np.maximum(area_m2, 1e-12))
        typical = float(np.median(log_area[good])) if good.any() else 0.0
        return (
            p.nonleaf_area_weight * (typical - log_area)
            + p.nonleaf_rough_weight * np.log(np.maximum(rough, 0.05))
            + p.nonleaf_thickness_weight * thick_ratio
            - p.nonleaf_offset
        )

    def _ray_noise(
        self, lp: np.ndarray, pts: np.ndarray, sig_p: np.ndarray, wts: np.ndarray, m: int
    ) -> np.ndarray | None:
        """Per region, the covariance the depth noise adds to its points' moments: the
        noise lies along each pixel's ray (sig_p^2 r r^T, weighted as the moments are).
        Far away, where it is a blade's width, the moments' smallest axis (the plane's
        normal) tips towards the rays unless it is taken off. None with
        `plane_denoise` off."""
        if not self.params.plane_denoise:
            return None
        r = pts * (sig_p / np.sqrt(np.einsum("ij,ij->i", pts, pts)))[:, None]
        _, mean_r, cov_r = _moments(lp, r, wts, m)
        return cov_r + mean_r[:, :, None] * mean_r[:, None, :]

    def _stem_height(
        self,
        lp: np.ndarray,
        sx: np.ndarray,
        sh: np.ndarray,
        near: np.ndarray,
        lo: np.ndarray,
        length: np.ndarray,
        stem_x: np.ndarray,
        noise_var: np.ndarray,
        m: int,
    ) -> np.ndarray:
        """Per region, the blade's own surface at the stem point, as an offset along the
        normal from the plane: the plane fits the whole blade, and a blade bent along its
        midrib (the middle bowed towards the viewer, mostly) has its base behind that
        plane, the more the farther out (the stem point lies beyond the outline). The
        mean offset of the pixels within 0.1 x length of the stem end and of those within
        `stem_surface_span` x length give a line along x, carried on to the stem point;
        clipped to `stem_surface_max` x length (a sag of at most ~5 % of the length).
        On the tuning scenes (seeds 0-99 indoor, unflipped leaves) the stem point's
        error along the normal fell from a median 2.7 mm (2.0 mm in front) to 0.9 mm."""
        p = self.params
        if not p.stem_surface_max:
            return np.zeros(m)
        # only the pixels near the stem end (a third of them) take part
        wide = np.flatnonzero(sx <= (lo + p.stem_surface_span * length)[lp])
        lw, xw, hw, nw = lp[wide], sx[wide], sh[wide], near[wide]
        n1 = np.maximum(np.bincount(lw, nw, m), 1)
        n2 = np.maximum(np.bincount(lw, minlength=m), 1)
        h1 = np.bincount(lw, nw * hw, m) / n1
        h2 = np.bincount(lw, hw, m) / n2
        x1 = np.bincount(lw, nw * xw, m) / n1
        x2 = np.bincount(lw, xw, m) / n2
        dx = x2 - x1
        ok = dx > 0.05 * length
        a = np.where(ok, (stem_x - x1) / np.where(ok, dx, 1.0), 0.0)
        h = (1.0 - a) * h1 + a * h2
        # Shrunk by its noise (far frames): the depth noise of the two means, carried
        # out to the stem point, against a prior spread of stem_surface_prior x length.
        var = noise_var * ((1.0 - a) ** 2 / n1 + a**2 / n2)
        prior = np.square(p.stem_surface_prior * length)
        h = h * prior / np.maximum(prior + var, 1e-30)
        cap = p.stem_surface_max * length
        return np.clip(h, -cap, cap)

    def _support(
        self,
        f: _Frame,
        centre: np.ndarray,
        xax: np.ndarray,
        zax: np.ndarray,
        end: np.ndarray,
        good: np.ndarray,
        sign: float,
    ) -> np.ndarray:
        """Per region, beyond its end at `end` along `sign` * x (samples on the midline
        from `support_near_m` to `support_far_m` out, in the full-resolution depth): the
        fraction of the samples that show a surface at or in front of the blade's plane
        (nearer than 4 sigma + 3 mm behind it). The stem end runs on into the petiole,
        the branch and the canopy the leaf grows out of, so the plane carried on beyond
        it meets surfaces; a tip held out of the canopy has only what lies behind it
        beyond it, or nothing in range. Invalid samples (the range gate's background,
        dropouts) count for neither side, but an end with fewer valid samples than
        `support_min_valid` x their number is scored over that many (missing = open)."""
        p = self.params
        m = len(centre)
        support = np.zeros(m)
        ids = np.flatnonzero(good)
        if len(ids) == 0:
            return support
        along = np.arange(p.support_near_m, p.support_far_m + 1e-9, p.support_step_m)
        x = xax[ids] * sign
        pts = (
            centre[ids, None, :]
            + (end[ids, None] * sign + along[None, :])[:, :, None] * x[:, None, :]
        )
        kf = f.full_k
        zs = np.maximum(pts[:, :, 2], 1e-3)
        uu = np.round(pts[:, :, 0] / zs * kf.fx_px + kf.cx_px).astype(np.int64)
        vv = np.round(pts[:, :, 1] / zs * kf.fy_px + kf.cy_px).astype(np.int64)
        hh, ww = f.full_z.shape
        inside = (uu >= 0) & (uu < ww) & (vv >= 0) & (vv < hh)
        zpix = f.full_z[np.clip(vv, 0, hh - 1), np.clip(uu, 0, ww - 1)]
        ok = inside & (zpix > 0)
        # The plane's depth along each sample's ray.
        rays = np.stack(
            [(uu - kf.cx_px) / kf.fx_px, (vv - kf.cy_px) / kf.fy_px, np.ones(uu.shape)], -1
        )
        n = zax[ids]
        denom = np.einsum("ijk,ik->ij", rays, n)
        plane = np.einsum("ik,ik->i", centre[ids], n)[:, None] / np.where(
            np.abs(denom) > 1e-6, denom, 1e-6
        )
        tol = 4.0 * p.sigma_m(zpix, kf.fx_px) + 0.003
        n_ok = np.maximum(ok.sum(axis=1), p.support_min_valid * len(along))
        support[ids] = (ok & (zpix <= plane + tol)).sum(axis=1) / np.maximum(n_ok, 1.0)
        return support

    def _merge(
        self,
        f: _Frame,
        lab: np.ndarray,
        wsum: np.ndarray,
        centre: np.ndarray,
        cov: np.ndarray,
        normal: np.ndarray,
        noise: np.ndarray | None = None,
        normal_se: np.ndarray | None = None,
    ) -> np.ndarray | None:
        """Join fragments of one blade: regions within `merge_gap_m` of each other in the
        image whose planes agree (normals within `merge_angle_deg`, grown by
        `merge_angle_se` times their standard errors `normal_se` (rad), each centroid within
        `merge_offset_m` + sigma of the other's plane) and whose union is still one leaf
        (length, width, aspect and thickness within the priors; its moments less the
        depth noise along the rays, `noise` from `_ray_noise`, which far away would make
        every union look thick). Pairs are taken best
        (smallest angle) first; a group grows only while its union stays one leaf.
        Returns each label's new label (its group's first), or None if nothing joins."""
        p = self.params
        m = len(wsum)
        g = round(p.merge_gap_m * f.k.fx_px / f.z_ref)
        if g < 1 or m < 3:
            return None
        # (16-bit labels where they fit: the rank filters move half the bytes)
        small = m < 65535
        lab_w = lab.astype(np.uint16) if small else lab
        big = np.uint16(65535) if small else np.int32(np.iinfo(np.int32).max)
        hi = _window_extreme(lab_w, g, np.maximum)
        lo = _window_extreme(np.where(lab_w > 0, lab_w, big).astype(lab_w.dtype), g, np.minimum)
        sel = np.flatnonzero((lo < hi) & (hi > 0))  # (flat: one pass over the mask)
        pair = lo.reshape(-1)[sel].astype(np.int64) * m + hi.reshape(-1)[sel]
        key = np.unique(pair)
        a, b = key // m, key % m
        # Planes that agree: normals and each centroid against the other's plane.
        cos_ab = np.abs(np.einsum("ij,ij->i", normal[a], normal[b]))
        d = centre[b] - centre[a]
        off = np.maximum(
            np.abs(np.einsum("ij,ij->i", d, normal[a])), np.abs(np.einsum("ij,ij->i", d, normal[b]))
        )
        zab = 0.5 * (centre[a, 2] + centre[b, 2])
        tol = p.merge_offset_m + p.sigma_m(zab, f.full_k.fx_px)
        limit = np.full(len(a), math.radians(p.merge_angle_deg))
        if normal_se is not None and p.merge_angle_se > 0:
            grow = p.merge_angle_se * np.hypot(normal_se[a], normal_se[b])
            limit = np.minimum(np.hypot(limit, grow), math.radians(p.merge_angle_max_deg))
        cand = (cos_ab >= np.cos(limit)) & (off <= tol)
        if not cand.any():
            return None
        key, a, b, cos_ab = key[cand], a[cand], b[cand], cos_ab[cand]
        # Where the two meet, each one's pixels lie on the other's plane carried on: one
        # surface (a crease, or a thin occluder in front). An overlap puts the front
        # blade's margin in front of the rear one's plane by their separation.
        rr, cc = np.divmod(sel, lab.shape[1])
        at = np.searchsorted(key, pair)
        hit = key[np.minimum(at, len(key) - 1)] == pair
        rr, cc, at = rr[hit], cc[hit], at[hit]
        own = lab[rr, cc]
        other = np.where(own == a[at], b[at], np.where(own == b[at], a[at], 0))
        zq = f.z[rr, cc].astype(np.float64)
        k = f.k
        q = np.stack([(cc - k.cx_px) * zq / k.fx_px, (rr - k.cy_px) * zq / k.fy_px, zq], 1)
        tol_q = 3.0 * f.sigma(p, zq) + p.merge_offset_m
        # Only pixels on their own region's plane count (a region's label also covers
        # what the watershed grew over: occluders, flying pixels).
        res_own = np.abs(np.einsum("ij,ij->i", q - centre[own], normal[own]))
        on = (other > 0) & (zq > 0) & (res_own <= tol_q)
        res = np.abs(np.einsum("ij,ij->i", q - centre[other], normal[other]))
        fit = res <= tol_q
        n_on = np.bincount(at, on, len(key))
        agree = np.bincount(at, on & fit, len(key)) / np.maximum(n_on, 1)
        cand = (n_on > 0) & (agree >= p.merge_agree)
        if not cand.any():
            return None
        a, b, cos_ab = a[cand], b[cand], cos_ab[cand]
        order = np.argsort(-cos_ab, kind="stable")
        root = np.arange(m)
        sums = {}  # group -> (weight, weighted sum, weighted second moments, less the noise)

        def raw(i: int) -> tuple[float, np.ndarray, np.ndarray]:
            if i not in sums:
                c = centre[i]
                second = cov[i] + np.outer(c, c) - (0.0 if noise is None else noise[i])
                sums[i] = (wsum[i], wsum[i] * c, wsum[i] * second)
            return sums[i]

        def find(i: int) -> int:
            while root[i] != i:
                root[i] = root[root[i]]
                i = root[i]
            return i

        merged = False
        for t in order:
            i, j = find(int(a[t])), find(int(b[t]))
            if i == j:
                continue
            wi, si, qi = raw(i)
            wj, sj, qj = raw(j)
            w = wi + wj
            c = (si + sj) / w
            vals = np.maximum(np.linalg.eigvalsh((qi + qj) / w - np.outer(c, c)), 0.0)
            length = LENGTH_PER_SIGMA * math.sqrt(vals[2])
            width = WIDTH_PER_SIGMA * math.sqrt(vals[1])
            thick = 4.0 * math.sqrt(vals[0])
            if (
                length > p.max_length_m
                or width > p.max_width_m
                or length > p.max_aspect * width
                or thick > p.max_thickness_ratio * width
            ):
                continue
            lo_id, hi_id = min(i, j), max(i, j)
            root[hi_id] = lo_id
            sums[lo_id] = (w, si + sj, qi + qj)
            merged = True
        if not merged:
            return None
        while True:
            nxt = root[root]
            if np.array_equal(nxt, root):
                return root
            root = nxt

    def _split_planes_all(
        self, f: _Frame, lab: np.ndarray, n: int, slices: list, min_px: np.ndarray
    ) -> tuple[int, np.ndarray]:
        """Two touching leaves at different angles, too near in depth for an edge: split
        the regions whose interior normals fall in two groups at least `plane_split_deg`
        apart, in place in `lab`; returns the new number of regions and, per label, the
        label of the region it was split from (0: not split). Each part is tried
        again, to `plane_split_depth` levels. Regions 1..len(slices) are tried (the
        big-region split's parts share their parent's box; only the first is tried).

        Only the interior pixels' normals count: near the outline the window's normals mix
        in what lies beyond. They are taken on every other row and column (the window's
        normals vary slowly: a quarter of the work). The groups: 2-means of the normals,
        all regions at once, started from the main direction of their spread
        (`_two_groups`). A region is split where the groups' mean normals lie far enough
        apart, each group has `min_px` / 4 sampled pixels and the two groups do not fit
        the normals too cleanly against a linear field of them (`plane_split_clean`). Its
        pixels join the group of the nearest sampled pixel, and the first group keeps its
        largest connected piece; both parts must have 2 `min_px` pixels."""
        p = self.params
        sub = lab[::2, ::2]  # a view: it follows the splits
        r = max(1, round(f.window * p.plane_split_interior / 2))
        # (the windows on a contiguous 16-bit copy where the labels fit: the same extremes)
        top = int(sub.max()) if sub.size else 0
        sub_w = np.ascontiguousarray(sub, np.uint16 if top < 65536 else sub.dtype)
        interior = (
            _window_extreme(sub_w, r, np.maximum) == _window_extreme(sub_w, r, np.minimum)
        ) & (sub > 0)
        sel = np.flatnonzero(interior.reshape(-1))
        ls = sub.reshape(-1)[sel].astype(np.int64)
        vv, uu = np.divmod(sel, sub.shape[1])
        nrm = np.stack([c[::2, ::2].reshape(-1)[sel] for c in f.n], 1).astype(np.float64)
        # Only regions whose normals spread at least as two such groups would (the smaller
        # 15 % of the region) are tried: the resultant of their unit normals is small.
        m = n + 1
        cnt = np.bincount(ls, minlength=m).astype(np.float64)
        resultant = np.sqrt(
            sum(np.square(np.bincount(ls, nrm[:, j], m)) for j in range(3))
        ) / np.maximum(cnt, 1.0)
        q = _SPLIT_MIN_SHARE
        limit = math.sqrt(
            1.0 - 2.0 * q * (1.0 - q) * (1.0 - math.cos(math.radians(p.plane_split_deg)))
        )
        # per label, the region (index into slices and min_px) whose box it lies in
        owner = np.zeros(n + 1, np.int64)
        owner[1 : len(slices) + 1] = np.arange(len(slices))
        todo = np.flatnonzero(resultant[1 : len(slices) + 1] < limit) + 1
        group = np.zeros(n + 1, np.int64)  # per label: the region it was split from, or 0
        cos_max = math.cos(math.radians(p.plane_split_deg))
        for _ in range(p.plane_split_depth):
            m = n + 1
            want = np.zeros(m, bool)
            want[todo] = True
            on = want[ls]
            if not on.any():
                break
            a, b, cos_ab, n_a, n_b, clean = _two_groups(ls[on], nrm[on], uu[on], vv[on], m)
            ok = want & (cos_ab <= cos_max) & (np.minimum(n_a, n_b) * 4 >= min_px[owner])
            ok &= np.minimum(n_a, n_b) >= _SPLIT_MIN_SHARE * (n_a + n_b)
            if p.plane_split_clean > 0:
                ok &= clean * p.plane_split_clean <= 1.0
            todo = []
            for label in np.flatnonzero(ok):
                o = owner[label]
                mine = np.flatnonzero(ls == label)
                first = nrm[mine] @ (a[label] - b[label]) > 0
                part = self._plane_pieces(
                    lab, slices[o], label, vv[mine], uu[mine], first, r, 2.0 * float(min_px[o])
                )
                if part is None:
                    continue
                vs, us, piece = part
                n += 1
                lab[vs, us][piece] = n
                owner = np.append(owner, o)
                group[label] = group[label] or label
                group = np.append(group, group[label])
                todo += [label, n]
            ls = sub.reshape(-1)[sel].astype(np.int64)  # the split regions' new labels
        return n, group

    @staticmethod
    def _plane_pieces(
        lab: np.ndarray,
        box: tuple[slice, slice],
        label: int,
        vv: np.ndarray,
        uu: np.ndarray,
        first: np.ndarray,
        radius: int,
        min_piece: float,
    ) -> tuple[slice, slice, np.ndarray] | None:
        """The first part of a split: the pixels of `label` whose nearest sampled pixel
        (at rows 2 `vv`, columns 2 `uu`) is in the first group, as their largest
        connected piece, in the label's box (its samples' box grown by the sampling's
        margin, within the region's `box`). (rows, columns, mask of the piece) or None if
        it or the rest is smaller than `min_piece`."""
        bv, bu = box
        v0 = max(bv.start, 2 * (int(vv.min()) - radius)) & ~1  # even: on the sample grid
        u0 = max(bu.start, 2 * (int(uu.min()) - radius)) & ~1
        v1 = min(bv.stop, 2 * (int(vv.max()) + radius) + 2)
        u1 = min(bu.stop, 2 * (int(uu.max()) + radius) + 2)
        vs, us = slice(v0, v1), slice(u0, u1)
        mask = lab[vs, us] == label
        groups = np.zeros(((v1 - v0 + 1) // 2, (u1 - u0 + 1) // 2), np.int8)
        groups[vv - v0 // 2, uu - u0 // 2] = np.where(first, 1, 2)
        near = ndimage.distance_transform_edt(
            groups == 0, return_distances=False, return_indices=True
        )
        nearest = groups[near[0], near[1]]
        nearest = _upsample2(nearest, (v1 - v0, u1 - u0))
        comp, k = label4(mask & (nearest == 1))
        if k == 0:
            return None
        sizes = np.bincount(comp.reshape(-1))[1:]
        best = int(np.argmax(sizes))
        if sizes[best] < min_piece or np.count_nonzero(mask) - sizes[best] < min_piece:
            return None
        return vs, us, comp == best + 1

    def _flat(self, f: _Frame, mask: np.ndarray, vs: slice, us: slice) -> bool:
        """Whether the pixels of `mask` (in the box `vs`, `us`) lie on one plane: their
        thickness (4 sigma of the residuals, less the depth noise along the normal) is
        under `surface_thickness_m`."""
        rr, cc = np.nonzero(mask)
        rr, cc = rr + vs.start, cc + us.start
        z = f.z[rr, cc].astype(np.float64)
        k = f.k
        pts = np.stack([(cc - k.cx_px) * z / k.fx_px, (rr - k.cy_px) * z / k.fy_px, z], 1)
        vals, vecs = np.linalg.eigh(np.cov(pts.T))
        ray = pts.mean(axis=0)
        cos_n = abs(float(vecs[:, 0] @ ray)) / max(float(np.linalg.norm(ray)), 1e-12)
        noise = float(np.mean(np.square(f.sigma(self.params, z)))) * cos_n**2
        return 4.0 * math.sqrt(max(float(vals[0]) - noise, 0.0)) < self.params.surface_thickness_m

    def _split(self, f: _Frame, mask: np.ndarray, vs: slice, us: slice) -> list[np.ndarray]:
        """Split a region too big or too long for one leaf (a watershed on its distance
        transform, one marker per wide core)."""
        p = self.params
        pixel_m = float(np.median(f.z[vs, us][mask])) / f.k.fx_px
        dist = ndimage.distance_transform_cdt(mask, metric="chessboard").astype(np.float32)
        dist *= pixel_m
        top = float(dist.max())
        for level in (max(p.split_core_m, 0.35 * top), 0.6 * top):
            cores, n_cores = ndimage.label(dist >= level)
            if n_cores > 1:
                break
        else:
            return [mask]
        markers = cores.astype(np.int16)
        markers[~mask] = -1
        ridge = (1000.0 * (1.0 - dist / max(top, 1e-9))).astype(np.uint16)
        if mask.size > 10000:
            # on every other row and column (a quarter of the work): each 2 x 2 block
            # takes the highest marker in it, so a core keeps its place on the coarse grid
            h2, w2 = (mask.shape[0] + 1) // 2, (mask.shape[1] + 1) // 2
            coarse = np.full((h2, w2), -1, np.int16)
            for dv in (0, 1):
                for du in (0, 1):
                    block = markers[dv::2, du::2]
                    np.maximum(coarse[: block.shape[0], : block.shape[1]], block,
                               out=coarse[: block.shape[0], : block.shape[1]])  # fmt: skip
            ws = watershed_ift(ridge[::2, ::2], coarse)
            ws = _upsample2(ws, mask.shape)
        else:
            ws = watershed_ift(ridge, markers)
        return [(ws == i) & mask for i in range(1, n_cores + 1)]

    def _full_pixels(
        self, f: _Frame, lp: np.ndarray, idx: np.ndarray, good: np.ndarray, m: int
    ) -> dict[int, np.ndarray]:
        """Flat indices into the input image of the valid full-resolution pixels under
        each good region's (decimated, cropped) pixels."""
        d = f.d
        sel = good[lp]
        lp, idx = lp[sel], idx[sel]
        # before the expansion: d^2 times fewer; 16-bit labels sort by radix
        key = lp.astype(np.uint16) if m < 65536 else lp
        order = np.argsort(key, kind="stable")
        lp, idx = lp[order], idx[order]
        rr, cc = np.divmod(idx, f.k.width_px)
        iw = f.image_width
        if d > 1:
            # each decimated pixel's d x d block (always inside the crop: the decimated
            # image is the crop's size // d)
            lp, flat = block_pixels(lp, rr, cc, d, f.full_valid, iw, (f.v0, f.u0))
        else:
            flat = (rr + f.v0) * iw + (cc + f.u0)
        bounds = np.searchsorted(lp, np.arange(m + 1))
        return {int(i): flat[bounds[i] : bounds[i + 1]] for i in np.flatnonzero(good)}


#: The plane split's smaller group is this share of the region or more: a thin strip of
#: turned normals along an occluder's edge is the smoothing window's ramp across the step.
_SPLIT_MIN_SHARE = 0.15


def _ray_grid(k: Intrinsics, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's ray (uu, vv, 1) as a row of uu and a column of vv (float32)."""
    h, w = shape
    uu = ((np.arange(w, dtype=np.float32) - k.cx_px) / k.fx_px)[None, :]
    vv = ((np.arange(h, dtype=np.float32) - k.cy_px) / k.fy_px)[:, None]
    return uu, vv


def _upsample2(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """`a` on every other row and column, back on the full grid of `shape` (each value
    over its 2 x 2 block)."""
    return np.repeat(np.repeat(a, 2, axis=0), 2, axis=1)[: shape[0], : shape[1]]


def _two_groups(
    labels: np.ndarray, nrm: np.ndarray, uu: np.ndarray, vv: np.ndarray, m: int, rounds: int = 2
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per label, 2-means of the unit normals `nrm` at image pixels (`uu`, `vv`), started
    from the sign of their offsets along the main direction of their spread. Returns the
    groups' mean normals a and b (unit; a normal n is in a where n . (a - b) > 0), the
    cosine between them, the groups' sizes, and how much better the two groups fit the
    normals than a linear field of them over the image does (the sum of squared
    residuals of the field / that of the groups; large: two clean groups)."""
    sums = normal_sums(labels, nrm, m)
    cnt = sums[:, 0]
    inv = 1.0 / np.maximum(cnt, 1.0)
    total = sums[:, 1:4]
    mean = total * inv[:, None]
    cov = np.empty((m, 3, 3))
    for k, (i, j) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))):
        cov[:, i, j] = cov[:, j, i] = sums[:, 4 + k] * inv - mean[:, i] * mean[:, j]
    _, vecs = _eigh(cov)
    side, part = split_sides(labels, nrm, mean, vecs[:, :, 2], m)
    zero = np.zeros_like(mean)
    a = b = mean
    for _ in range(rounds):
        sa = part[:, 1:]
        sb = total - sa
        a = sa / np.maximum(np.linalg.norm(sa, axis=1), 1e-12)[:, None]
        b = sb / np.maximum(np.linalg.norm(sb, axis=1), 1e-12)[:, None]
        side, part = split_sides(labels, nrm, zero, a - b, m)
    n_a = part[:, 0]
    n_b = cnt - n_a
    cos_ab = np.where((n_a > 0) & (n_b > 0), np.einsum("ij,ij->i", a, b), 1.0)
    fit = group_fit_sums(labels, nrm, uu, vv, side, a, b, mean, inv, m)
    # the groups' residuals: sum |n - a|^2 over group a, and of b
    sse_two = fit[:, 0]
    # the linear field n = c0 + c1 u + c2 v (about each label's mean u, v)
    suu, suv, svv = fit[:, 1], fit[:, 2], fit[:, 3]
    det = suu * svv - suv * suv
    ok = det > 1e-9
    sse_field = fit[:, 4].copy()
    for j in range(3):
        su, sv = fit[:, 5 + j], fit[:, 8 + j]
        # the variance the field explains: [su sv] S^-1 [su sv]^T
        explained = np.where(ok, (svv * su * su - 2 * suv * su * sv + suu * sv * sv), 0.0)
        sse_field -= explained / np.where(ok, det, 1.0)
    clean = np.maximum(sse_field, 0.0) / np.maximum(sse_two, 1e-12)
    return a, b, cos_ab, n_a, n_b, clean


def _eigh(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched eigen-decomposition (ascending values), safe on empty labels."""
    cov = np.where(np.isfinite(cov), cov, 0.0)
    return np.linalg.eigh(cov + np.eye(3) * 1e-18)


def _window_extreme(a: np.ndarray, radius: int, op: np.ufunc, grid: bool = False) -> np.ndarray:
    """Maximum or minimum (`op` = np.maximum / np.minimum) over the (2 radius + 1)^2 window
    of each pixel, the window clipped at the image's border (the same as scipy.ndimage's
    'reflect' for these, and as 'constant' with a value that never wins): shifted ufuncs,
    rows then columns, several times quicker than `ndimage.maximum_filter` here. With
    `grid`, only at every other row and column (the result's [::2, ::2]), for a quarter
    of the output and half of the passes' work."""
    step = 2 if grid else 1
    rows = a[::step].copy()
    for k in range(1, min(radius, a.shape[0] - 1) + 1):
        _take_shifted(rows, a, k, step, 0, op)
    out = rows[:, ::step].copy()
    for k in range(1, min(radius, a.shape[1] - 1) + 1):
        _take_shifted(out, rows, k, step, 1, op)
    return out


def _take_shifted(
    out: np.ndarray, a: np.ndarray, k: int, step: int, axis: int, op: np.ufunc
) -> None:
    """out[i] = op(out[i], a[step i + k], a[step i - k]) along `axis`, where those exist."""

    def along(x: np.ndarray, sl: slice) -> np.ndarray:
        return x[sl] if axis == 0 else x[:, sl]

    n_out = out.shape[axis]
    ahead = along(a, slice(k, None, step))  # a[step i + k], for the first len of them
    n = min(n_out, ahead.shape[axis])
    op(along(out, slice(0, n)), along(ahead, slice(0, n)), out=along(out, slice(0, n)))
    i0 = -(-k // step)  # the first i with step i - k >= 0
    if i0 < n_out:
        behind = along(a, slice(step * i0 - k, None, step))
        op(along(out, slice(i0, None)), along(behind, slice(0, n_out - i0)),
           out=along(out, slice(i0, None)))  # fmt: skip


def _window_labels(
    lab: np.ndarray, radius: int, grid: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The labels (`own`), and per pixel the highest and the lowest label (0: none) within
    `radius` pixels (Chebyshev); the lowest is `big` where there is none. With `grid`,
    at every other row and column only (`own` too)."""
    big = int(lab.max()) + 1  # stands for "no label" in the minimum
    # (16-bit labels where they fit: the rank filters move half the bytes)
    own = lab.astype(np.uint16) if big < 65536 else lab
    hi = _window_extreme(own, radius, np.maximum, grid)
    lo = _window_extreme(np.where(own > 0, own, big).astype(own.dtype), radius, np.minimum, grid)
    return (own[::2, ::2] if grid else own), hi, lo, big


def _ring(
    lab: np.ndarray, radius: int, *masks: np.ndarray, grid: bool = False
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per mask, (label, flat pixel) pairs: pixels of the mask not of the label within
    `radius` pixels (Chebyshev) of one of its pixels, each pair once. Per pixel, the
    highest and the lowest label in its window stand for the labels near it: a third one,
    where three regions meet within the window, is left out (a few pixels of a region's
    ring), which costs two rank filters (shared by the masks) instead of a pass per offset
    and a sort of all the pairs. With `grid`, the masks are of every other row and column
    (`lab[::2, ::2]`'s shape) and so are the flat pixel indices."""
    own, hi, lo, big = _window_labels(lab, radius, grid)
    near_hi = (hi > 0) & (hi != own)
    near_lo = (lo != big) & (lo != own) & (lo != hi)
    out = []
    for mask in masks:
        q1 = np.flatnonzero(mask & near_hi)
        q2 = np.flatnonzero(mask & near_lo)
        labels = np.concatenate([hi.reshape(-1)[q1], lo.reshape(-1)[q2]]).astype(np.int64)
        out.append((labels, np.concatenate([q1, q2])))
    return out


def _cross_curvature(
    labels: np.ndarray,
    sx: np.ndarray,
    sy: np.ndarray,
    sh: np.ndarray,
    wn: np.ndarray,
    mx: np.ndarray,
    my: np.ndarray,
    with_twist: bool = False,
    with_residual: bool = False,
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray] | None, np.ndarray | None]:
    """Per label, the curvature across (1/m) of h = a x^2 + b y^2 + c fitted by weighted
    least squares to the points' offsets `sh` from their plane (x, y in the plane, about
    the weighted centroid; `wn` sums to 1 per label; `mx`, `my` the weighted means of
    x^2 and y^2): 2 b; and its variance per unit noise variance and point (times
    sigma^2 / n is the estimate's variance). With `with_twist`, also the normal
    equations (m, 3, 3) and right-hand sides (m, 3) of h = a x^2 + b y^2 + t x y (for
    `_curvature_turn`; x and y are principal axes, so x y has mean 0), sharing the sums
    of the first fit. With `with_residual`, also the weighted mean square of the offsets
    about the first fit (from its sums and one more, of sh^2)."""
    sums = curvature_sums(labels, sx, sy, sh, wn, mx, my, len(mx), with_twist)
    cxx, cyy, cxy, bx, by = sums[:, :5].T
    det = cxx * cyy - cxy * cxy
    ok = det > 1e-12 * np.maximum(cxx * cyy, 1e-300)
    safe = np.where(ok, det, 1.0)
    b = np.where(ok, (cxx * by - cxy * bx) / safe, 0.0)
    system = None
    if with_twist:
        ct = sums[:, 5:8]
        mat = np.stack(
            [np.stack([cxx, cxy, ct[:, 0]], 1), np.stack([cxy, cyy, ct[:, 1]], 1), ct], 1
        )
        system = mat, np.stack([bx, by, sums[:, 8]], 1)
    res2 = None
    if with_residual:
        a = np.where(ok, (cyy * bx - cxy * by) / safe, 0.0)
        shh = np.bincount(labels, wn * sh * sh, len(mx))
        fitted = 2.0 * (a * bx + b * by) - (a * a * cxx + 2.0 * a * b * cxy + b * b * cyy)
        res2 = np.maximum(shh - fitted, 0.0)
    return 2.0 * b, np.where(ok, 4.0 * cxx / safe, 0.0), system, res2


def _curvature_turn(
    mat: np.ndarray, rhs: np.ndarray, noise: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per label, the turn (rad, within +-45 deg) in the plane from x to the nearer
    principal direction of the blade's curvature, and that direction's significance (the
    difference of the principal curvatures over its standard error). A blade bends along
    its midrib and cups across it, so its curvature's principal directions are the
    midrib and the width whatever part of it is seen, while the outline's long axis
    tilts off the midrib where an occluder cuts the blade obliquely. From the normal
    equations `mat` and `rhs` of h = a x^2 + b y^2 + t x y (`_cross_curvature`) and
    `noise`, the depth noise variance over the number of points. On the tuning scenes
    (seeds 0-49 indoor) the curvature's direction was off the midrib by a median
    4.4 deg, the outline's long axis by 7.1 deg."""
    diag = np.prod(np.diagonal(mat, axis1=1, axis2=2), axis=1)
    ok = np.linalg.det(mat) > 1e-12 * np.maximum(diag, 1e-300)
    inv = np.linalg.inv(np.where(ok[:, None, None], mat, np.eye(3)))
    a, b, t = np.einsum("ijk,ik->ij", inv, np.where(ok[:, None], rhs, 0.0)).T
    # Hessian [[2a, t], [t, 2b]]: its principal directions lie at 0.5 atan2(t, a - b)
    # from x and 90 deg from there; the nearer of the two to x.
    turn = 0.5 * np.arctan2(t, a - b)
    turn = np.where(turn > np.pi / 4, turn - np.pi / 2, turn)
    turn = np.where(turn < -np.pi / 4, turn + np.pi / 2, turn)
    # the principal curvatures differ by |(2a - 2b, 2t)|; its variance, the mean of
    # its two components' (least squares: inv(mat) x noise)
    diff = 2.0 * np.hypot(a - b, t)
    var = 2.0 * (inv[:, 0, 0] + inv[:, 1, 1] - 2.0 * inv[:, 0, 1] + inv[:, 2, 2]) * noise
    z = diff / np.sqrt(np.maximum(var, 1e-30))
    return np.where(ok, turn, 0.0), np.where(ok, z, 0.0)


def _ramps(x: np.ndarray, zero_at: float, one_at: float) -> np.ndarray:
    return np.clip((x - zero_at) / (one_at - zero_at), 0.0, 1.0)


def _fit_outline(
    labels: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    reach: np.ndarray,
    hinge: np.ndarray,
    half_length: np.ndarray,
    half_width: np.ndarray,
    prior: float,
    aspect: float,
    iterations: int = 5,
) -> tuple[np.ndarray, np.ndarray]:
    """Per label, the ellipse (centre x, y, turn, log semi-axes a, b; in the plane's x,
    y) through the outline samples and around the blade's own boundary pixels (`hinge`),
    all labels at once: Levenberg-Marquardt on labelled sums (`kernels.outline_system`).

    An outline sample lies `reach` (m) outside the outline it was seen beyond, so it
    counts on the ellipse with semi-axes a + reach, b + reach (an ellipse's parallel
    curve, near enough). A boundary pixel outside the ellipse costs 3 x its distance;
    each kind's terms are divided by the square root of the label's count of them. The
    priors keep a and b near `half_length` and `half_width` and b / a near `aspect`, with
    the weight `prior`, so a leaf with few samples leans on them. Returns the (m, 5)
    parameters (from a = half_length, b = half_width, no shift and no turn) and the
    per-label cost."""
    m = len(half_length)
    counts = [np.bincount(labels[hinge == h], minlength=m) for h in (False, True)]
    scale = np.where(hinge, 3.0, 1.0) / np.sqrt(
        np.maximum(np.where(hinge, counts[1][labels], counts[0][labels]), 1)
    )
    la0 = np.log(np.maximum(half_length, 1e-4))
    lb0 = np.log(np.maximum(half_width, 1e-4))
    log_aspect = math.log(aspect)
    prior_jac = np.zeros((3, 5))
    prior_jac[0, 3], prior_jac[0, 4], prior_jac[1, 3], prior_jac[2, 4] = -1.0, 1.0, 1.0, 1.0
    prior_jac *= prior
    prior_jtj = prior_jac.T @ prior_jac

    def system(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cost, jtj, jtr = outline_system(p, labels, x, y, reach, scale, hinge)
        res = prior * np.stack([p[:, 4] - p[:, 3] - log_aspect, p[:, 3] - la0, p[:, 4] - lb0], 1)
        return cost + np.einsum("ij,ij->i", res, res), jtj + prior_jtj, jtr + res @ prior_jac

    params = np.zeros((m, 5))
    params[:, 3], params[:, 4] = la0, lb0
    damping = np.full(m, 1e-3)
    cost, jtj, jtr = system(params)
    eye = np.eye(5)
    for _ in range(iterations):
        diag = np.einsum("mii->mi", jtj)
        lhs = jtj + (damping[:, None] * diag + 1e-12)[:, :, None] * eye
        trial = params + np.linalg.solve(lhs, -jtr[:, :, None])[:, :, 0]
        t_cost, t_jtj, t_jtr = system(trial)
        better = t_cost < cost
        params = np.where(better[:, None], trial, params)
        cost = np.where(better, t_cost, cost)
        jtj = np.where(better[:, None, None], t_jtj, jtj)
        jtr = np.where(better[:, None], t_jtr, jtr)
        damping = np.where(better, damping * 0.3, damping * 10.0)
    return params, cost
