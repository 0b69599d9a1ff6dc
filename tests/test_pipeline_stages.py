"""The RGB-D road's 3D helpers on exact sphere renders: merged masks split, cut masks joined,
masks that stop short grown, each fruit sized to a millimetre."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from pomona.pipelines.rgbd import RGBDConfig, process_frame
from pomona.rgbd.frustum import frustum_points
from pomona.rgbd.grow import GrowConfig
from pomona.rgbd.neck import NeckSplitConfig
from pomona.rgbd.separate import LeftoverConfig, SeparateConfig, split_by_spheres, trim_foreign
from pomona.segment2d import Instance
from spheres import CAM, render_spheres


class Given:
    """A segmenter that returns the masks it was given (not said to be complete)."""

    def __init__(self, *masks, complete=None):
        self.masks = masks
        if complete is not None:
            self.complete_masks = complete

    def segment(self, color, depth_m=None):
        return [Instance.from_mask(m, 0.9) for m in self.masks]


def _color(ids):
    c = np.zeros((*ids.shape, 3), np.uint8)
    c[:] = (40, 110, 40)
    c[ids > 0] = (170, 30, 30)
    return c


def _run(ids, depth, *masks, complete=None, **cfg):
    seg = Given(*masks, complete=complete)
    return process_frame(_color(ids), depth, CAM, segmenter=seg, config=RGBDConfig(**cfg), rng=0)


def test_one_mask_over_two_touching_fruits_becomes_two():
    a, b = ((-0.04, 0.0, 1.0), 0.04), ((0.04, 0.0, 1.0), 0.04)
    ids, depth = render_spheres([a, b])
    res = _run(ids, depth, ids > 0)
    assert len(res.fruits) == 2
    centers = sorted(f.estimate.center[0] for f in res.fruits)
    assert abs(centers[0] + 0.04) < 0.005 and abs(centers[1] - 0.04) < 0.005
    for f in res.fruits:
        assert abs(f.estimate.diameter - 0.08) < 0.004
    # Without the sphere split (and the outline's neck split) the merged mask stays one fruit,
    # unless the leftover pass finds the other one in what that fruit's trimmed mask left.
    no_neck = NeckSplitConfig(enabled=False)
    no_split = SeparateConfig(sphere_split=False, neck=no_neck)
    no_leftovers = LeftoverConfig(min_fraction=0)
    assert len(_run(ids, depth, ids > 0, separate=no_split, leftovers=no_leftovers).fruits) == 1
    assert len(_run(ids, depth, ids > 0, separate=no_split).fruits) == 2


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
    (g,) = _run(ids, depth, half, grow=GrowConfig(enabled=False)).fruits
    assert (g.mask & full).sum() / (g.mask | full).sum() < 0.6


def test_sphere_split_of_few_or_no_points_is_the_group_itself():
    """split_by_spheres leaves a group too small to hold two fruits alone (an empty one
    included, which once crashed it) and splits two touching spheres' points in two."""
    cfg = RGBDConfig()
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(100, 3)) * 0.01 + [0.0, 0.0, 1.0]
    for g in (np.arange(0), np.arange(30)):
        out = split_by_spheres(pts, g, cfg.separate, cfg.sizing.sphere, rng)
        assert len(out) == 1 and np.array_equal(out[0], g)
    a, b = ((-0.04, 0.0, 1.0), 0.04), ((0.04, 0.0, 1.0), 0.04)
    ids, depth = render_spheres([a, b])
    cloud = CAM.backproject(depth, ids > 0)
    parts = split_by_spheres(cloud, np.arange(len(cloud)), cfg.separate, cfg.sizing.sphere, rng)
    assert len(parts) == 2
    assert sorted(round(float(np.median(cloud[p, 0])), 2) for p in parts) == [-0.04, 0.04]


def test_two_colours_are_two_fruits_only_on_two_spheres():
    """The colour hypothesis of split_by_spheres: a yellow and a red fruit touching give two
    spheres a fruit apart; the red and yellow halves of one bicoloured fruit lie on one sphere
    and give none (it must not be cut in two)."""
    from pomona.rgbd.separate import _colour_spheres

    cfg = RGBDConfig()
    params = cfg.sizing.ransac(min_support_fraction=0.5)
    rng = np.random.default_rng(1)
    yellow, red = (130.0, 170.0), (164.0, 150.0)  # a*, b* (OpenCV's 8-bit scale)
    ids, depth = render_spheres([((-0.03, 0.0, 0.9), 0.042), ((0.045, 0.03, 0.95), 0.035)])
    cloud = CAM.backproject(depth, ids > 0)
    ab = np.where((ids[ids > 0] == 1)[:, None], yellow, red) + rng.normal(0, 3, (len(cloud), 2))
    two = _colour_spheres(cloud, ab, params, rng, cfg.separate)
    assert len(two) == 2
    assert sorted(round(s.radius, 3) for s in two) == [0.035, 0.042]
    ids, depth = render_spheres([((0.0, 0.0, 0.9), 0.042)])
    cloud = CAM.backproject(depth, ids > 0)
    halves = np.where((cloud[:, 0] < 0)[:, None], yellow, red) + rng.normal(0, 3, (len(cloud), 2))
    assert _colour_spheres(cloud, halves, params, rng, cfg.separate) == []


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


def test_a_neighbour_gets_back_what_the_front_fruit_took():
    """The front fruit's mask took in a third of the fruit behind it; that part's depth is off
    the front fruit's sphere, so it is given back, and the fruit behind grows into it."""
    front, back = ((-0.035, 0.0, 1.0), 0.04), ((0.045, 0.0, 1.05), 0.04)
    ids, depth = render_spheres([front, back])
    u = np.arange(512)[None, :]
    b = ids == 2
    cols = np.flatnonzero(b.any(axis=0))
    cut = cols[0] + (cols[-1] - cols[0]) // 3
    taken = b & (u <= cut)
    res = _run(ids, depth, (ids == 1) | taken, b & ~taken)
    assert len(res.fruits) == 2
    f_front, f_back = sorted(res.fruits, key=lambda f: f.estimate.center[2])
    assert (f_front.mask & taken).sum() < 0.1 * taken.sum()
    assert (f_back.mask & b).sum() > 0.9 * b.sum()
    for f in (f_front, f_back):
        assert abs(f.estimate.diameter - 0.08) < 0.003


def test_grow_masks_gives_a_neighbour_back_its_pixels():
    """grow_masks on its own: the front fruit's mask holds a third of the fruit behind (its
    points do not), so that part leaves it and the fruit behind grows into it."""
    from pomona.rgbd.candidate import Candidate
    from pomona.rgbd.grow import grow_masks

    front, back = ((-0.035, 0.0, 1.0), 0.04), ((0.045, 0.0, 1.05), 0.04)
    ids, depth = render_spheres([front, back])
    b = ids == 2
    cols = np.flatnonzero(b.any(axis=0))
    taken = b & (np.arange(512)[None, :] <= cols[0] + (cols[-1] - cols[0]) // 3)
    win = (0, 424, 0, 512)
    cands = [
        Candidate(win, (ids == 1) | taken, None, CAM.backproject(depth, ids == 1)),
        Candidate(win, b & ~taken, None, CAM.backproject(depth, b & ~taken)),
    ]
    cfg = RGBDConfig()
    out = grow_masks(cands, depth, CAM, cfg.grow, cfg.sizing.sphere, np.random.default_rng(0))
    (w0, m0), (w1, m1) = ((c.window, c.mask) for c in out)
    assert all(c.sphere is not None and abs(c.sphere.radius - 0.04) < 0.003 for c in out)
    full0 = np.zeros_like(b)
    full0[w0[0] : w0[1], w0[2] : w0[3]] = m0
    full1 = np.zeros_like(b)
    full1[w1[0] : w1[1], w1[2] : w1[3]] = m1
    assert (full0 & taken).sum() < 0.05 * taken.sum()
    assert (full1 & taken).sum() > 0.9 * taken.sum()


def test_a_mask_that_misses_most_of_the_fruit_grows_in_two_rounds():
    """A colour mask that caught only a third of the fruit (its shadowed side lost): the first
    growth, about that cap's sphere, finds part of the rest; the sphere refitted on the grown
    fruit finds the rest."""
    ids, depth = render_spheres([((0.0, 0.0, 1.0), 0.04)])
    depth = depth + np.random.default_rng(4).normal(0.0, 0.003, depth.shape)
    full = ids == 1
    cols = np.flatnonzero(full.any(axis=0))
    third = full & (np.arange(512)[None, :] < cols[0] + (cols[-1] - cols[0]) // 3)
    (f,) = _run(ids, depth, third).fruits
    assert (f.mask & full).sum() > 0.95 * full.sum()
    assert abs(f.estimate.diameter - 0.08) < 0.003
    (g,) = _run(ids, depth, third, grow=GrowConfig(rounds=1)).fruits
    assert (g.mask & full).sum() < 0.93 * full.sum()


def test_a_fruit_hidden_behind_another_in_its_mask_is_found():
    """One instance covers a fruit and, merged into it, the visible crescent of a second fruit
    mostly hidden behind it (10 cm further, a third of it hidden). The separation keeps the
    front fruit; what it leaves of the mask is separated in turn and is the second fruit."""
    front, back = ((0.0, 0.0, 1.0), 0.04), ((0.05, 0.02, 1.1), 0.04)
    ids, depth = render_spheres([front, back])
    found = _run(ids, depth, ids > 0).fruits
    assert len(found) == 2
    f_front, f_back = sorted(found, key=lambda f: f.estimate.center[2])
    for f, (c, r) in ((f_front, front), (f_back, back)):
        assert np.linalg.norm(f.estimate.center - c) < 0.004
        assert abs(f.estimate.diameter - 2 * r) < 0.004
    assert (f_back.mask & (ids == 2)).sum() > 0.9 * (ids == 2).sum()
    # Without the leftover pass the hidden fruit is lost.
    assert len(_run(ids, depth, ids > 0, leftovers=LeftoverConfig(min_fraction=0.0)).fruits) == 1


def test_a_mask_grows_into_pieces_of_its_fruit_beyond_a_leaf():
    """A stalk in front of the fruit cuts it in two and the colour mask holds only the left
    piece: the right piece is on the fruit's sphere, so the mask grows into it although the two
    do not touch; not when the segmenter says its masks are complete."""
    ids, depth = render_spheres([((0.0, 0.0, 1.1), 0.04)])
    fruit = ids == 1
    leaf = np.zeros_like(fruit)
    leaf[:, 248:253] = True
    depth[leaf & fruit] = 0.9
    seen = fruit & ~leaf
    left = seen & (np.arange(512)[None, :] < 248)
    (f,) = _run(ids, depth, left).fruits
    assert (f.mask & seen).sum() / (f.mask | seen).sum() > 0.9
    assert abs(f.estimate.diameter - 0.08) < 0.003
    no_growth = _run(ids, depth, left, grow=GrowConfig(enabled=False))
    for g in (no_growth, _run(ids, depth, left, complete=True)):
        (f,) = g.fruits
        assert (f.mask & seen).sum() / (f.mask | seen).sum() < 0.8


def test_a_fruit_seen_through_two_instances_keeps_the_better_measurement():
    """Two detections of one fruit (centres 1 cm apart) are one fruit: the estimate of the better
    measured one (a mask that merged two fruits is sized poorly), the union of the masks, the
    higher score. A fruit a diameter away stays apart."""
    from pomona.rgbd.dedupe import dedupe_fruits
    from pomona.rgbd.detections import FruitDetection
    from pomona.rgbd.sizing import FruitEstimate

    def det(x, diameter, std, score, cols):
        mask = np.zeros((40, 60), bool)
        mask[10:20, cols] = True
        conf = float(np.exp(-(std / diameter) / 0.1))
        est = FruitEstimate(
            np.array([x, 0.0, 1.0]), diameter, std, np.full(3, std), 1.0, conf, "sphere", 50
        )
        return FruitDetection.from_mask(mask, np.zeros(4), score, "apple", est, np.zeros((50, 3)))

    merged = det(0.0, 0.11, 0.012, 0.9, slice(0, 20))  # a blob of two fruits, loud std
    good = det(0.01, 0.075, 0.002, 0.6, slice(10, 25))
    other = det(0.08, 0.075, 0.002, 0.5, slice(40, 55))
    out = dedupe_fruits([merged, good, other], 0.5)
    assert len(out) == 2
    one = min(out, key=lambda f: f.estimate.center[0])
    assert one.estimate is good.estimate
    assert one.score == 0.9
    assert np.array_equal(one.mask, merged.mask | good.mask)
    assert np.array_equal(one.box_xyxy, [0, 10, 25, 20])


def test_instance_window_is_the_masks_box_whatever_the_given_box():
    # The window of an instance is its mask's bounding box (plus the margin), found inside the
    # segmenter's box when that holds the mask, and over the whole frame when it does not.
    from pomona.pipelines.rgbd import _instance_window, _window

    mask = np.zeros((60, 80), bool)
    mask[10:20, 30:45] = True
    tight = Instance.from_mask(mask, 0.9)
    loose = Instance(mask, np.array([25.0, 5.0, 50.0, 30.0]), 0.9)  # a box around the mask
    wrong = Instance(mask, np.array([0.0, 0.0, 20.0, 15.0]), 0.9)  # a box that misses it
    for inst in (tight, loose, wrong):
        for margin in (0, 4, 40):
            assert _instance_window(inst, margin) == _window(mask, margin)
    assert _window(mask, 4) == (6, 24, 26, 49)


def test_the_sizing_takes_a_sphere_already_fitted_the_same_way():
    """A candidate's sphere is the sizing's measuring sphere only where it was fitted with the
    measuring parameters to all of the candidate's points: then it is not fitted again (the
    estimate holds that very sphere); the mask growth's rough sphere (other parameters) is not."""
    from pomona.fit import fit_sphere_ransac
    from pomona.rgbd.candidate import Candidate
    from pomona.rgbd.sizing import (
        SizingConfig,
        measure_fruit_rgbd,
        measuring_params,
        reusable_sphere,
    )

    ids, depth = render_spheres([((0.0, 0.0, 1.0), 0.04)])
    cfg = SizingConfig()
    pts = CAM.backproject(depth, ids == 1)[::4][: cfg.max_fit_points]
    cand = Candidate((0, 424, 0, 512), ids == 1, None, pts)
    assert reusable_sphere(cand, cfg) is None
    sph = fit_sphere_ransac(pts, measuring_params(cfg), rng=0)
    assert reusable_sphere(cand.with_sphere(sph, measuring_params(cfg), len(pts)), cfg) is sph
    assert reusable_sphere(cand.with_sphere(sph, measuring_params(cfg), len(pts) - 1), cfg) is None
    rough = RGBDConfig().sizing.sphere.ransac(min_support_fraction=0.5, max_iterations=500)
    assert reusable_sphere(cand.with_sphere(sph, rough, len(pts)), cfg) is None
    est = measure_fruit_rgbd(ids == 1, depth, CAM, pts, config=cfg, sphere=sph, rng=0)
    assert est.sphere is sph and abs(est.diameter - 0.08) < 0.002
