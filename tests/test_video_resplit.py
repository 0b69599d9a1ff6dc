"""Instances holding two fruits cut along a sized fruit's projected outline."""

import numpy as np
import pytest

from pomona.camera import CameraIntrinsics
from pomona.errors import InputError
from pomona.segment2d import Instance
from pomona.video.associate import FruitTrack, View
from pomona.video.resplit import (
    CircleSplitConfig,
    ResplitConfig,
    projected_disc,
    split_by_circles,
    split_by_spheres,
)

K = CameraIntrinsics(width=160, height=120, fx=200.0, fy=200.0, cx=79.5, cy=59.5)
POSE = np.hstack([np.eye(3), np.zeros((3, 1))])  # camera at the origin, looking down +z


def _disc(u, v, r):
    yy, xx = np.mgrid[:120, :160]
    return (xx - u) ** 2 + (yy - v) ** 2 <= r * r


def test_projected_disc_of_a_sphere_ahead():
    uv, rho = projected_disc(View("a", POSE, K, ()), np.array([0.0, 0.0, 1.0]), 0.04)
    assert np.allclose(uv, [79.5, 59.5])
    assert abs(rho - 200 * 0.04 / np.sqrt(1 - 0.04**2)) < 1e-9  # f tan(asin(r / D))
    assert projected_disc(View("a", POSE, K, ()), np.array([0.0, 0.0, -1.0]), 0.04) is None


def test_a_merged_neighbour_is_cut_off_as_its_own_instance():
    # A fruit of radius 0.04 m at 1 m (8 px) and a neighbour's disc merged into its mask.
    fruit, neighbour = _disc(79.5, 59.5, 8.0), _disc(93.5, 59.5, 7.0)
    other = Instance.from_mask(_disc(30, 30, 6), 0.8)
    view = View("a", POSE, K, (Instance.from_mask(fruit | neighbour, 0.9), other))
    track = FruitTrack(members=((0, 0),), center=np.array([0.0, 0.0, 1.0]), radius=0.04)
    out, n = split_by_spheres([view], [track], [(track.center, 0.04)])
    assert n == 1 and len(out[0].instances) == 3
    kept, untouched, piece = out[0].instances
    assert untouched is out[0].instances[1] and np.array_equal(untouched.mask, other.mask)
    rho = projected_disc(view, track.center, 0.04)[1]
    assert not (kept.mask & ~_disc(79.5, 59.5, rho + 3.0)).any()  # within 3 px of the outline
    assert np.array_equal(kept.mask & fruit, fruit)
    assert piece.mask.sum() > 0.6 * (neighbour & ~fruit).sum()
    assert not (piece.mask & fruit).any() and piece.score == 0.9
    # A mask within the outline (and its pad) is left as it is.
    alone = View("b", POSE, K, (Instance.from_mask(fruit, 0.9),))
    same, n0 = split_by_spheres([alone], [track], [(track.center, 0.04)])
    assert n0 == 0 and np.array_equal(same[0].instances[0].mask, fruit)
    with pytest.raises(InputError, match="ResplitConfig"):
        ResplitConfig(rounds=0)


def _views_of(*masks):
    return [View("a", POSE, K, tuple(Instance.from_mask(m, 0.7) for m in masks))]


def test_a_fruit_and_the_rims_of_hidden_neighbours_are_cut_apart_in_2d():
    front, behind, below = _disc(60, 60, 12), _disc(79, 62, 11), _disc(55, 78, 10)
    out, n = split_by_circles(_views_of(front | behind), rng=0)
    assert n == 1 and len(out[0].instances) == 2
    kept, piece = (i.mask for i in out[0].instances)
    assert (kept & front).sum() >= 0.97 * front.sum() and not (kept & ~_disc(60, 60, 15)).any()
    assert (piece & behind).sum() >= 0.9 * piece.sum() and piece.sum() > 0.6 * (
        behind & ~front
    ).sum()
    assert out[0].instances[1].score == 0.7
    # Three touching fruits: one instance per fruit, each mostly one fruit's pixels.
    out3, _ = split_by_circles(_views_of(front | behind | below), rng=0)
    parts = [i.mask for i in out3[0].instances]
    assert len(parts) == 3
    owners = sorted(int(np.argmax([(p & d).sum() for d in (front, behind, below)])) for p in parts)
    assert owners == [0, 1, 2]


def test_one_fruit_is_left_whole_by_the_2d_cut():
    yy, xx = np.mgrid[:120, :160]
    fruit = _disc(60, 60, 12)
    leaf = fruit & ~((yy - 0.5 * xx > 20) & (yy - 0.5 * xx < 25))  # a leaf's stripe across it
    oblong = ((xx - 60) / 13.2) ** 2 + ((yy - 60) / 12) ** 2 <= 1  # aspect 1.1
    bitten = fruit & ~_disc(72, 60, 6)  # a leaf's round edge over its side
    out, n = split_by_circles(_views_of(fruit, leaf, oblong, bitten), rng=0)
    assert n == 0 and len(out[0].instances) == 4
    with pytest.raises(InputError, match="CircleSplitConfig"):
        CircleSplitConfig(min_coverage=0)


def test_cropped_instances_are_cut_as_full_masks_are():
    from pomona.video.crops import CropInstance

    # two touching fruits, and a pair at the image's corner (the crop's window clipped there)
    masks = [_disc(60, 60, 12) | _disc(79, 62, 11), _disc(4, 6, 9) | _disc(19, 3, 8)]
    full = [View("a", POSE, K, tuple(Instance.from_mask(m, 0.7) for m in masks))]
    crops = [View("a", POSE, K, tuple(CropInstance.from_mask(m, 0.7) for m in masks))]
    for cut in (lambda v: split_by_circles(v, rng=0), _cut_by_spheres):
        (a,), n_a = cut(full)
        (b,), n_b = cut(crops)
        assert n_a == n_b >= 1 and len(a.instances) == len(b.instances)
        for i, j in zip(a.instances, b.instances, strict=True):
            assert isinstance(j, CropInstance) and np.array_equal(i.mask, j.mask)


def _cut_by_spheres(views):
    # spheres of radius 0.04 m at 1 m (8 px) on the first fruit of each mask
    tracks = [FruitTrack(members=((0, k),), center=c, radius=0.04) for k, c in enumerate(_AT)]
    return split_by_spheres(views, tracks, [(t.center, 0.04) for t in tracks])


_AT = [np.array([(u - 79.5) / 200, (v - 59.5) / 200, 1.0]) for u, v in ((60, 60), (4, 6))]
