"""The RGB-D road's 3D helpers on exact sphere renders: merged masks split, cut masks joined,
masks that stop short grown, each fruit sized to a millimetre."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from pomona.frustum import frustum_points
from pomona.pipelines.rgbd import RGBDConfig, process_frame
from pomona.segment2d import Instance
from pomona.separate import split_by_spheres, trim_foreign
from spheres import CAM, render_spheres


class Given:
    """A segmenter that returns the masks it was given."""

    def __init__(self, *masks):
        self.masks = masks

    def segment(self, color, depth_m=None):
        return [Instance.from_mask(m, 0.9) for m in self.masks]


def _color(ids):
    c = np.zeros((*ids.shape, 3), np.uint8)
    c[:] = (40, 110, 40)
    c[ids > 0] = (170, 30, 30)
    return c


def _run(ids, depth, *masks, **cfg):
    return process_frame(
        _color(ids), depth, CAM, segmenter=Given(*masks), config=RGBDConfig(**cfg), rng=0
    )


def test_one_mask_over_two_touching_fruits_becomes_two():
    a, b = ((-0.04, 0.0, 1.0), 0.04), ((0.04, 0.0, 1.0), 0.04)
    ids, depth = render_spheres([a, b])
    res = _run(ids, depth, ids > 0)
    assert len(res.fruits) == 2
    centers = sorted(f.estimate.center[0] for f in res.fruits)
    assert abs(centers[0] + 0.04) < 0.005 and abs(centers[1] - 0.04) < 0.005
    for f in res.fruits:
        assert abs(f.estimate.diameter - 0.08) < 0.004
    # Without the sphere split the merged mask stays one fruit.
    assert len(_run(ids, depth, ids > 0, sphere_split=False).fruits) == 1


def test_a_fruit_cut_in_two_by_a_leaf_stays_one():
    ids, depth = render_spheres([((0.0, 0.0, 1.1), 0.04)])
    mask = ids == 1
    leaf = np.zeros_like(mask)
    leaf[:, 253:258] = True  # a thin stalk across it, nearer the camera
    depth[leaf & mask] = 0.9
    res = _run(ids, depth, mask & ~leaf)
    assert len(res.fruits) == 1
    assert abs(res.fruits[0].estimate.diameter - 0.08) < 0.003


def test_a_mask_that_misses_half_the_fruit_is_grown():
    ids, depth = render_spheres([((0.0, 0.0, 1.0), 0.04)])
    full = ids == 1
    half = full.copy()
    half[:, 256:] = False  # the colour segmenter saw only the left half
    res = _run(ids, depth, half)
    (f,) = res.fruits
    iou = (f.mask & full).sum() / (f.mask | full).sum()
    assert iou > 0.9
    assert abs(f.estimate.diameter - 0.08) < 0.003
    (g,) = _run(ids, depth, half, grow_masks=False).fruits
    assert (g.mask & full).sum() / (g.mask | full).sum() < 0.6


def test_sphere_split_of_few_or_no_points_is_the_group_itself():
    """split_by_spheres leaves a group too small to hold two fruits alone (an empty one
    included, which once crashed it) and splits two touching spheres' points in two."""
    cfg = RGBDConfig()
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(100, 3)) * 0.01 + [0.0, 0.0, 1.0]
    for g in (np.arange(0), np.arange(30)):
        out = split_by_spheres(pts, g, cfg, rng)
        assert len(out) == 1 and np.array_equal(out[0], g)
    a, b = ((-0.04, 0.0, 1.0), 0.04), ((0.04, 0.0, 1.0), 0.04)
    ids, depth = render_spheres([a, b])
    cloud = CAM.backproject(depth, ids > 0)
    parts = split_by_spheres(cloud, np.arange(len(cloud)), cfg, rng)
    assert len(parts) == 2
    assert sorted(round(float(np.median(cloud[p, 0])), 2) for p in parts) == [-0.04, 0.04]


def test_a_mask_that_runs_onto_a_fruit_behind_is_trimmed():
    """The colour mask of a fruit takes in part of another fruit 25 cm behind it (a red blob
    joined to it in the image): those pixels' depth is not the fruit's, so they leave its mask
    and its outline, which would otherwise read it far too large."""
    front, back = ((0.0, 0.0, 1.0), 0.04), ((0.07, 0.0, 1.25), 0.04)
    ids, depth = render_spheres([front, back])
    spill = (ids == 2) & (np.arange(512)[None, :] < 300)
    mask = (ids == 1) | spill
    assert spill.sum() > 0.3 * (ids == 1).sum()
    (f,) = [g for g in _run(ids, depth, mask).fruits if g.estimate.center[2] < 1.1]
    assert not (f.mask & spill).any()
    assert abs(f.estimate.diameter - 0.08) < 0.003
    fr = frustum_points(depth, CAM, mask)
    own = np.flatnonzero(fr.points_cam[:, 2] < 1.1)
    assert np.array_equal(trim_foreign(mask, fr, [own]), ids == 1)
    # A thin ring of foreign depth at the mask's edge (the limb's mixed pixels) stays.
    ring = (ids == 1) & ~ndimage.binary_erosion(ids == 1, iterations=2)
    keep = np.flatnonzero(~ring[fr.pixels[:, 1], fr.pixels[:, 0]] & (fr.points_cam[:, 2] < 1.1))
    assert np.array_equal(trim_foreign(mask & (ids == 1), fr, [keep]), ids == 1)
