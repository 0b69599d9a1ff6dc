"""The compiled helpers of pomona._jit."""

import numpy as np
import pytest

from pomona._jit import lateral_extent, median, percentiles, solve_small


@pytest.mark.parametrize("k", [3, 4, 5])
def test_solve_small_matches_numpy(k):
    rng = np.random.default_rng(k)
    for _ in range(20):
        a = rng.normal(size=(k, k))
        b = rng.normal(size=k)
        x, ok = solve_small(a, b)
        assert ok
        np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-10, atol=1e-12)
    a0, b0 = a.copy(), b.copy()
    solve_small(a, b)
    np.testing.assert_array_equal(a, a0)  # inputs left as they are
    np.testing.assert_array_equal(b, b0)


def test_solve_small_needs_pivoting():
    a = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 2.0]])
    x, ok = solve_small(a, np.array([1.0, 2.0, 4.0]))
    assert ok
    np.testing.assert_allclose(x, [2.0, 1.0, 2.0])


@pytest.mark.parametrize(
    "a",
    [
        np.zeros((3, 3)),
        np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]]),  # rank 2
        np.full((3, 3), np.nan),
    ],
)
def test_solve_small_reports_singular(a):
    _, ok = solve_small(a, np.ones(3))
    assert not ok


@pytest.mark.parametrize("n", [1, 2, 3, 10, 11, 256, 257])
def test_median_and_percentiles_are_numpys(n):
    rng = np.random.default_rng(n)
    q = np.array([0.0, 5.0, 37.3, 50.0, 90.0, 100.0])
    for x in (
        rng.normal(size=n) * 0.01,
        np.round(rng.normal(size=n), 1),  # ties
        rng.normal(size=(n, 3))[:, 2],  # a strided view
    ):
        assert median(x) == np.median(x)
        assert np.array_equal(percentiles(x, q), np.percentile(x, q))


def test_lateral_extent():
    rng = np.random.default_rng(3)
    p = rng.normal(size=(50, 3)) * [0.02, 0.05, 1.0]
    assert lateral_extent(p) == max(np.ptp(p[:, 0]), np.ptp(p[:, 1]))
    assert lateral_extent(p[:1]) == 0.0
