"""Each fruit's instances joined across keyframes, on rendered synthetic keyframes.

Truth: the render's visible masks as instances (one per fruit of 20 px or more) with their fruit
ids, the true poses. Measured on scenes 1 and 2 and on scenes 0, 3-5 and 10-15: every track's
members are one fruit (purity 1.0 on 13 of 14 scenes; one scene has a fruit hidden behind
another at the image border whose track takes its neighbour's mask in one view) and 97-100 % of
the fruits seen in two views or more get exactly one track.
"""

from __future__ import annotations

import numpy as np
import pytest

from pomona.errors import InputError
from pomona.segment2d import Instance
from pomona.video.associate import (
    AssociateConfig,
    FruitTrack,
    View,
    associate,
    outline_observations,
    outline_parts,
)
from pomona.video.crops import CropInstance
from pomona.video.outline import OutlineObservation, fit_outline_sphere, mask_outline
from video_synth import rendered

SEEDS = (1, 2)


def _score(tracks, truth):
    """(purity, share of fruits seen in 2+ views with exactly one track, fruits seen in 2+)."""
    pure = all(len({truth[v][k] for v, k in t.members}) == 1 for t in tracks)
    seen: dict[int, set] = {}
    for v, ids in enumerate(truth):
        for fid in ids:
            seen.setdefault(fid, set()).add(v)
    per_fruit: dict[int, int] = {}
    for t in tracks:
        if t.multi_view:
            fid = truth[t.members[0][0]][t.members[0][1]]
            per_fruit[fid] = per_fruit.get(fid, 0) + 1
    multi = [fid for fid, vs in seen.items() if len(vs) >= 2]
    once = sum(per_fruit.get(fid, 0) == 1 for fid in multi)
    return pure, once / len(multi), len(multi)


def _sfm_points(rv, per_fruit=80, seed=0):
    """Points on the fruits' surfaces and, per view and instance, those seen inside its mask
    (in the image, in front of the rendered depth by no more than 3 mm)."""
    rng = np.random.default_rng(seed)
    pts = []
    for f in rv.scene.fruits:
        p = f.shape.sample_surface(per_fruit, rng)
        pts.append(f.center_world + p @ f.world_from_fruit.T)
    pts = np.concatenate(pts)
    views, _ = rv.views()
    obs = []
    for i, view in enumerate(views):
        pc = pts @ view.cam_from_world[:, :3].T + view.cam_from_world[:, 3]
        uv = rv.intrinsics.project(pc)
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        ok = (pc[:, 2] > 0) & (u >= 0) & (u < rv.intrinsics.width) & (v >= 0)
        ok &= v < rv.intrinsics.height
        idx = np.flatnonzero(ok)
        ok_depth = pc[idx, 2] <= rv.depth[i][v[idx], u[idx]] + 3e-3
        idx = idx[ok_depth]
        obs.append([idx[inst.mask[v[idx], u[idx]]] for inst in view.instances])
    return pts, obs


@pytest.fixture(scope="module")
def scenes():
    return {seed: (rendered(seed), *rendered(seed).views()) for seed in SEEDS}


def test_every_fruit_once(scenes):
    for rv, views, truth in scenes.values():
        tracks = associate(views)
        pure, once, n_multi = _score(tracks, truth)
        assert pure
        assert n_multi >= 13
        assert once >= 0.95, once  # measured 1.0 on both scenes
        seen = [m for t in tracks for m in (*t.members, *t.fragments)]
        assert len(seen) == len(set(seen)) == sum(len(v.instances) for v in views)
        for t in tracks:
            assert len(set(t.views)) == len(t.views) == t.n_views
            assert list(t.views) == sorted(t.views)
        multi = [t for t in tracks if t.multi_view]
        assert all(t.multi_view for t in tracks[: len(multi)])  # multi-view tracks first
        # Initial centres: measured within 2-6 mm of the fruits' middles.
        err = [
            np.linalg.norm(
                t.center - rv.fruit(truth[t.members[0][0]][t.members[0][1]]).middle_world
            )
            for t in multi
        ]
        assert np.median(err) < 6e-3 and max(err) < 0.04
        rad = [
            t.radius / (0.5 * rv.fruit(truth[t.members[0][0]][t.members[0][1]]).diameter_m)
            for t in multi
        ]
        assert 0.8 < np.median(rad) < 1.15


def test_sfm_points_seen_in_common(scenes):
    rv, views, truth = scenes[1]
    pts, obs = _sfm_points(rv)
    tracks = associate(views, points=pts, point_obs=obs)
    pure, once, _ = _score(tracks, truth)
    assert pure and once >= 0.95
    multi = [t for t in tracks if t.multi_view]
    assert np.mean([t.shared_points > 0 for t in multi]) > 0.8
    # The same fruits as without the points.
    plain = associate(views)
    assert sorted(t.members for t in plain) == sorted(t.members for t in tracks)


def test_a_fruit_split_by_a_leaf_is_one_fruit(scenes):
    rv, views, _ = scenes[1]
    base = associate(views)
    # The largest instance of view 4, cut in two by a 3-px band through its middle.
    vi = 4
    k = int(np.argmax([inst.area for inst in views[vi].instances]))
    m = views[vi].instances[k].mask
    u = np.nonzero(m)[1]
    cut = np.median(u).astype(int)
    left, right = m.copy(), m.copy()
    left[:, cut - 1 :] = False
    right[:, : cut + 2] = False
    insts = list(views[vi].instances)
    insts[k] = Instance.from_mask(left, 1.0)
    insts.append(Instance.from_mask(right, 1.0))
    split_views = list(views)
    split_views[vi] = View(views[vi].name, views[vi].cam_from_world, rv.intrinsics, tuple(insts))
    tracks = associate(split_views)
    assert sum(t.multi_view for t in tracks) == sum(t.multi_view for t in base)
    assert sum(not t.multi_view for t in tracks) == sum(not t.multi_view for t in base)
    host = next(t for t in tracks if (vi, k) in t.members or (vi, k) in t.fragments)
    pieces = {(vi, k), (vi, len(insts) - 1)}
    assert pieces <= set(host.members) | set(host.fragments)
    obs = outline_observations(host, split_views, tracks)
    assert obs[host.views.index(vi)].mask.sum() == left.sum() + right.sum()


def test_outline_windows_give_the_full_frame_outlines(scenes):
    _, views, _ = scenes[1]
    crops = [
        View(
            v.name,
            v.cam_from_world,
            v.intrinsics,
            tuple(CropInstance.from_mask(i.mask, 1.0) for i in v.instances),
        )
        for v in views
    ]
    tracks = associate(crops)
    at_border, n = 0, 0
    for t in (t for t in tracks if t.multi_view):
        full_obs = []
        for o, (_, own, occ) in zip(
            outline_observations(t, crops, tracks), outline_parts(t, crops, tracks), strict=True
        ):
            full = np.logical_or.reduce([i.mask for i in own])
            f_occ = np.logical_or.reduce([i.mask for i in occ] + [np.zeros_like(full)])
            y0, x0 = o.origin
            h, w = o.mask.shape
            at_border += y0 == 0 or x0 == 0 or y0 + h == full.shape[0] or x0 + w == full.shape[1]
            got = mask_outline(o.mask, o.occluder) + np.array([x0, y0])
            np.testing.assert_array_equal(got, mask_outline(full, f_occ))
            full_obs.append(OutlineObservation(o.cam_from_world, o.intrinsics, full, None, f_occ))
            n += 1
        if t.n_views >= 4 and n < 40:
            a = fit_outline_sphere(outline_observations(t, crops, tracks))
            assert a.diameter == fit_outline_sphere(full_obs).diameter
    assert n >= 40 and at_border >= 1


def test_a_fruit_seen_once_is_reported_apart(scenes):
    rv, views, _ = scenes[1]
    # A fruit-sized disc in view 0 where no other view sees anything.
    yy, xx = np.mgrid[: rv.intrinsics.height, : rv.intrinsics.width]
    disc = (xx - 20) ** 2 + (yy - 250) ** 2 <= 9**2
    extra = list(views)
    extra[0] = View(
        views[0].name,
        views[0].cam_from_world,
        rv.intrinsics,
        (*views[0].instances, Instance.from_mask(disc & (rv.ids[0] == 0), 1.0)),
    )
    tracks = associate(extra)
    single = [t for t in tracks if (0, len(extra[0].instances) - 1) in t.members]
    assert len(single) == 1 and not single[0].multi_view and single[0].n_views == 1
    t = single[0]
    assert t.radius == pytest.approx(0.0375)
    depth = (extra[0].cam_from_world[:, :3] @ t.center + extra[0].cam_from_world[:, 3])[2]
    assert 1.0 < depth < 5.0


@pytest.mark.slow
def test_outline_spheres_of_the_tracks(scenes):
    errs = []
    for rv, views, truth in scenes.values():
        tracks = associate(views)
        for t in tracks:
            fid = truth[t.members[0][0]][t.members[0][1]]
            if t.n_views < 5 or rv.visible_fraction(fid) < 0.5:
                continue
            obs = outline_observations(t, views, tracks)
            assert any(o.occluder.any() for o in obs) or len(obs) >= 5
            s = fit_outline_sphere(obs)
            errs.append(s.diameter - rv.fruit(fid).diameter_m)
    assert len(errs) >= 20
    # Measured 0.8 mm RMSE with the tracks' own occluders (0.76 with the true depth order).
    assert np.sqrt(np.mean(np.square(errs))) < 1.2e-3


def test_wrong_pose_convention_joins_little(scenes):
    rv, views, truth = scenes[1]
    wrong = [
        View(v.name, rv.world_from_cam[i][:3], v.intrinsics, v.instances)
        for i, v in enumerate(views)
    ]
    tracks = associate(wrong)
    _, once, _ = _score(tracks, truth)
    assert once < 0.5


def test_clear_errors(scenes):
    rv, views, _ = scenes[1]
    with pytest.raises(InputError, match="at least 2"):
        associate(views[:1])
    with pytest.raises(InputError, match="one entry per view"):
        associate(views, point_obs=[[]])
    with pytest.raises(InputError, match="one index array per instance"):
        associate(views, point_obs=[[] for _ in views])
    pts, obs = _sfm_points(rv, per_fruit=5)
    with pytest.raises(InputError, match="outside"):
        associate(views, points=pts[:3], point_obs=obs)
    with pytest.raises(InputError, match="rotation"):
        View("x", 2 * views[0].cam_from_world, rv.intrinsics, ())
    with pytest.raises(InputError, match="mask"):
        View(
            "x",
            views[0].cam_from_world,
            rv.intrinsics,
            (Instance.from_mask(np.ones((5, 5), bool), 1.0),),
        )
    with pytest.raises(InputError, match="min_views"):
        AssociateConfig(min_views=1)
    with pytest.raises(InputError, match="View"):
        associate([views[0], "frame"])
    t = FruitTrack(members=((0, 1),), center=np.zeros(3), radius=0.03)
    assert not t.multi_view and t.views == (0,)
