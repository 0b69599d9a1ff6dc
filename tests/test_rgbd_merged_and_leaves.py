"""Merged neighbours split by their outline's neck; flat leaf outlines rejected by their depth."""

from dataclasses import replace

import numpy as np
import pytest

from pomona.camera import CameraIntrinsics
from pomona.rgbd.neck import NeckSplitConfig, neck_split
from pomona.segment2d import Instance
from spheres import render_spheres

YY, XX = np.indices((140, 220))


def _disc(cx, cy, r):
    return (XX - cx) ** 2 + (YY - cy) ** 2 <= r * r


def _iou(a, b):
    return np.count_nonzero(a & b) / np.count_nonzero(a | b)


@pytest.mark.parametrize("overlap", [0.0, 4.0])
def test_two_touching_discs_are_split_into_each(overlap):
    a, b = _disc(70, 70, 32), _disc(70 + 32 + 26 - overlap, 72, 26)
    parts = neck_split(a | b)
    assert len(parts) == 2
    big, small = sorted(parts, key=np.count_nonzero, reverse=True)
    assert _iou(big, a) > 0.95 and _iou(small, b) > 0.93


@pytest.mark.parametrize(
    "mask",
    [
        _disc(110, 70, 42),  # one fruit
        _disc(110, 70, 42) & ~((XX > 106) & (XX < 114)),  # a leaf across it: two lobes, one circle
        _disc(110, 70, 42) & ~(np.abs((XX - 110) - 0.6 * (YY - 70)) < 4),  # the same, slanted
        _disc(110, 70, 42) & ~_disc(152, 70, 16),  # a bite out of its side
        _disc(110, 70, 42) | ((XX > 150) & (XX < 190) & (np.abs(YY - 70) < 6)),  # a leaf bit
        _disc(80, 70, 32) | _disc(120, 72, 30),  # two overlapping far (no neck): left alone
    ],
)
def test_one_fruit_is_not_split(mask):
    assert len(neck_split(mask)) == 1


def test_disabled_neck_split_keeps_the_mask():
    m = _disc(70, 70, 32) | _disc(128, 72, 26)
    assert len(neck_split(m, NeckSplitConfig(enabled=False))) == 1


CAM = CameraIntrinsics(480, 360, 900.0, 900.0, 239.5, 179.5)


class _Given:
    complete_masks = False

    def __init__(self, masks):
        self.masks = masks

    def segment(self, color, depth_m=None):
        return [Instance.from_mask(m, 1.0) for m in self.masks]


def _road(neck: bool):
    from pomona.pipelines import rgbd as road
    from pomona.rgbd.sizing_config import field_sizing

    cfg = road.RGBDConfig()
    # The depth cannot tell the two apart here (no clustering, no sphere split, no leftovers):
    # the outline must.
    sep = replace(
        cfg.separate, cluster=False, sphere_split=False, neck=NeckSplitConfig(enabled=neck)
    )
    left = replace(cfg.leftovers, min_fraction=0.0)
    return road, replace(cfg, sizing=field_sizing(cfg.sizing), separate=sep, leftovers=left)


def _pair(r1=0.040, r2=0.034, z=1.3, noise=0.0015):
    c1, c2 = np.array([-0.95 * r1, 0.0, z]), np.array([0.95 * r2, 0.01, z + 0.005])
    ids, depth = render_spheres([(c1, r1), (c2, r2)], wall=2.0, cam=CAM)
    depth = depth + np.random.default_rng(0).normal(0.0, noise, depth.shape)
    color = np.zeros((*depth.shape, 3), np.uint8)
    color[:] = (50, 110, 40)
    color[ids > 0] = (185, 40, 35)
    return ids, depth, color


@pytest.mark.parametrize("neck", [True, False])
def test_the_road_sizes_two_merged_neighbours_as_two(neck):
    road, cfg = _road(neck)
    ids, depth, color = _pair()
    res = road.process_frame(color, depth, CAM, config=cfg, segmenter=_Given([ids > 0]), rng=0)
    sizes = sorted(f.estimate.diameter for f in res.fruits)
    if not neck:  # without it: one fruit, the other lost in it
        assert len(sizes) == 1
        return
    assert len(sizes) == 2
    assert sizes == pytest.approx([0.068, 0.080], abs=0.003)


def _measure(depth, mask, flat_share):
    from pomona.rgbd.sizing import measure_fruit_rgbd
    from pomona.rgbd.sizing_config import field_sizing

    cfg = replace(field_sizing(), flat_max_share=flat_share)
    color = np.zeros((*depth.shape, 3), np.uint8)
    color[:] = (50, 110, 40)
    color[mask] = (185, 40, 35)
    return measure_fruit_rgbd(mask, depth, CAM, config=cfg, color=color, rng=0)


@pytest.mark.parametrize("flat_share", [0.4, 0.0])
def test_a_flat_patch_outlined_as_a_fruit_is_left_out(flat_share):
    # A leaf 1.25 m away, tilted, 70 mm across, with 1.5 mm of noise, outlined as a fruit.
    ids, _ = render_spheres([(np.array([0.0, 0.0, 1.285]), 0.035)], wall=2.0, cam=CAM)
    mask = ids > 0
    u = np.arange(CAM.width)[None, :] + np.zeros((CAM.height, 1))
    depth = 1.25 + 0.3 * (u - CAM.cx) / CAM.fx * 1.25
    depth = depth + np.random.default_rng(1).normal(0.0, 0.0015, depth.shape)
    depth = np.where(mask, depth, 2.0)
    est = _measure(depth, mask, flat_share)
    if flat_share > 0:
        assert est is None
    else:  # without the rule the leaf is a fruit of about its outline's size
        assert est is not None and abs(est.diameter - 0.070) < 0.012


@pytest.mark.parametrize("visible", [1.0, 0.6])
def test_a_fruit_is_kept_and_sized(visible):
    c = np.array([0.0, 0.0, 1.285])
    ids, depth = render_spheres([(c, 0.035)], wall=2.0, cam=CAM)
    depth = depth + np.random.default_rng(2).normal(0.0, 0.0015, depth.shape)
    u = np.arange(CAM.width)[None, :]
    edge = CAM.cx + (2 * visible - 1) * 0.035 / 1.285 * CAM.fx
    mask = (ids > 0) & (u <= edge)
    est = _measure(depth, mask, 0.4)
    assert est is not None and abs(est.diameter - 0.070) < 0.004


@pytest.mark.parametrize("agreement", [0.5, 0.0])
def test_a_leaf_in_front_of_a_fruit_is_not_a_fruit_of_its_own(agreement):
    from pomona.pipelines import rgbd as road
    from pomona.rgbd.sizing_config import field_sizing

    # A green leaf 8 cm in front of a red 70 mm fruit, the segmenter's mask over both.
    ids, depth = render_spheres([(np.array([0.0, 0.0, 1.3]), 0.035)], wall=2.0, cam=CAM)
    v, u = np.indices(depth.shape)
    leaf = ((u - 240) / 20) ** 2 + ((v - 185) / 12) ** 2 <= 1
    depth = np.where(leaf, 1.2 + 0.2 * (u - 240) / 900 * 1.2, depth)
    depth = depth + np.random.default_rng(0).normal(0.0, 0.0015, depth.shape)
    color = np.zeros((*depth.shape, 3), np.uint8)
    color[:] = (50, 110, 40)
    color[ids > 0] = (185, 40, 35)
    color[leaf] = (70, 140, 50)
    cfg = road.RGBDConfig()
    sep = replace(cfg.separate, colour_agreement=agreement)
    cfg = replace(cfg, sizing=field_sizing(cfg.sizing), separate=sep)
    seg = _Given([(ids > 0) | leaf])
    sizes = [
        f.estimate.diameter
        for f in road.process_frame(color, depth, CAM, config=cfg, segmenter=seg, rng=0).fruits
    ]
    if agreement:
        assert sizes == [pytest.approx(0.070, abs=0.002)]
    else:  # without the colour check the leaf is a fruit too
        assert len(sizes) == 2


def _painted(mask_colours, shape=(140, 220)):
    img = np.zeros((*shape, 3), np.uint8)
    img[:] = (50, 110, 40)
    for m, c in mask_colours:
        img[m] = c
    return img


def test_a_green_leaf_bit_leaves_the_mask_and_hides_its_edge():
    from pomona.rgbd.leaf_trim import trim_green

    fruit = _disc(100, 70, 30)
    leaf = (((XX - 135) / 16.0) ** 2 + ((YY - 70) / 8.0) ** 2 <= 1) & ~fruit
    kept, taken = trim_green(
        fruit | leaf, _painted([(fruit, (185, 40, 35)), (leaf, (70, 140, 50))]), 8.0
    )
    assert _iou(kept, fruit) > 0.97 and _iou(taken, leaf) > 0.9


def test_a_leaf_across_the_fruit_leaves_the_larger_piece():
    from pomona.rgbd.leaf_trim import trim_green

    fruit = _disc(100, 70, 30)
    strip = fruit & (XX > 112) & (XX < 118)
    kept, taken = trim_green(fruit, _painted([(fruit, (185, 40, 35)), (strip, (70, 140, 50))]), 8.0)
    assert not (kept & (XX >= 118)).any() and np.count_nonzero(kept) > 0.6 * np.count_nonzero(fruit)
    assert taken[strip].mean() > 0.7 and taken[fruit & (XX >= 118)].all()


@pytest.mark.parametrize("case", ["specks", "green fruit"])
def test_a_fruit_is_left_whole(case):
    from pomona.rgbd.leaf_trim import trim_green

    fruit = _disc(100, 70, 30)
    if case == "specks":  # a yellow fruit, 3 % of its pixels greenish, one by one
        specks = fruit & (np.random.default_rng(0).random(fruit.shape) < 0.03)
        img = _painted([(fruit, (215, 190, 60)), (specks, (150, 190, 60))])
    else:  # a green fruit (or a leaf): nothing to tell it by, so (almost) nothing is taken
        img = _painted([(fruit, (90, 160, 60))])
    kept, taken = trim_green(fruit, img, 8.0)
    assert np.array_equal(kept | taken, fruit) and np.count_nonzero(taken) < 0.01 * fruit.sum()
