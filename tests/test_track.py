"""Fruits registered and tracked across frames (pomona.track) on synthetic constellations.

A "tree" is 25 fruit centres 7.5 cm apart or more in a 0.8 x 0.8 x 0.4 m crown, diameters
65-90 mm. A "view" sees 85 % of them through a camera moved up to 30 degrees and 30 cm, with
3 mm of noise on each centre (more along the ray), 2 mm on each diameter, and two fruits that
are not there (misdetections)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pomona.errors import InputError
from pomona.track import FrameFruits, TrackOptions, register_fruits, rigid_fit, track_fruits

DIAM_SD = 0.002
CENTER_SD = np.array([0.0015, 0.0015, 0.003])


def _tree(rng, n=25):
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform([-0.4, -0.4, 1.0], [0.4, 0.4, 1.4])
        if all(np.linalg.norm(p - q) >= 0.075 for q in pts):
            pts.append(p)
    return np.array(pts), rng.uniform(0.065, 0.09, n)


def _pose(rng, max_deg=30.0, max_shift=0.3):
    """(4, 4) camera-from-tree transform: a random rotation about the crown's centre."""
    rot = Rotation.from_rotvec(rng.normal(size=3) / 3**0.5 * np.radians(rng.uniform(0, max_deg)))
    t = np.eye(4)
    t[:3, :3] = rot.as_matrix()
    centre = np.array([0.0, 0.0, 1.2])
    t[:3, 3] = centre - rot.apply(centre) + rng.uniform(-max_shift, max_shift, 3) * [1, 1, 0.3]
    return t


def _view(rng, centres, diam, pose, keep=0.85, spurious=2):
    """(FrameFruits, truth index per fruit, -1 for a spurious one, true centres in the view)."""
    seen = np.flatnonzero(rng.random(len(centres)) < keep)
    cam = centres[seen] @ pose[:3, :3].T + pose[:3, 3]
    fake = rng.uniform([-0.5, -0.5, 1.0], [0.5, 0.5, 1.5], (spurious, 3))
    c = np.vstack([cam, fake])
    d = np.r_[diam[seen], rng.uniform(0.065, 0.09, spurious)]
    order = rng.permutation(len(c))
    c, d, idx = c[order], d[order], np.r_[seen, np.full(spurious, -1)][order]
    noisy = c + rng.normal(size=c.shape) * CENTER_SD
    ff = FrameFruits(
        noisy,
        d + rng.normal(size=len(d)) * DIAM_SD,
        np.full(len(d), DIAM_SD),
        np.tile(CENTER_SD, (len(d), 1)),
    )
    return ff, idx, c


def test_rigid_fit_is_exact_and_proper():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(10, 3))
    t = _pose(rng, 90.0)
    b = a @ t[:3, :3].T + t[:3, 3]
    assert np.allclose(rigid_fit(a, b), t, atol=1e-9)
    # A mirror image is fitted by the best rotation, not by a reflection.
    assert np.linalg.det(rigid_fit(a, a * [-1, 1, 1])[:3, :3]) == pytest.approx(1.0)


def test_registration_recovers_the_motion_and_matches_only_the_same_fruits():
    rng = np.random.default_rng(1)
    for _ in range(20):
        centres, diam = _tree(rng)
        pa, pb = _pose(rng), _pose(rng)
        a, ia, _ = _view(rng, centres, diam, pa)
        b, ib, _ = _view(rng, centres, diam, pb)
        reg = register_fruits(a, b)
        assert reg is not None
        pairs = reg.pairs
        assert (ia[pairs[:, 0]] == ib[pairs[:, 1]]).all() and (ia[pairs[:, 0]] >= 0).all()
        shared = len(set(ia[ia >= 0]) & set(ib[ib >= 0]))
        assert len(pairs) >= 0.9 * shared
        truth = pb @ np.linalg.inv(pa)
        err_deg = Rotation.from_matrix(reg.b_from_a[:3, :3] @ truth[:3, :3].T).magnitude()
        assert np.degrees(err_deg) < 1.0
        x = np.array([0.0, 0.0, 1.2])
        moved = reg.b_from_a[:3, :3] @ x + reg.b_from_a[:3, 3]
        assert np.linalg.norm(moved - (truth[:3, :3] @ x + truth[:3, 3])) < 0.004
        assert reg.rms < 0.008  # 5.2 mm expected from the centres' noise


def test_unrelated_trees_mirror_images_and_sparse_frames_are_not_registered():
    rng = np.random.default_rng(2)
    for _ in range(40):
        a, _, _ = _view(rng, *_tree(rng), _pose(rng))
        b, _, _ = _view(rng, *_tree(rng), _pose(rng))
        assert register_fruits(a, b) is None
    centres, diam = _tree(rng)
    a, _, _ = _view(rng, centres, diam, np.eye(4), keep=1.0, spurious=0)
    mirror = FrameFruits(a.centers * [-1, 1, 1], a.diameters, a.diameter_std, a.center_std)
    assert register_fruits(a, mirror) is None
    # Four fruits, all shared: too few to tell a registration from chance.
    few, _, _ = _view(rng, centres[:4], diam[:4], np.eye(4), keep=1.0, spurious=0)
    assert register_fruits(few, few) is None
    assert register_fruits(few, few, TrackOptions(min_pairs=4)) is not None


def test_tracks_fuse_sizes_and_centres_over_the_views():
    rng = np.random.default_rng(3)
    single, fused, c_single, c_fused, z = [], [], [], [], []
    for _ in range(4):
        centres, diam = _tree(rng)
        views = [_view(rng, centres, diam, _pose(rng)) for _ in range(5)]
        tr = track_fruits([v[0] for v in views])
        # Each track is one true fruit (the spurious ones are tracks of their own).
        owner: dict[int, int] = {}
        for (ff, idx, true_c), tk, dk, sk, ck, vk in zip(
            views, tr.track, tr.diameter, tr.diameter_std, tr.center, tr.views, strict=True
        ):
            for j, i in enumerate(idx):
                if i < 0:
                    assert vk[j] == 1
                    continue
                assert owner.setdefault(int(tk[j]), int(i)) == i
                assert vk[j] >= 2
                single.append(ff.diameters[j] - diam[i])
                fused.append(dk[j] - diam[i])
                z.append((dk[j] - diam[i]) / sk[j])
                c_single.append(np.linalg.norm(ff.centers[j] - true_c[j]))
                c_fused.append(np.linalg.norm(ck[j] - true_c[j]))
        assert tr.n_tracks == len(owner) + 2 * len(views)
        assert set(tr.group) == {0}
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    # About 4.3 views a fruit: independent errors shrink by ~1/sqrt(4.3) = 0.48.
    assert rms(fused) < 0.6 * rms(single), (rms(fused), rms(single))
    assert np.mean(c_fused) < 0.75 * np.mean(c_single)
    # The stated uncertainty allows for views' errors correlated at 0.2 (these are not): z ~0.8.
    assert 0.6 < rms(z) < 1.1, rms(z)


def test_a_view_far_off_is_left_out_and_frames_of_other_trees_stay_apart():
    rng = np.random.default_rng(4)
    centres, diam = _tree(rng)
    views = [_view(rng, centres, diam, _pose(rng), keep=1.0, spurious=0) for _ in range(4)]
    ff, idx, _ = views[2]
    j = int(np.flatnonzero(idx == 0)[0])
    d = ff.diameters.copy()
    d[j] += 0.025  # a leaf taken in with the fruit
    views[2] = (FrameFruits(ff.centers, d, ff.diameter_std, ff.center_std), idx, None)
    other, _, _ = _view(rng, *_tree(rng), np.eye(4))
    tr = track_fruits([v[0] for v in views] + [other])
    k = int(np.flatnonzero(views[0][1] == 0)[0])
    assert tr.views[0][k] == 3
    assert abs(tr.diameter[0][k] - diam[0]) < 0.003
    assert tr.diameter[2][j] == tr.diameter[0][k]  # the outlier's record gets the track's size
    assert tr.group[4] != tr.group[0] and (tr.views[4] == 1).all()
    assert np.allclose(tr.pose[4], np.eye(4))
    assert not set(tr.track[4]) & set(np.concatenate(tr.track[:4]))


def test_frames_without_fruits_and_bad_input():
    rng = np.random.default_rng(5)
    empty = FrameFruits(np.zeros((0, 3)), [], [], np.zeros((0, 3)))
    a, _, _ = _view(rng, *_tree(rng), np.eye(4))
    tr = track_fruits([empty, a, empty])
    assert [len(t) for t in tr.track] == [0, len(a), 0] and tr.n_tracks == len(a)
    assert track_fruits([]).n_tracks == 0
    with pytest.raises(InputError, match="finite"):
        FrameFruits([[0, 0, np.nan]], [0.07], [0.001], [[0.001] * 3])
    with pytest.raises(InputError, match="positive"):
        FrameFruits([[0, 0, 1]], [0.07], [0.0], [[0.001] * 3])
    with pytest.raises(InputError, match="positive"):
        FrameFruits([[0, 0, 1]], [0.07], [0.001], [[0.001, 0, 0.001]])
    for bad in ({"window": 0}, {"min_pairs": 2}, {"match_distance": -1.0}, {"min_shared": 2}):
        with pytest.raises(InputError):
            TrackOptions(**bad)
