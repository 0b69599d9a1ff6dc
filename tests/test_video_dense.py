"""Masked dense matching (SGBM on rectified keyframe pairs), fusion and the paper's sphere baseline.

Fast tests use a textured plane seen by pinhole cameras (exact images by ray casting, any pose);
the slow ones a rendered tree (:mod:`pomona.synth`) at 640x360 with true poses and masks.
"""

import dataclasses

import cv2
import numpy as np
import pytest

from pomona.camera import CameraIntrinsics
from pomona.errors import InputError
from pomona.synth.render import render
from pomona.synth.scene import SceneConfig, make_scene
from pomona.synth.views import arc_poses, phone_intrinsics
from pomona.video.dense import (
    DenseConfig,
    DenseView,
    FruitCloud,
    PairPoints,
    dense_fruit_cloud,
    depth_range_from_points,
    fuse_points,
    masked_pair_points,
    patchmatch_available,
    select_pairs,
)
from pomona.video.paper_spheres import (
    PaperRansacConfig,
    paper_lsq_spheres,
    paper_ransac_spheres,
    points_per_fruit,
)

# --- a textured plane -------------------------------------------------------------------------
PLANE_Z = 1.0  # world plane z = 1 m, cameras near z = 0 looking along +z
CAM = CameraIntrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)
_CELL = 0.002  # texture cell, metres


def _texture(seed=0, n=800):
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((n, n)).astype(np.float32), (0, 0), 1.2)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    return np.repeat((40 + 180 * tex)[..., None], 3, axis=2).astype(np.float32)


TEX = _texture()


def _look(center, yaw_deg=0.0):
    a = np.radians(yaw_deg)
    r = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])  # cam->world
    cfw = np.zeros((3, 4))
    cfw[:, :3] = r.T
    cfw[:, 3] = -r.T @ np.asarray(center, float)
    return cfw


def _plane_view(name, center, yaw_deg=0.0, disk_r=0.12):
    """The plane from a camera at ``center``: image, true depth and a two-instance disk mask."""
    cfw = _look(center, yaw_deg)
    rays = CAM.pixel_rays() @ cfw[:, :3]  # world directions
    c = -cfw[:, :3].T @ cfw[:, 3]
    s = (PLANE_Z - c[2]) / rays[..., 2]
    hit = c + s[..., None] * rays
    n = TEX.shape[0]
    mx = (hit[..., 0] / _CELL + n / 2).astype(np.float32)
    my = (hit[..., 1] / _CELL + n / 2).astype(np.float32)
    img = cv2.remap(TEX, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    inside = np.hypot(hit[..., 0], hit[..., 1]) < disk_r
    ids = np.where(inside, np.where(hit[..., 0] < 0, 1, 2), 0).astype(np.int32)
    depth = s  # camera z of a z=1 ray
    view = DenseView(name, img.astype(np.uint8), cfw, CAM, inside, ids)
    return view, depth


PLANE_CFG = DenseConfig(depth_range_m=(0.8, 1.3), half_pixel_pass=True)


# Baselines of 0.103 m: disparities of 30.9 px at 1 m, whose fraction SGBM's sub-pixel step
# misses by up to a tenth of a pixel without the half-pixel pass (one pixel is 32 mm of depth).
@pytest.mark.parametrize(
    ("offset", "med_mm", "p90_mm"),
    [
        ((0.103, 0, 0), 1.3, 3.8),
        ((-0.103, 0, 0), 1.3, 3.8),
        ((0, 0.103, 0), 1.3, 3.8),
        ((0, -0.103, 0), 1.3, 3.8),
        ((0.073, 0.073, 0), 1.5, 4.0),
    ],
)
def test_pair_points_lie_on_the_plane_for_any_baseline_direction(offset, med_mm, p90_mm):
    va, depth = _plane_view("a", (0, 0, 0))
    vb, _ = _plane_view("b", offset)
    pp = masked_pair_points(va, vb, PLANE_CFG)
    u, v = pp.pixels.T
    err = pp.depth - depth[v, u]
    assert pp.coverage > 0.84  # the mask eroded by 2 pixels: 0.89 of a disk of 36 pixels
    assert np.median(np.abs(err)) < med_mm / 1000 and np.quantile(np.abs(err), 0.9) < p90_mm / 1000
    assert np.all(va.mask[v, u])
    np.testing.assert_allclose(pp.points[:, 2], PLANE_Z, atol=0.01)
    assert set(np.unique(pp.instance)) == {1, 2}
    assert np.all(pp.instance == va.instance_ids[v, u])
    # sigma_z = z^2 / (f B) sigma_d along the ray
    want = depth[v, u] ** 2 / (CAM.fx * 0.103) * PLANE_CFG.sigma_disparity_px
    np.testing.assert_allclose(np.median(pp.sigma / want), 1.0, rtol=0.05)


def test_half_pixel_pass_cancels_pixel_locking():
    va, depth = _plane_view("a", (0, 0, 0))
    worst = {}
    for half in (False, True):
        cfg = dataclasses.replace(PLANE_CFG, half_pixel_pass=half)
        bias = []
        for frac in (0.25, 0.375, 0.625, 0.75):
            pp = masked_pair_points(va, _plane_view("b", ((30 + frac) / CAM.fx, 0, 0))[0], cfg)
            err = pp.depth - depth[pp.pixels[:, 1], pp.pixels[:, 0]]
            bias.append(abs(np.median(err)) * (30 + frac) / pp.depth.mean())  # pixels
        worst[half] = max(bias)
    assert worst[False] > 0.06 and worst[True] < 0.5 * worst[False]


def test_rotated_pair_and_the_disparity_window():
    va, depth = _plane_view("a", (0, 0, 0), yaw_deg=3.0)
    vb, _ = _plane_view("b", (0.12, 0.01, 0.01), yaw_deg=-4.0)
    pp = masked_pair_points(va, vb, PLANE_CFG)
    u, v = pp.pixels.T
    assert pp.coverage > 0.84
    err = np.abs(pp.depth - depth[v, u])
    assert np.median(err) < 0.0016 and np.quantile(err, 0.9) < 0.004
    # A depth range that misses the plane finds (almost) nothing there.
    far = dataclasses.replace(PLANE_CFG, depth_range_m=(2.0, 3.0))
    assert masked_pair_points(va, vb, far).coverage < 0.1


@pytest.fixture(scope="module")
def plane_views():
    return [_plane_view(f"p{i}", (0.1 * i, 0.004 * i, 0))[0] for i in range(4)]


def test_fusion_keeps_agreeing_points_and_merges_them(plane_views):
    cfg = dataclasses.replace(
        PLANE_CFG, pair_angle_deg=(2.0, 25.0), target_angle_deg=11.0, voxel_size_m=0.006
    )
    pairs = select_pairs(plane_views, cfg)
    matched = [masked_pair_points(plane_views[a], plane_views[b], cfg) for a, b in pairs]
    # A pair whose points are 4 cm off (a wrong match everywhere) finds no support.
    bad = matched[0]
    wrong = dataclasses.replace(bad, name_a="p3", points=bad.points + np.array([0, 0, 0.04]))
    cloud = fuse_points([*matched, wrong], plane_views, cfg)
    assert isinstance(cloud, FruitCloud) and len(cloud) > 1500
    err = np.abs(cloud.points[:, 2] - PLANE_Z)
    raw = np.abs(np.concatenate([p.points for p in matched])[:, 2] - PLANE_Z)
    assert err.max() < 0.009  # none of the wrong pair's points
    assert np.median(err) < 0.0013 and np.median(err) < 0.9 * np.median(raw)
    assert cloud.n_views.min() >= cfg.min_views
    assert len(cloud) < 0.2 * len(raw)  # voxel-merged
    # Merged points are surer than one pair's.
    assert np.median(cloud.sigma) < np.median(np.concatenate([p.sigma for p in matched]))
    assert set(np.unique(cloud.labels[:, 1])) == {1, 2}
    assert cloud.view_names == tuple(v.name for v in plane_views)
    unmerged = fuse_points(matched, plane_views, dataclasses.replace(cfg, voxel_size_m=None))
    assert len(unmerged) > len(cloud)


def test_select_pairs_ranks_by_triangulation_angle(plane_views):
    cfg = dataclasses.replace(PLANE_CFG, pair_angle_deg=(2.0, 25.0), target_angle_deg=11.3)
    pairs = select_pairs(plane_views, cfg)
    assert len(pairs) == 2 * len(plane_views)
    # 11.3 deg at 1 m is a baseline of 0.2 m: two steps of 0.1 m.
    assert (0, 2) in pairs and (3, 1) in pairs
    none = dataclasses.replace(PLANE_CFG, pair_angle_deg=(30.0, 40.0))
    assert select_pairs(plane_views, none) == []
    with pytest.raises(InputError, match="no keyframe pair"):
        dense_fruit_cloud(plane_views, none)


# --- clear errors -----------------------------------------------------------------------------
def test_errors_no_baseline_forward_motion_and_shapes():
    va, _ = _plane_view("a", (0, 0, 0))
    same, _ = _plane_view("b", (0, 0, 0), yaw_deg=5.0)
    with pytest.raises(InputError, match="baseline"):
        masked_pair_points(va, same, PLANE_CFG)
    ahead, _ = _plane_view("c", (0, 0, 0.1))
    with pytest.raises(InputError, match="viewing direction"):
        masked_pair_points(va, ahead, PLANE_CFG)
    with pytest.raises(InputError, match="depth_range_m"):
        masked_pair_points(va, _plane_view("d", (0.1, 0, 0))[0], DenseConfig())
    with pytest.raises(InputError, match="mask"):
        DenseView("x", va.image, va.cam_from_world, CAM, va.mask[:-1])
    with pytest.raises(InputError, match="instance_ids"):
        DenseView("x", va.image, va.cam_from_world, CAM, va.mask, va.instance_ids[:, :-1])
    with pytest.raises(InputError, match="image"):
        DenseView("x", va.image[..., 0], va.cam_from_world, CAM, va.mask)
    with pytest.raises(InputError, match="320x240"):
        DenseView("x", va.image[:-2], va.cam_from_world, CAM, va.mask[:-2])
    with pytest.raises(InputError, match="rotation"):
        DenseView("x", va.image, va.cam_from_world * 2, CAM, va.mask)
    small_cam = CameraIntrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)
    small = DenseView(
        "s", cv2.resize(va.image, (160, 120)), _look((0.1, 0, 0)), small_cam,
        np.ones((120, 160), bool),
    )  # fmt: skip
    with pytest.raises(InputError, match="differ in size"):
        masked_pair_points(va, small, PLANE_CFG)
    with pytest.raises(InputError, match="unique"):
        select_pairs([va, va], PLANE_CFG)
    with pytest.raises(InputError, match="depth_range_m"):
        DenseConfig(depth_range_m=(1.0, 0.5))
    with pytest.raises(InputError, match="block_size"):
        DenseConfig(block_size=4)


def test_empty_masks_give_no_points_and_a_clear_error(plane_views):
    empty = [dataclasses.replace(v, mask=np.zeros_like(v.mask)) for v in plane_views]
    pp = masked_pair_points(empty[0], empty[1], PLANE_CFG)
    assert isinstance(pp, PairPoints) and len(pp.points) == 0 and pp.coverage == 0.0
    with pytest.raises(InputError, match="no fruit pixel"):
        dense_fruit_cloud(empty, dataclasses.replace(PLANE_CFG, pair_angle_deg=(2.0, 25.0)))
    with pytest.raises(InputError, match="unknown view"):
        fuse_points([pp], plane_views[2:], PLANE_CFG)


# --- the paper's measures on clouds with known truth -------------------------------------------
def _sphere_points(rng, center, radius, n, noise=0.0005, cap_deg=100):
    """``n`` points of the cap (half-angle ``cap_deg``) of a sphere facing -y."""
    d = rng.normal(size=(4 * n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[np.degrees(np.arccos(-d[:, 1])) < cap_deg][:n]
    return np.asarray(center) + d * (radius + rng.normal(0, noise, len(d)))[:, None]


def test_paper_ransac_finds_touching_and_separate_fruits():
    rng = np.random.default_rng(1)
    spheres = [((0, 0, 1.5), 0.040), ((0.078, 0, 1.5), 0.037), ((0.4, 0.1, 1.4), 0.035)]
    pts = [_sphere_points(rng, c, r, 1500) for c, r in spheres]
    clutter = rng.uniform((-0.2, -0.2, 1.2), (0.6, 0.2, 1.8), (150, 3))
    cloud = np.concatenate([*pts, clutter])
    found = paper_ransac_spheres(cloud, points_per_fruit=1500, rng=0)
    assert len(found) == 3
    for c, r in spheres:
        s = min(found, key=lambda s: np.linalg.norm(s.center - c))
        assert abs(s.radius - r) < 0.0006 and np.linalg.norm(s.center - c) < 0.001
    # Least support is points per fruit / 3: a fruit with fewer points is not reported.
    assert len(paper_ransac_spheres(cloud, points_per_fruit=3 * 1500 + 300, rng=0)) == 0
    # One search over the whole cloud (no local parts) still finds the touching pair's spheres.
    whole = PaperRansacConfig(component_link_m=None)
    assert len(paper_ransac_spheres(np.concatenate(pts[:2]), 1500, whole, rng=0)) == 2
    with pytest.raises(InputError, match="points_per_fruit"):
        paper_ransac_spheres(cloud, 0.0)


def test_paper_lsq_per_label():
    rng = np.random.default_rng(2)
    a = _sphere_points(rng, (0, 0, 1), 0.04, 800)
    b = _sphere_points(rng, (0.2, 0, 1), 0.03, 800)
    lab = np.r_[np.full(800, 7), np.full(800, 9)]
    lab[:5] = -1
    fits = paper_lsq_spheres(np.concatenate([a, b]), lab)
    assert sorted(fits) == [7, 9]
    assert abs(fits[7].radius - 0.04) < 3e-4 and abs(fits[9].radius - 0.03) < 3e-4
    assert paper_lsq_spheres(np.concatenate([a, b]), lab, min_points=900) == {}
    with pytest.raises(InputError, match="labels"):
        paper_lsq_spheres(a, lab)


def test_points_per_fruit_is_the_median_of_reprojected_counts(plane_views):
    va, vb = plane_views[0], plane_views[1]
    rng = np.random.default_rng(3)

    # Points on the plane: 30 on instance 1, 10 on instance 2 (as view A sees them), 5 off.
    def on(n, x_lo, x_hi):
        p = np.column_stack([rng.uniform(x_lo, x_hi, n), rng.uniform(-0.02, 0.02, n)])
        return np.column_stack([p, np.full(n, PLANE_Z)])

    pts = np.concatenate([on(30, -0.08, -0.03), on(10, 0.03, 0.08), on(5, 0.3, 0.35)])
    # View B is 10 cm to the side: the same points, the same instances.
    assert points_per_fruit(pts, [va, vb]) == 20.0  # median of (30, 10, 30, 10)
    stack = np.stack([va.instance_ids == 1, va.instance_ids == 2, va.instance_ids == 2])
    assert points_per_fruit(pts, [va], masks=[stack]) == 10.0  # overlapping masks count twice
    with pytest.raises(InputError, match="no instance map"):
        points_per_fruit(pts, [dataclasses.replace(va, instance_ids=None)])
    with pytest.raises(InputError, match="no fruit instance"):
        points_per_fruit(pts, [va], masks=[np.zeros_like(va.instance_ids)])
    with pytest.raises(InputError, match="2 views"):
        points_per_fruit(pts, [va, vb], masks=[va.instance_ids])


def test_depth_range_from_points(plane_views):
    rng = np.random.default_rng(4)
    pts = np.column_stack([rng.uniform(-0.1, 0.1, (500, 2)), rng.uniform(0.9, 1.1, 500)])
    near, far = depth_range_from_points(pts, plane_views, margin=0.0, quantiles=(0, 1))
    assert 0.89 < near < 0.92 and 1.08 < far < 1.11
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        depth_range_from_points(pts[:, :2], plane_views)


def test_patchmatch_availability_follows_pycolmap():
    import pycolmap

    assert patchmatch_available() is bool(pycolmap.has_cuda)


# --- a rendered tree --------------------------------------------------------------------------
def build_tree(seed=3, width=640, height=360):
    """A rendered tree seen from 7 keyframes on a 35 deg arc at 1.2 m, true poses and masks;
    its pairs, their points and the fused cloud."""
    scene = make_scene(SceneConfig(n_fruits=12, n_leaves=200), seed=seed)
    intr = phone_intrinsics(width, height)
    views, depths = [], []
    for i, pose in enumerate(arc_poses(scene, 7, radius_m=1.2, arc_deg=35, rng=seed + 1)):
        r = render(scene, intr, pose)
        cfw = np.linalg.inv(pose)[:3]
        views.append(DenseView(f"k{i}", r.color, cfw, intr, r.instance_ids > 0, r.instance_ids))
        depths.append(r.depth)
    z = np.concatenate([d[v.mask] for d, v in zip(depths, views, strict=True)])
    cfg = DenseConfig(depth_range_m=(0.9 * z.min(), 1.1 * z.max()))
    pairs = select_pairs(views, cfg)
    matched = [masked_pair_points(views[a], views[b], cfg) for a, b in pairs]
    cloud = fuse_points(matched, views, cfg)
    return scene, views, depths, cfg, pairs, matched, cloud


@pytest.fixture(scope="module")
def tree():
    return build_tree()


def _surface_distance(scene, points):
    """(N,) distance of each point to the nearest true fruit surface (radial), and its fruit."""
    best = np.full(len(points), np.inf)
    fid = np.zeros(len(points), int)
    for f in scene.fruits:
        q = f.to_fruit(points)
        d = np.abs(np.linalg.norm(q, axis=1) - f.shape.radius(q))
        closer = d < best
        best[closer], fid[closer] = d[closer], f.id
    return best, fid


@pytest.mark.slow
def test_tree_pairs_cover_the_masks_with_accurate_depth(tree):
    _scene, views, depths, cfg, pairs, matched, _ = tree
    assert len(pairs) == cfg.pairs_per_view * len(views)
    cov = np.array([p.coverage for p in matched])
    err = np.concatenate(
        [p.depth - depths[a][p.pixels[:, 1], p.pixels[:, 0]] for (a, _), p in zip(pairs, matched, strict=True)]
    )  # fmt: skip
    sig = np.concatenate([p.sigma for p in matched])
    # Measured on seeds 3, 5, 7: coverage 0.34-0.40, median 1.2-1.7 mm, p90 5.4-6.3 mm.
    assert cov.mean() > 0.29
    assert np.median(np.abs(err)) < 0.0019
    assert np.quantile(np.abs(err), 0.9) < 0.0075
    # The stated sigma holds for the bulk of the points (a robust spread of error / sigma).
    assert 0.7 < np.median(np.abs(err / sig)) / 0.6745 < 1.4


@pytest.mark.slow
def test_tree_fused_points_lie_on_their_fruits(tree):
    scene, _, _, cfg, _, matched, cloud = tree
    dist, fid = _surface_distance(scene, cloud.points)
    # Measured on seeds 3, 5, 7: median 1.2-1.7 mm, p90 3.8-4.8 mm, purity 0.99-1.
    assert len(cloud) > 8000
    assert np.median(dist) < 0.002 and np.quantile(dist, 0.9) < 0.0055
    assert np.mean(fid == cloud.labels[:, 1]) > 0.98  # purity of the instance labels
    assert cloud.n_views.min() >= cfg.min_views
    assert 0.7 < np.median(dist / cloud.sigma) / 0.6745 < 1.5
    # Fusion removes the pairs' outliers (p99 16-37 mm -> 7-8 mm).
    raw = np.concatenate([p.points for p in matched])
    assert np.quantile(dist, 0.99) < 0.6 * np.quantile(_surface_distance(scene, raw)[0], 0.99)


@pytest.mark.slow
def test_tree_paper_ransac_baseline(tree):
    scene, views, _, _, _, _, cloud = tree
    ppf = points_per_fruit(cloud, views)
    spheres = paper_ransac_spheres(cloud, ppf, rng=0)
    err = []
    for s in spheres:
        f = min(scene.fruits, key=lambda f: np.linalg.norm(f.middle_world - s.center))
        assert np.linalg.norm(f.middle_world - s.center) < 0.01
        err.append(s.diameter - f.diameter_m)
    # Measured on seeds 3, 5, 7: 4-5 spheres, diameter RMSE 5.9-9.5 mm, all too small (the
    # caps' outer parts lie inside the fruit; a sphere fitted to these shapes' true visible
    # surfaces is 2-3 mm too small already).
    assert len(spheres) >= 4
    assert float(np.sqrt(np.mean(np.square(err)))) < 0.0085
    assert np.mean(err) < 0


# --- a fruit's points against its outline surface ---------------------------------------------
def test_points_sharing_an_offset_know_the_surface_no_better_than_it():
    """400 points 5 mm inside their fruit, scattered by their stated 1 mm, and 50 of another
    fruit 60 mm off: the far ones are set aside, and the rest together weigh as one measurement
    of about 5 mm (their stated sigmas would say 0.05 mm)."""
    from pomona.video.dense import agreeing_points

    rng = np.random.default_rng(1)
    res = np.concatenate([-0.005 + 0.001 * rng.standard_normal(400), np.full(50, 0.06)])
    agree, sigma = agreeing_points(res, np.full(450, 0.001), 3.0)
    assert agree[:400].mean() > 0.99 and not agree[400:].any()
    together = 1.0 / np.sqrt(np.sum(1.0 / sigma**2))
    assert together == pytest.approx(0.005, rel=0.1)
    agree, sigma = agreeing_points(0.001 * rng.standard_normal(400), np.full(400, 0.001), 3.0)
    assert 1.0 / np.sqrt(np.sum(1.0 / sigma**2)) < 0.0002  # no shared offset: they average
