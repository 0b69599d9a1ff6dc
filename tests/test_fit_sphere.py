"""Tests of pomona.fit: LSQ and RANSAC sphere fitting."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pomona.errors import FitError, InputError, PomonaError
from pomona.fit import APPLE3D, RansacParams, SphereFit, fit_sphere_lsq, fit_sphere_ransac


def sphere_cloud(n, r, c, noise, cap=1.0, outlier_fraction=0.0, rng=0):
    """n points on a cap (area fraction ``cap``, facing +z) with noise, plus uniform outliers."""
    rng = np.random.default_rng(rng)
    ni = round(n * (1 - outlier_fraction))
    z = rng.uniform(1 - 2 * cap, 1, ni)
    phi = rng.uniform(0, 2 * np.pi, ni)
    s = np.sqrt(1 - z**2)
    d = np.stack([s * np.cos(phi), s * np.sin(phi), z], 1)
    pts = np.asarray(c) + d * r + rng.normal(0, noise, (ni, 3))
    out = np.asarray(c) + rng.uniform(-2.5 * r, 2.5 * r, (n - ni, 3))
    return np.vstack([pts, out])


C0 = np.array([0.05, -0.02, 0.7])


def test_lsq_smoke_and_shapes():
    p = sphere_cloud(500, 0.04, C0, 0.0005)
    f = fit_sphere_lsq(p)
    assert isinstance(f, SphereFit)
    assert f.center.shape == (3,) and f.center_std.shape == (3,)
    assert f.inliers.shape == (500,) and f.inliers.dtype == bool and f.inliers.all()
    assert f.n_points == 500 and f.n_inliers == 500 and f.method == "lsq"
    assert f.diameter == pytest.approx(2 * f.radius)


def test_lsq_accuracy_and_std_calibrated():
    p = sphere_cloud(2000, 0.04, C0, 0.001, cap=0.5, rng=1)
    f = fit_sphere_lsq(p)
    assert abs(f.radius - 0.04) < 1e-4
    assert np.linalg.norm(f.center - C0) < 2e-4
    assert f.rmse == pytest.approx(0.001, rel=0.1)
    # standard errors are the right size: error within 4 sigma, sigma not absurdly large
    assert abs(f.radius - 0.04) < 4 * f.radius_std + 1e-6 and f.radius_std < 1e-4


def test_lsq_exact_on_noise_free_small_cap():
    p = sphere_cloud(200, 0.03, C0, 0.0, cap=0.1, rng=2)
    f = fit_sphere_lsq(p)
    assert abs(f.radius - 0.03) < 1e-9 and np.linalg.norm(f.center - C0) < 1e-9


def test_lsq_weights_ignore_zero_weight_points():
    p = sphere_cloud(400, 0.04, C0, 0.0003, outlier_fraction=0.25, rng=3)
    w = np.zeros(400)
    w[:300] = 1.0
    f = fit_sphere_lsq(p, weights=w)
    assert abs(f.radius - 0.04) < 2e-4 and f.n_inliers == 300
    with pytest.raises(InputError, match="weights"):
        fit_sphere_lsq(p, weights=np.ones(3))
    with pytest.raises(InputError, match="non-negative"):
        fit_sphere_lsq(p, weights=-np.ones(400))


@pytest.mark.parametrize("fn", [fit_sphere_lsq, fit_sphere_ransac])
def test_bad_input_errors(fn):
    with pytest.raises(InputError, match="at least 4"):
        fn(np.zeros((3, 3)))
    with pytest.raises(InputError, match="NaN"):
        fn(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, np.nan]], float))
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        fn(np.zeros((10, 2)))
    rng = np.random.default_rng(0)
    plane = np.column_stack([rng.random((50, 2)), np.zeros(50)])
    with pytest.raises(InputError, match="coplanar"):
        fn(plane)
    line = np.outer(rng.random(20), [1.0, 2.0, 3.0])
    with pytest.raises(InputError, match="collinear"):
        fn(line)
    assert issubclass(InputError, PomonaError)


def test_ransac_smoke_and_shapes():
    p = sphere_cloud(1000, 0.04, C0, 0.0005, outlier_fraction=0.2)
    f = fit_sphere_ransac(p, rng=0)
    assert f.method == "ransac" and f.n_points == 1000
    assert f.inliers.shape == (1000,) and f.inliers.dtype == bool
    assert f.center_std.shape == (3,) and np.isfinite(f.radius_std)
    assert 750 <= f.n_inliers <= 850


def test_ransac_accuracy_where_lsq_fails():
    """1 mm noise, half sphere, 30 % outliers: RANSAC within 0.2 mm, LSQ off by centimetres."""
    p = sphere_cloud(5000, 0.04, C0, 0.001, cap=0.5, outlier_fraction=0.3, rng=4)
    f = fit_sphere_ransac(p, RansacParams(max_distance=0.003), rng=1)
    assert abs(f.radius - 0.04) < 2e-4
    assert np.linalg.norm(f.center - C0) < 5e-4
    assert abs(fit_sphere_lsq(p).radius - 0.04) > 0.01
    truth_inl = np.zeros(5000, bool)
    truth_inl[:3500] = True
    assert np.count_nonzero(f.inliers & truth_inl) > 0.97 * 3500
    assert np.count_nonzero(f.inliers & ~truth_inl) < 60


def test_ransac_apple3d_preset_with_downsampling():
    p = sphere_cloud(4000, 0.035, C0, 0.0008, cap=0.75, outlier_fraction=0.2, rng=5)
    f = fit_sphere_ransac(p, APPLE3D, rng=2)
    assert abs(f.radius - 0.035) < 2e-4
    assert f.inliers.shape == (4000,)


def test_ransac_reproducible_with_seed():
    p = sphere_cloud(800, 0.04, C0, 0.001, outlier_fraction=0.3, rng=6)
    a, b = fit_sphere_ransac(p, rng=3), fit_sphere_ransac(p, rng=3)
    assert a.radius == b.radius and np.array_equal(a.inliers, b.inliers)


def test_ransac_min_support_and_radius_bounds_errors():
    p = sphere_cloud(600, 0.04, C0, 0.0005, outlier_fraction=0.5, rng=7)
    with pytest.raises(FitError, match="min support"):
        fit_sphere_ransac(p, RansacParams(min_support_fraction=0.8), rng=0)
    with pytest.raises(FitError):
        fit_sphere_ransac(
            p, RansacParams(radius_bounds=(0.2, 0.3), min_support_fraction=0.3), rng=0
        )
    rng = np.random.default_rng(0)
    with pytest.raises(FitError):
        fit_sphere_ransac(rng.uniform(0, 1, (400, 3)), RansacParams(min_support=200), rng=0)


def test_params_validation():
    for kw in (
        {"max_distance": 0},
        {"max_distance": float("nan")},
        {"sampling_resolution": -1.0},
        {"min_support": 2},
        {"min_support_fraction": 1.5},
        {"radius_bounds": (0.1, 0.05)},
        {"confidence": 1.0},
        {"max_iterations": 0},
    ):
        with pytest.raises(InputError):
            RansacParams(**kw)
    assert RansacParams(min_support=10, min_support_fraction=0.5).support_needed(100) == 50
    assert APPLE3D.support_needed(300) == 100


@settings(max_examples=25, deadline=None)
@given(
    r=st.floats(0.02, 0.08),
    cx=st.floats(-0.5, 0.5),
    cz=st.floats(0.3, 2.0),
    noise=st.floats(0.0, 0.001),
    outliers=st.floats(0.0, 0.4),
    cap=st.floats(0.4, 1.0),
    seed=st.integers(0, 10_000),
)
def test_ransac_property_random_spheres(r, cx, cz, noise, outliers, cap, seed):
    c = np.array([cx, 0.1, cz])
    p = sphere_cloud(1500, r, c, noise, cap=cap, outlier_fraction=outliers, rng=seed)
    f = fit_sphere_ransac(p, RansacParams(max_distance=max(3 * noise, 0.0005)), rng=seed)
    assert abs(f.radius - r) < 5e-4 + 0.01 * r
    assert np.linalg.norm(f.center - c) < 1e-3 + 0.01 * r
    assert f.n_inliers >= 0.9 * (1 - outliers) * 1500 * 0.95


@settings(max_examples=25, deadline=None)
@given(
    r=st.floats(0.01, 0.2),
    noise=st.floats(0.0, 0.0005),
    cap=st.floats(0.3, 1.0),
    seed=st.integers(0, 10_000),
)
def test_lsq_property_random_spheres(r, noise, cap, seed):
    p = sphere_cloud(600, r, C0, noise, cap=cap, rng=seed)
    f = fit_sphere_lsq(p)
    assert abs(f.radius - r) < 1e-4 + 10 * noise * 0.05 / cap
    assert f.rmse <= max(2 * noise, 1e-9)


def test_distances_are_numpys_norm_bit_for_bit():
    # The fits use pomona.fit.sphere.distances in place of np.linalg.norm(p - c, axis=1)
    # wherever a result must not move: the same numbers, without the (N, 3) temporary.
    from pomona.fit.sphere import distances

    rng = np.random.default_rng(0)
    for n in (1, 5, 100, 1234):
        p, c = rng.normal(size=(n, 3)), rng.normal(size=3)
        assert np.array_equal(distances(p, c), np.linalg.norm(p - c, axis=1))
