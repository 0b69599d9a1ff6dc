"""A fruit's size and centre from its outlines (viewing cones), on rendered synthetic keyframes.

Truth: the render's visible masks (occlusion by leaves and fruit is real), the true poses, each
fruit's maximum cross-section diameter and its middle. Figures measured on scenes 1 and 2
(480x270, 10 views, fruits 65-90 mm about 16-25 px across): for fruits seen in 5+ views with
half or more of them visible the diameter RMSE is 0.76 mm (median |error| 0.34 mm), the median
centre error 0.4 mm; error / stated std RMS 0.76 over all fruits, all within 2 std.
"""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from scipy import ndimage

from pomona.errors import FitError, InputError
from pomona.video.outline import (
    OutlineConfig,
    OutlineObservation,
    OutlineSphere,
    fit_outline_sphere,
    mask_outline,
)
from video_synth import MIN_AREA, rendered

SEEDS = (1, 2)


def _observations(rv, fid, *, occluders=True, cfw=None, mask_fn=None):
    obs, vis = [], []
    full = [(rv.ids[i] == fid) for i in range(len(rv.ids))]
    for i, m in enumerate(full):
        if m.sum() < MIN_AREA:
            continue
        if mask_fn is not None:
            m = mask_fn(i, m)
        occ = rv.nearer_fruit_mask(i, fid) if occluders else None
        pose = rv.cam_from_world(i) if cfw is None else cfw(i)
        obs.append(OutlineObservation(pose, rv.intrinsics, mask=m, occluder=occ))
        vis.append(i)
    return obs


def _fit_all(seeds=SEEDS, **kw):
    """(fruit, fit, n views) of every fruit seen in two views or more."""
    out = []
    for seed in seeds:
        rv = rendered(seed)
        for f in rv.scene.fruits:
            obs = _observations(rv, f.id, **kw)
            if len(obs) < 2:
                continue
            with contextlib.suppress(FitError):
                out.append((f, fit_outline_sphere(obs), len(obs)))
    return out


@pytest.fixture(scope="module")
def fits():
    return _fit_all()


def _errors(fits):
    e = np.array([s.diameter - f.diameter_m for f, s, _ in fits])
    z = e / np.array([s.diameter_std for _, s, _ in fits])
    c = np.array([np.linalg.norm(s.center - f.middle_world) for f, s, _ in fits])
    return e, z, c


def test_mask_outline_cracks():
    m = np.zeros((20, 30), bool)
    m[5:10, 4:12] = True  # a 5x8 box: 2 * (5 + 8) cracks
    px = mask_outline(m)
    assert len(px) == 26
    assert px[:, 0].min() == 3.5 and px[:, 0].max() == 11.5
    assert px[:, 1].min() == 4.5 and px[:, 1].max() == 9.5
    m[:, :3] = True  # touching the image border: no cracks along it
    px = mask_outline(m)
    assert px[:, 0].min() >= 0 and px[:, 1].min() >= 0 and px[:, 1].max() <= 19
    occ = np.zeros_like(m)
    occ[5:10, 12] = True  # a nearer fruit right of the box: those 5 cracks go
    assert len(mask_outline(m, occ)) == len(mask_outline(m)) - 5


def _well_seen(fits):
    """Fruits seen in 5+ views with half or more of them visible on average."""
    vis = {
        id(f): rendered(seed).visible_fraction(f.id)
        for seed in SEEDS
        for f in rendered(seed).scene.fruits
    }
    return [(f, s, n) for f, s, n in fits if n >= 5 and vis[id(f)] >= 0.5]


def test_accuracy_of_well_seen_fruits(fits):
    well = _well_seen(fits)
    assert len(well) >= 20
    e, _, c = _errors(well)
    rmse = np.sqrt(np.mean(e**2))
    # Measured 0.76 mm (median |error| 0.34 mm); a sphere (B ~8 mm small) or a wrong pose
    # convention cannot get here.
    assert rmse < 1.1e-3, rmse
    assert np.median(np.abs(e)) < 0.6e-3
    assert abs(np.mean(e)) < 0.5e-3
    assert np.median(c) < 0.8e-3, np.median(c)
    for _, s, _ in well:
        assert s.model == "spheroid" and s.n_views >= 2 and s.n_boundary_px > 50
        assert 0.2 < s.rms_px < 1.0


def test_stated_uncertainty_holds(fits):
    _, z, _ = _errors(fits)
    assert len(fits) >= 25
    zrms = np.sqrt(np.mean(z**2))
    within = np.mean(np.abs(z) < 2)
    # Measured 0.76 and 1.00 here; 0.73-0.87 and 0.99 over 12 other scenes.
    assert 0.6 < zrms < 1.3, zrms
    assert within > 0.9, within
    zc = np.concatenate([(s.center - f.middle_world) / s.center_std for f, s, _ in fits])
    assert 0.3 < np.sqrt(np.mean(zc**2)) < 1.3
    assert np.mean(np.abs(zc) < 2) > 0.9


def test_spheroid_beats_the_sphere_on_flattened_fruit(fits):
    flat = [(f, s) for f, s, n in fits if f.shape.name == "B" and n >= 5 and s.coverage > 0.6]
    assert len(flat) >= 3
    rv = {seed: rendered(seed) for seed in SEEDS}
    sphere_err, spheroid_err = [], []
    for f, s in flat:
        seed = next(k for k, r in rv.items() if any(g is f for g in r.scene.fruits))
        obs = _observations(rv[seed], f.id)
        sp = fit_outline_sphere(obs, OutlineConfig(model="sphere"))
        # The outline sphere of a flattened apple falls short of its equator.
        assert 2 * sp.sphere_radius < f.diameter_m - 4e-3
        assert sp.aspect == 1.0 and sp.axis is None
        sphere_err.append(abs(sp.diameter - f.diameter_m))
        spheroid_err.append(abs(s.diameter - f.diameter_m))
        assert s.aspect < 0.85  # B is 0.78 high for its width
    assert np.mean(spheroid_err) < 0.5 * np.mean(sphere_err)


def test_half_hidden_fruit_keeps_its_size():
    rv = rendered(1)
    f = max(
        rv.scene.fruits,
        key=lambda g: min((ids == g.id).sum() for ids in rv.ids),
    )

    def left_half_hidden(i, m):
        u = np.nonzero(m)[1]
        cut = m.copy()
        cut[:, : int(np.median(u))] = False  # a leaf over the fruit's left half
        return cut

    whole = fit_outline_sphere(_observations(rv, f.id))
    half = fit_outline_sphere(_observations(rv, f.id, mask_fn=left_half_hidden))
    # Measured: whole within 0.5 mm, half within about 1 mm.
    assert abs(whole.diameter - f.diameter_m) < 1.0e-3
    assert abs(half.diameter - f.diameter_m) < 2.0e-3, half.diameter - f.diameter_m
    assert np.linalg.norm(half.center - f.middle_world) < 3e-3
    assert half.coverage < whole.coverage - 0.2
    # Without the asymmetry (every crack taken as limb) the cut edge shrinks the fruit.
    naive = fit_outline_sphere(
        _observations(rv, f.id, mask_fn=left_half_hidden),
        OutlineConfig(limb_k=1e6, start_scale_px=5.0, refit_misfit=None),
    )
    assert naive.diameter < f.diameter_m - 5e-3


def test_perturbed_poses_make_it_worse(fits):
    rv = rendered(1)
    rng = np.random.default_rng(3)
    kicks = [rng.normal(0, 0.01, 3) for _ in rv.ids]  # 1 cm per camera

    def kicked(i):
        c = rv.cam_from_world(i).copy()
        c[:, 3] += kicks[i]
        return c

    base = [(f, s) for f, s, n in fits if n >= 5 and any(g is f for g in rv.scene.fruits)][:6]
    worse = []
    for f, s in base:
        try:
            p = fit_outline_sphere(_observations(rv, f.id, cfw=kicked))
        except FitError:
            worse.append(np.inf)
            continue
        worse.append(np.linalg.norm(p.center - f.middle_world))
        assert p.rms_px > 0.9 * s.rms_px
    good = [np.linalg.norm(s.center - f.middle_world) for f, s in base]
    assert np.median(worse) > 2 * np.median(good)
    # world_from_cam given for cam_from_world (the wrong convention): nothing fits.
    f = base[0][0]
    wrong = lambda i: rv.world_from_cam[i][:3]  # noqa: E731
    try:
        s = fit_outline_sphere(_observations(rv, f.id, cfw=wrong))
    except FitError:
        return
    assert abs(s.diameter - f.diameter_m) > 5e-3 or s.rms_px > 2.0


def test_noisy_masks_still_hold():
    rng = np.random.default_rng(11)

    def noisy(i, m):
        k = rng.integers(3)
        return (
            m if k == 0 else (ndimage.binary_dilation(m) if k == 1 else ndimage.binary_erosion(m))
        )

    out = _fit_all(seeds=(1,), mask_fn=noisy)
    _, z, _ = _errors(out)
    well = _well_seen(out)
    ew = _errors(well)[0]
    # A 20-px fruit's outline one pixel in or out moves its size by ~8 mm in that view; over ten
    # views that averages to a few mm. Measured (noise seeds 11-14): RMSE 3.4-4.6 mm on the
    # well-seen ones, error / std RMS 0.95-1.4, 87-93 % within 2 std.
    assert np.sqrt(np.mean(ew**2)) < 5.5e-3
    assert np.sqrt(np.mean(z**2)) < 1.5
    assert np.mean(np.abs(z) < 2) > 0.85


def test_dense_points_join_the_fit():
    rv = rendered(1)
    f = next(g for g in rv.scene.fruits if g.shape.name != "C")
    rng = np.random.default_rng(5)
    p = f.shape.sample_surface(400, rng)
    pts = f.center_world + p @ f.world_from_fruit.T + rng.normal(0, 0.5e-3, (400, 3))
    obs = _observations(rv, f.id)
    with_pts = fit_outline_sphere(obs, points=pts, point_sigma=0.5e-3)
    alone = fit_outline_sphere(obs)
    assert with_pts.n_points == 400 and alone.n_points == 0
    assert abs(with_pts.diameter - f.diameter_m) < 1.5e-3
    assert np.linalg.norm(with_pts.center - f.middle_world) < 1.5e-3
    with pytest.raises(InputError, match="point_sigma"):
        fit_outline_sphere(obs, points=pts)


def test_clear_errors():
    rv = rendered(1)
    f = rv.scene.fruits[0]
    obs = _observations(rv, f.id)
    with pytest.raises(InputError, match="at least 2"):
        fit_outline_sphere(obs[:1])
    empty = OutlineObservation(
        obs[1].cam_from_world, rv.intrinsics, mask=np.zeros_like(obs[1].mask)
    )
    with pytest.raises(InputError, match="empty"):
        fit_outline_sphere([obs[0], empty])
    with pytest.raises(InputError, match="bool"):
        fit_outline_sphere([obs[0], (obs[1].cam_from_world, rv.intrinsics, obs[1].mask[:10])])
    with pytest.raises(InputError, match="rotation"):
        fit_outline_sphere([obs[0], (obs[1].cam_from_world * 2, rv.intrinsics, obs[1].mask)])
    past = OutlineObservation(
        obs[1].cam_from_world, rv.intrinsics, mask=obs[1].mask[:20, :20], origin=(260, 0)
    )
    with pytest.raises(InputError, match="window"):
        fit_outline_sphere([obs[0], past])
    # The same view twice: the rays to the fruit are parallel.
    with pytest.raises(FitError, match="parallel"):
        fit_outline_sphere([obs[0], obs[0]])
    tiny = np.zeros_like(obs[0].mask)
    tiny[100, 100] = True
    with pytest.raises(FitError, match="outline pixels"):
        fit_outline_sphere([obs[0], OutlineObservation(obs[1].cam_from_world, rv.intrinsics, tiny)])
    with pytest.raises(InputError, match="model"):
        OutlineConfig(model="cube")
    with pytest.raises(InputError, match="diameter_range_m"):
        OutlineConfig(diameter_range_m=(0.1, 0.05))


def test_boundary_pixels_and_tuples_work_like_masks():
    rv = rendered(1)
    f = rv.scene.fruits[1]
    obs = _observations(rv, f.id, occluders=False)
    from_masks = fit_outline_sphere(obs)
    as_px = [(o.cam_from_world, o.intrinsics, mask_outline(o.mask)) for o in obs]
    from_px = fit_outline_sphere(as_px)
    assert isinstance(from_px, OutlineSphere)
    assert abs(from_px.diameter - from_masks.diameter) < 0.3e-3
    assert np.linalg.norm(from_px.center - from_masks.center) < 0.3e-3


def _outline_data(obs):
    """The stacked outline rays of observations (as the fit builds them), for the models."""
    from pomona.video.cones import OutlineData

    rays, eyes, scale, view_of, view_eyes, view_rot = [], [], [], [], [], []
    for i, o in enumerate(obs):
        R, t = o.cam_from_world[:, :3], o.cam_from_world[:, 3]
        px = mask_outline(o.mask, o.occluder)
        k = o.intrinsics
        d = np.stack([(px[:, 0] - k.cx) / k.fx, (px[:, 1] - k.cy) / k.fy, np.ones(len(px))], 1)
        n = np.linalg.norm(d, axis=1)
        rays.append((d / n[:, None]) @ R)
        scale.append(0.5 * (k.fx + k.fy) * n)
        eyes.append(np.broadcast_to(-R.T @ t, (len(px), 3)))
        view_of.append(np.full(len(px), i))
        view_eyes.append(-R.T @ t)
        view_rot.append(R)
    cat = np.concatenate
    return OutlineData(
        cat(rays), cat(eyes), cat(scale), cat(view_of), np.array(view_eyes), np.array(view_rot),
        None, None,
    )  # fmt: skip


def test_spheroid_jacobian_is_the_derivative():
    from pomona.video.cones import SpheroidModel

    rv = rendered(1)
    f = rv.scene.fruits[2]
    data = _outline_data(_observations(rv, f.id))
    rng = np.random.default_rng(4)
    model = SpheroidModel(
        (0.03, 0.14), 1.0, 0.0, (-0.07, 0.1), rng.normal(size=3), np.array([0, 0, 1.0]), 35.0
    )
    c = f.middle_world + rng.normal(0, 3e-3, 3)
    x = np.r_[c, np.log(0.5 * f.diameter_m) + 0.05, 0.1, 0.2, -0.1]
    e, J = model.outline(x, data)
    assert np.array_equal(e, model.outline(x, data, jac=False)[0])
    # Steps where central differences are exact to about 1e-6 of a column's scale (rounding
    # grows below them on the pixels whose ray passes near the fruit's axis).
    for j, h in enumerate((1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4, 1e-4)):
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        fd = (model.outline(xp, data, jac=False)[0] - model.outline(xm, data, jac=False)[0]) / (
            2 * h
        )
        assert np.abs(J[:, j] - fd).max() < 2e-5 * np.abs(fd).max(), j
    model.numeric_jacobian = True
    Jn = model.outline(x, data)[1]
    assert np.abs(Jn - J).max() < 1e-3 * np.abs(J).max()


def test_analytic_jacobian_fits_as_differences_do():
    rv = rendered(1)
    n = 0
    for f in rv.scene.fruits[:8]:
        obs = _observations(rv, f.id)
        if len(obs) < 3:
            continue
        try:
            a = fit_outline_sphere(obs)
        except FitError:
            continue
        b = fit_outline_sphere(obs, OutlineConfig(numeric_jacobian=True))
        # The same optimum within the solver's stopping tolerance (measured: up to 0.05 mm).
        assert abs(a.diameter - b.diameter) < 1e-4
        assert np.linalg.norm(a.center - b.center) < 1e-4
        assert abs(a.diameter_std - b.diameter_std) < 0.1 * b.diameter_std + 1e-5
        n += 1
    assert n >= 4


def test_bleed_cut_sets_a_merged_neighbour_aside():
    rv = rendered(1)
    well = [f for f in rv.scene.fruits if sum((ids == f.id).sum() >= 150 for ids in rv.ids) >= 6][
        :4
    ]

    def merged(i, m):
        # Every other view: a touching fruit's disc (as large as this one) merged into the mask.
        if i % 2:
            return m
        v, u = np.nonzero(m)
        r = np.sqrt(m.sum() / np.pi)
        yy, xx = np.mgrid[: m.shape[0], : m.shape[1]]
        return m | ((xx - u.mean() - 1.6 * r) ** 2 + (yy - v.mean()) ** 2 <= r * r)

    huber, cut = [], []
    for f in well:
        obs = _observations(rv, f.id, mask_fn=merged)
        huber.append(abs(fit_outline_sphere(obs).diameter - f.diameter_m))
        cut.append(
            abs(fit_outline_sphere(obs, OutlineConfig(bleed_px=3.0)).diameter - f.diameter_m)
        )
    # Measured: |error| 0.1-2.5 mm with the cut, 1.5-39 mm (mean 12 mm) with the Huber tail.
    assert max(cut) < 3.5e-3, cut
    assert np.mean(huber) > 3 * np.mean(cut), (huber, cut)
    with pytest.raises(InputError, match="bleed_px"):
        OutlineConfig(bleed_px=1.0)


def test_fit_on_spread_views_then_all_agrees(fits):
    # Fruits seen in 7+ views fitted on 4 spread views first, then finished on all: the same
    # sizes as fitting all views throughout (measured within 0.05 mm but for a mode change).
    rv = {seed: rendered(seed) for seed in SEEDS}
    cfg = OutlineConfig(fit_views=4)
    diffs, errs, z = [], [], []
    for f, s, n in fits:
        if n < 7:
            continue
        seed = next(k for k, r in rv.items() if any(g is f for g in r.scene.fruits))
        sub = fit_outline_sphere(_observations(rv[seed], f.id), cfg)
        assert sub.n_views == s.n_views or abs(sub.n_views - s.n_views) <= 1
        diffs.append(sub.diameter - s.diameter)
        errs.append(sub.diameter - f.diameter_m)
        z.append(errs[-1] / sub.diameter_std)
    assert len(diffs) >= 10
    assert np.median(np.abs(diffs)) < 0.1e-3, diffs
    assert np.sqrt(np.mean(np.square(errs))) < 1.2e-3
    assert 0.5 < np.sqrt(np.mean(np.square(z))) < 1.3
    with pytest.raises(InputError, match="fit_views"):
        OutlineConfig(fit_views=2)


def test_a_fit_that_took_a_leafs_edge_for_limb_is_fitted_again():
    """A fruit 60 % hidden in every view behind the same diagonal edge: the fit that takes the
    edge for limb settles on a body half the size at a limb misfit over 1 px; the refit with a
    stricter limb test (``refit_limb_k``) finds the fruit (measured: -48.2 mm at 1.06 px
    against +0.9 mm at 0.29 px)."""
    rv = rendered(1)
    f = next(g for g in rv.scene.fruits if g.id == 12)

    def diagonal(i, m):
        ys, xs = np.nonzero(m)
        yy, xx = np.mgrid[: m.shape[0], : m.shape[1]]
        s = (yy - ys.mean()) + (xx - xs.mean())
        return m & (s >= np.quantile(s[m], 0.6))

    obs = _observations(rv, f.id, mask_fn=diagonal)
    once = fit_outline_sphere(obs, OutlineConfig(refit_misfit=None))
    again = fit_outline_sphere(obs)
    assert once.misfit_px > 0.9 and once.diameter < f.diameter_m - 0.02
    assert abs(again.diameter - f.diameter_m) < 3e-3 and again.misfit_px < 0.5
    with pytest.raises(InputError, match="refit"):
        OutlineConfig(refit_limb_k=0.0)
