"""The frame's size distribution where too few fruits are measured under the bound
(``SizingConfig.population_fallback``, :func:`pomona.rgbd.population.well_measured`)."""

from dataclasses import replace

import numpy as np

from pomona.rgbd.estimate import FruitEstimate
from pomona.rgbd.population import shrink_to_population, well_measured
from pomona.rgbd.sizing_config import SizingConfig, field_sizing


def _est(d_mm, std_mm):
    return FruitEstimate(
        center=np.array([0.0, 0.0, 1.0]),
        diameter=d_mm / 1000,
        diameter_std=std_mm / 1000,
        center_std=np.full(3, 0.002),
        visible_fraction=1.0,
        confidence=0.9,
        method="silhouette",
        n_points=100,
    )


def _frame(n_sharp):
    sharp = [_est(d, 2.0) for d in (70.0, 72.0, 74.0, 71.0)[:n_sharp]]
    return [*sharp, _est(76.0, 2.8), _est(78.0, 2.9), _est(50.0, 15.0), _est(90.0, 3.5)]


def test_a_frame_one_fruit_short_of_the_bound_still_has_its_prior():
    cfg = field_sizing()
    assert (cfg.population_good, cfg.population_fallback, cfg.population_min) == (0.0025, 0.003, 4)
    assert SizingConfig().population_fallback == 0.0  # the defaults: as they were
    ests = _frame(3)
    # Three under 2.5 mm: the four best under 3 mm make the distribution (not the 3.5 mm one).
    np.testing.assert_allclose(well_measured(ests, cfg), [0.070, 0.072, 0.074, 0.076])
    out = shrink_to_population(ests, cfg)
    mu, sd = 0.073, 0.004  # their median; their spread (2.6 mm) under the 4 mm floor
    w_e, w_p = 1 / 0.015**2, 1 / sd**2
    assert abs(out[5].diameter - (w_e * 0.050 + w_p * mu) / (w_e + w_p)) < 1e-9
    assert out[5].method.endswith("+prior")
    assert out[2].diameter == ests[2].diameter  # a good one that would move < 1/4 std: kept
    # Without the fallback the frame has no population step: the sliver keeps its 50 mm.
    bare = shrink_to_population(ests, replace(cfg, population_fallback=0.0))
    assert [e.diameter for e in bare] == [e.diameter for e in ests]


def test_the_fallback_changes_nothing_where_enough_are_under_the_bound():
    cfg = field_sizing()
    ests = _frame(4)
    assert len(well_measured(ests, cfg)) == 4
    a = shrink_to_population(ests, cfg)
    b = shrink_to_population(ests, replace(cfg, population_fallback=0.0))
    assert [e.diameter for e in a] == [e.diameter for e in b]
    assert a[7].diameter < 0.085  # the 90 mm one at 3.5 mm pulled towards the frame's sizes
